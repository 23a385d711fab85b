"""One run of a group: the per-run half of the off-policy trainer (cuprl.training.group has the other half).

`GroupTrainer` drives the runs of a group in lockstep: one batched forward chooses every run's actions, every
run's envs step, one update steps every run's networks. Each run is a `GroupRun`: everything that is a run's
own (env copies, replay buffer, action generator, accumulated logged values, evaluation, metrics.csv,
TensorBoard, checkpoints, exported policy, config.json), on `cuprl.training.skeleton.RunSkeleton` (what it
shares with MAMBA's on-policy trainer). A run's learner is `RunView`, its view of the group's stacked learner
(`cuprl.learners.contract.OffPolicyLearner`). `--seed N` is the group of one.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from cuprl.config import TrainConfig
from cuprl.envs.factory import EnvSpec
from cuprl.envs.pool import derive_seed
from cuprl.sources.base import SourcePolicy
from cuprl.training.buffer import ReplayBuffer
from cuprl.training.skeleton import RunSkeleton, check_state_finite

if TYPE_CHECKING:
    from cuprl.training.group import GroupTrainer, RunView

ACTION_TAG, BUFFER_TAG = 3, 4
"""derive_seed tags of a run's action generator (warm-up actions, CUP's guided exploration) and replay sampling"""


class GroupRun(RunSkeleton):
    """One run of a group (cuprl.training.group.GroupTrainer, which steps every run's envs and updates every
    run's networks at once): its env copies, replay buffer, action generator, logged-value accumulators,
    evaluation, metrics, checkpoints and exported policy, in its own run directory. Its learner is its view
    (`RunView`) of the group's stacked learner. It writes its run directory only when the group commits it
    (`defer_writes`), and restores the checkpoint the group's resume plan chose."""

    defer_writes = True

    def __init__(self, cfg: TrainConfig, sources: list[SourcePolicy] | None, group: GroupTrainer, run: int):
        self._group, self._run = group, run
        super().__init__(cfg, sources)

    def make_learner(self, spec: EnvSpec) -> RunView:
        return self._group.view(self._run, self, spec)

    def iteration(self, tick: Callable[[], None]) -> None:
        raise RuntimeError("a group's run is stepped by its GroupTrainer, with every run of the group")

    @property
    def non_finite_hint(self) -> str:  # type: ignore[override]
        """bf16 is a suspect only in a run whose networks compute in it (cfg holds the resolved precision)."""
        bf16 = " or --sac.precision fp32" if self.cfg.sac.precision == "bf16" else ""
        return f"(try a lower learning rate{bf16}; a resume may lower learning rates)"

    def setup(self, spec: EnvSpec) -> None:
        cfg = self.cfg
        self.buffer = ReplayBuffer(cfg.buffer_size, spec.observation_dim, spec.action_dim,
                                   self.learner.extra_fields(), cfg.device, seed=derive_seed(cfg.seed, BUFFER_TAG))
        self.action_rng = np.random.default_rng(derive_seed(cfg.seed, ACTION_TAG))
        self.accum: dict[str, torch.Tensor] = {}
        self.accum_counts: dict[str, int] = {}
        self.accum_count = 0

    def recent_observations(self) -> torch.Tensor:
        return torch.cat([super().recent_observations(), self.buffer.newest("obs", 1000).to(self.device)])

    def non_finite_env_data(self) -> str | None:
        """The oldest non-finite observation or reward in the replay buffer (with the env step that
        returned it), else the envs' current observations'; None when a non-finite action came first
        (then the policy or a source is the cause, and the env only passed it on)."""
        found = self.buffer.first_non_finite(("action", "obs", "next_obs", "reward"))
        if found is None:
            return super().non_finite_env_data()
        if found[1] == "action":
            return None
        age, field, col, value = found  # age: rows added after it; each collect adds num_envs rows
        n = self.cfg.num_envs
        step = self.step - (age // n) * n - (n if field == "obs" else 0)  # obs: returned one step earlier
        what = f"a non-finite reward ({value})" if field == "reward" else \
            f"a non-finite observation (obs[{col}] = {value})"
        return f"{what} at step {step}" if step > 0 else f"{what} at its reset"

    # ----- checkpoint -------------------------------------------------------------------------------
    def extra_state(self) -> tuple[dict[str, Any], dict[str, Any]]:
        return {"buffer": self.buffer.state_dict(), "accum": dict(self.accum)}, {
            "accum_count": self.accum_count,
            "accum_counts": self.accum_counts,
            "action_rng": self.action_rng.bit_generator.state,
        }

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.buffer.load_state_dict(state["buffer"])

    def restore_extra(self, state: dict[str, Any], meta: dict[str, Any]) -> None:
        self.accum, self.accum_count = dict(state["accum"]), int(meta["accum_count"])
        self.accum_counts = meta.get("accum_counts", dict.fromkeys(self.accum, self.accum_count))
        self.action_rng.bit_generator.state = meta["action_rng"]

    # ----- one iteration --------------------------------------------------------------------------
    def random_action(self) -> np.ndarray:
        """The warm-up's uniform-random actions of every env copy, from the run's action generator."""
        return self.action_rng.uniform(-1.0, 1.0, (self.cfg.num_envs, self.pool.spec.action_dim)).astype(np.float32)

    def step_envs(self, action: np.ndarray) -> tuple:
        """Step the env copies with `action`: (next_obs, reward, terminated, truncated, obs, finished) of
        `EnvPool.step`. A non-finite action stops the run first (`check_action`): MuJoCo would warn on every
        step and write MUJOCO_LOG.TXT into the current folder before the losses showed it."""
        self.check_action(action)
        return self.pool.step(action)

    def store(self, action: np.ndarray, stepped: tuple, extras: dict[str, torch.Tensor]) -> None:
        """Store the transitions of `step_envs`' result `stepped` with the learner's fields `extras`, and move on
        to the next observations."""
        next_obs, reward, terminated, _, obs, finished = stepped
        self.buffer.add(obs=self.obs, action=action, reward=reward, next_obs=next_obs, terminated=terminated, **extras)
        self.obs = obs
        self.step += self.cfg.num_envs
        for ep in finished:
            self.recent_episodes.append({"return": ep.ret, "success": ep.success, "length": ep.length})

    def check_action(self, action: np.ndarray) -> None:
        """Stop with the non-finite one-line error (`stop_non_finite`: the environment's data, a source or
        the learning rate named as the cause) if an action about to be stepped is NaN or infinite. The
        losses and networks are named first where they went non-finite too (the policy's actions follow
        them), as the checks at evaluations and checkpoints would have named them."""
        if not np.isfinite(action).all():
            self.check_accumulated()
            self.stop_non_finite(check_state_finite(self.learner.state_dict()) or ["action"])

    def updates_due(self) -> int:
        """Gradient steps this iteration: none before the random phase ends (or the buffer holds a batch),
        then updates_per_iteration, plus the catch-up burst at the run's first update."""
        cfg = self.cfg
        if self.step < cfg.random_steps or len(self.buffer) < cfg.sac.batch_size:
            return 0
        return cfg.updates_per_iteration + (cfg.catch_up_updates if self.learner.num_updates == 0 else 0)

    def accumulate(self, info: dict[str, torch.Tensor]) -> None:
        """Add one update's logged values to the interval's sums (some keys come only from some updates)."""
        for k, v in info.items():
            self.accum[k] = self.accum[k] + v if k in self.accum else v.clone()
            self.accum_counts[k] = self.accum_counts.get(k, 0) + 1
        self.accum_count += 1

    def check_accumulated(self) -> None:
        bad = [k for k, v in self.accum.items() if k.startswith("loss/") and not torch.isfinite(v).all()]
        if bad:
            self.stop_non_finite(bad)

    def interval_means(self) -> dict[str, float]:
        means = {k: float(v) / self.accum_counts[k] for k, v in sorted(self.accum.items())} if self.accum_count else {}
        self.accum, self.accum_counts, self.accum_count = {}, {}, 0
        return means

    def resume_checkpoint(self) -> tuple[Path, dict] | None:
        plan = self._group.plan
        return plan.states.get(self._run) if plan is not None else None

    def global_rng_state(self) -> torch.Tensor:
        """The stacked path draws nothing from the global generator (every run has its own streams), so each
        run saves the state its own seed gave it, as the run trained alone saves: the group's shared global
        state was last seeded by the group's last run."""
        return torch.Generator().manual_seed(self.cfg.seed).get_state()

    def resolve_compile(self, spec: EnvSpec) -> tuple[TrainConfig, dict[str, Any]]:
        """`compile` for the stacked learner of this group's size, timed once per machine
        (cuprl.learners.compiled); every run of the group reads the same timing, so they agree."""
        from cuprl.learners.compiled import resolve_compile

        on, record = resolve_compile(self.cfg, spec.observation_dim, spec.action_dim, len(self._group._seeds),
                                     self.sources, self._saved_config)
        return dataclasses.replace(self.cfg, compile="on" if on else "off"), record
