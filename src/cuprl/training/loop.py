"""The off-policy trainer (SAC, CUP, MULTIPOLAR, PTF, HAAR): step N env copies, store, update.

Everything a run shares with the on-policy trainer (run directory, checkpoints, evaluation, export,
the loop) is `cuprl.training.skeleton.RunSkeleton`; everything algorithm-specific is behind the
learner's hooks (`cuprl.learners.contract.OffPolicyLearner`). `train(cfg)` runs whichever trainer
`cuprl.registry` names for cfg.algo.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cuprl.config import TrainConfig
from cuprl.envs.factory import EnvSpec
from cuprl.envs.pool import derive_seed
from cuprl.learners import make_learner
from cuprl.registry import method
from cuprl.sources.base import SourcePolicy
from cuprl.training.buffer import ReplayBuffer
from cuprl.training.rundir import (  # noqa: F401  (the run-directory rules, importable from here as before)
    RESUMABLE_CHANGES,
    check_resume_steps,
    config_differences,
    default_run_dir,
    hold_run_dir,
    prepare_run_dir,
    resume_record,
)
from cuprl.training.skeleton import (  # noqa: F401
    ENV_TAG,
    RunSkeleton,
    apply_resumable_changes,
    check_state_finite,
    eval_row,
    log_row,
    validate_config,
)

ACTION_TAG, BUFFER_TAG = 3, 4


class Trainer(RunSkeleton):
    """One off-policy run. `Trainer(cfg).run()` trains, or resumes when cfg.resume is set."""

    @property
    def non_finite_hint(self) -> str:  # type: ignore[override]
        """bf16 is a suspect only in a run whose networks compute in it (cfg holds the resolved precision)."""
        bf16 = " or --sac.precision fp32" if self.cfg.sac.precision == "bf16" else ""
        return f"(try a lower learning rate{bf16}; a resume may lower learning rates)"

    def make_learner(self, spec: EnvSpec):
        return make_learner(self.cfg, spec.observation_dim, spec.action_dim, self.sources)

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
    def iteration(self, tick: Callable[[], None]) -> None:
        self.collect()
        self.train()
        tick()

    def collect(self) -> None:
        """One step of every env copy; the transitions (and the learner's fields) go into the buffer."""
        cfg, learner = self.cfg, self.learner
        learner.env_step = self.step
        obs_t = torch.as_tensor(self.obs, dtype=torch.float32, device=self.device)
        extras = learner.source_outputs(obs_t) if learner.uses_sources else {}
        policy_acted = self.step >= cfg.random_steps
        action = learner.behaviour_action(obs_t, extras, self.action_rng).cpu().numpy() if policy_acted \
            else self.random_action()
        stepped = self.step_envs(action)
        next_obs, _, terminated, truncated, obs, _ = stepped
        extras.update(learner.observe_step(
            obs_t,
            torch.as_tensor(action, device=self.device),
            torch.as_tensor(next_obs, device=self.device),
            torch.as_tensor(obs, device=self.device),
            torch.as_tensor(np.logical_or(terminated, truncated), device=self.device),
            policy_acted,
        ))
        self.store(action, stepped, extras)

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

    def train(self) -> None:
        self.learner.env_step = self.step
        for _ in range(self.updates_due()):
            self.accumulate(self.learner.update(self.buffer.sample(self.cfg.sac.batch_size)))
            if self.learner.num_updates % 1000 == 0:
                self.check_accumulated()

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


def train(
    cfg: TrainConfig,
    sources: list[SourcePolicy] | None = None,
    on_progress: Callable[[int, dict[str, float]], None] | None = None,
    on_start: Callable[[RunSkeleton], None] | None = None,
) -> dict[str, Any]:
    """Library entry point: train (or resume) one run with the trainer cuprl.registry names for
    cfg.algo, and return its final evaluation. The run directory is locked for the whole run (another
    process training it is refused, naming its pid). `on_start(trainer)` is called once every start-up
    check has passed, just before training (`cuprl train` prints its warnings there)."""
    validate_config(cfg, sources_given=bool(sources))  # before the run directory is made
    with hold_run_dir(Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg)):
        trainer = method(cfg.algo).trainer_class()(cfg, sources)
        if on_start is not None:
            on_start(trainer)
        return trainer.run(on_progress)
