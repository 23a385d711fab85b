"""The on-policy trainer (MAMBA): collect a batch of roll-in / roll-out episodes, update, repeat.

`train(cfg)` in `cuprl.training.loop` runs it for `--algo mamba` (cuprl.registry). The run directory,
checkpoints, evaluation, export and the loop are the shared `cuprl.training.skeleton.RunSkeleton`;
this module adds the collection of docs/baselines.md (MAMBA) and the update order: each V_k on its
source's roll-outs, then the learner's PPO epochs with the max-baseline advantage. Checkpoints fall
on batch boundaries only; evaluations may fall inside a batch (the policy does not change within one).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from cuprl.config import TrainConfig
from cuprl.envs.factory import EnvSpec
from cuprl.envs.pool import derive_seed
from cuprl.errors import CuprlError
from cuprl.learners import build_learner
from cuprl.learners.mamba import max_baseline_advantage, nonfinite_losses, segment_returns
from cuprl.policies.networks import actor_policy
from cuprl.sources.base import SourcePolicy
from cuprl.training.skeleton import RunSkeleton

SWITCH_TAG, MINIBATCH_TAG = 5, 6
DEFAULT_HORIZON = 1000
"""t_e is drawn from {0..H-1}, H = the env's episode limit, or this when the env has none"""
LEARNER = -1
"""`controller` value of a step the learner took (else the index k of the source that acted)"""


def validate_mamba(cfg: TrainConfig) -> None:
    m = cfg.mamba
    if not 0.0 <= m.lam <= 1.0 or not 0.0 < m.gamma <= 1.0:
        raise CuprlError(f"--mamba.lam must be in [0, 1] and --mamba.gamma in (0, 1], got {m.lam}, {m.gamma}")
    for name in ("batch_steps", "ppo_epochs", "minibatch", "value_updates", "value_batch", "value_buffer_steps"):
        if getattr(m, name) <= 0:
            raise CuprlError(f"--mamba.{name.replace('_', '-')} must be a positive integer, got {getattr(m, name)}")


def split_batch(
    controller: np.ndarray, terminated: np.ndarray, truncated: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per step of a (T, N) batch: does its segment end after it (episode end, switch, batch end)?
    Returns (done, order), order = the flat indices in per-env time order (env 0's steps, env 1's ...)."""
    done = terminated | truncated
    done[:-1] |= controller[1:] != controller[:-1]
    done[-1] = True
    t_len, n = controller.shape
    order = (np.arange(t_len)[None, :] * n + np.arange(n)[:, None]).ravel()
    return done, order


def segment_ends(done: np.ndarray) -> np.ndarray:
    """For each step of a flat, time-ordered array of segments, the index of its segment's last step."""
    end = np.empty(len(done), dtype=np.int64)
    last = len(done) - 1
    for t in range(len(done) - 1, -1, -1):
        if done[t]:
            last = t
        end[t] = last
    return end


class OnPolicyTrainer(RunSkeleton):
    """One MAMBA run. `OnPolicyTrainer(cfg).run()` trains, or resumes when cfg.resume is set."""

    non_finite_hint = "(try a lower --mamba.policy-lr or --mamba.value-lr)"
    evaluate_at_budget = False  # the last batch is updated before the final evaluation

    def __init__(self, cfg: TrainConfig, sources: list[SourcePolicy] | None = None):
        validate_mamba(cfg)
        super().__init__(cfg, sources)

    def resume_slack(self) -> int:
        return self.cfg.mamba.batch_steps

    def make_learner(self, spec: EnvSpec):
        return build_learner(self.cfg, spec.observation_dim, spec.action_dim, self.sources)

    def setup(self, spec: EnvSpec) -> None:
        cfg, n = self.cfg, self.cfg.num_envs
        self.horizon = spec.max_episode_steps or DEFAULT_HORIZON
        self.switch_rng = np.random.default_rng(derive_seed(cfg.seed, SWITCH_TAG))
        self.minibatch_gen = torch.Generator().manual_seed(derive_seed(cfg.seed, MINIBATCH_TAG))
        obs_dim = spec.observation_dim
        self.value_buffers = [
            {"obs": torch.zeros(0, obs_dim), "ret": torch.zeros(0), "boot": torch.zeros(0),
             "final_obs": torch.zeros(0, obs_dim)}
            for _ in self.sources
        ]
        self.accum: dict[str, list[float]] = {}
        # per env copy: is its episode mixed, steps into it, switch time t_e, who acts (LEARNER or k)
        self.ep_mixed = np.zeros(n, dtype=bool)
        self.ep_t = np.zeros(n, dtype=np.int64)
        self.ep_switch = np.zeros(n, dtype=np.int64)
        self.controller = np.full(n, LEARNER, dtype=np.int64)
        self.steps_learner_eps, self.steps_mixed_eps = 0, 0

    def fresh_start(self) -> None:
        for i in range(self.cfg.num_envs):
            self._start_episode(i)

    def iteration(self, tick: Callable[[], None]) -> None:
        self.update(self.collect(tick))

    def eval_policy(self):
        return actor_policy(self.learner.actor, self.device)

    def policy_card(self) -> dict:
        return {}

    def interval_means(self) -> dict[str, float]:
        means = {k: float(np.mean(v)) for k, v in sorted(self.accum.items())}
        self.accum = {}
        return means

    # ----- roll-in / roll-out -------------------------------------------------------------------
    def _start_episode(self, i: int) -> None:
        """Learner or mixed episode, whichever kind has had fewer env steps (ties: learner)."""
        self.ep_mixed[i] = self.steps_learner_eps > self.steps_mixed_eps
        self.ep_t[i] = 0
        self.ep_switch[i] = int(self.switch_rng.integers(0, self.horizon)) if self.ep_mixed[i] else 0
        self.controller[i] = LEARNER
        self._maybe_switch(i)

    def _maybe_switch(self, i: int) -> None:
        if self.ep_mixed[i] and self.controller[i] == LEARNER and self.ep_t[i] >= self.ep_switch[i]:
            self.controller[i] = int(self.switch_rng.integers(0, self.learner.num_sources))

    def collect(self, on_step: Callable[[], None]) -> dict[str, np.ndarray]:
        """One batch: up to batch_steps transitions (stopping at cfg.steps). Arrays are (T, N)."""
        cfg, n = self.cfg, self.cfg.num_envs
        rec: dict[str, list[np.ndarray]] = {k: [] for k in (
            "obs", "next_obs", "u", "log_prob", "reward", "terminated", "truncated", "controller")}
        taken = 0
        while taken < cfg.mamba.batch_steps and self.step < cfg.steps:
            obs_t = torch.as_tensor(self.obs, dtype=torch.float32, device=self.device)
            action, u, log_prob = self.learner.act(obs_t)
            controller = self.controller.copy()
            for k in np.unique(controller[controller != LEARNER]):
                rows = torch.as_tensor(np.flatnonzero(controller == k), device=self.device)
                action[rows] = self.learner.source_act(int(k), obs_t[rows])
            next_obs, reward, terminated, truncated, obs, finished = self.pool.step(action.cpu().numpy())
            for name, value in (("obs", self.obs), ("next_obs", next_obs), ("u", u.cpu().numpy()),
                                ("log_prob", log_prob.cpu().numpy()), ("reward", reward),
                                ("terminated", terminated), ("truncated", truncated), ("controller", controller)):
                rec[name].append(value)
            mixed = int(self.ep_mixed.sum())
            self.steps_mixed_eps += mixed
            self.steps_learner_eps += n - mixed
            self.ep_t += 1
            ended = np.flatnonzero(terminated | truncated)
            for ep, i in zip(finished, ended, strict=True):
                if controller[i] == LEARNER:  # the learner acted all episode: its own performance
                    self.recent_episodes.append({"return": ep.ret, "success": ep.success, "length": ep.length})
                self._start_episode(int(i))
            for i in range(n):
                self._maybe_switch(i)
            self.obs = obs
            self.step += n
            taken += n
            on_step()
        return {k: np.stack(v) for k, v in rec.items()}

    # ----- update ------------------------------------------------------------------------------
    def update(self, batch: dict[str, np.ndarray]) -> None:
        m = self.learner.cfg
        done, order = split_batch(batch["controller"], batch["terminated"], batch["truncated"])
        flat = {k: v.reshape(-1, *v.shape[2:])[order] for k, v in batch.items()}
        done = done.reshape(-1)[order]
        info: dict[str, float] = {}
        # 1. each V_k on its own roll-outs (Eq. 5)
        for k in range(self.learner.num_sources):
            idx = np.flatnonzero(flat["controller"] == k)
            if len(idx):
                self._add_rollouts(k, flat, done, idx)
            loss = self.learner.update_value(k, self.value_buffers[k], self.minibatch_gen)
            if loss is not None:
                info[f"loss/value_{k}"] = loss
        # 2. the learner on its own steps, max-baseline advantage (Eqs. 1-3), PPO-clip
        idx = np.flatnonzero(flat["controller"] == LEARNER)
        if len(idx):
            t = {k: torch.as_tensor(flat[k][idx], device=self.device) for k in flat}
            f = self.learner.baseline(t["obs"])
            f_next = self.learner.baseline(t["next_obs"])
            adv = max_baseline_advantage(t["reward"].float(), f, f_next, t["terminated"],
                                         torch.as_tensor(done[idx], device=self.device), m.gamma, m.lam)
            info.update(self.learner.update_policy(t["obs"], t["u"], t["log_prob"], adv, self.minibatch_gen))
            info["mamba/advantage"] = float(adv.mean())
            info["mamba/baseline"] = float(f.mean())
            with torch.no_grad():
                best = self.learner.values(t["obs"]).argmax(0)
            for k in range(self.learner.num_sources):
                info[f"mamba/argmax_{k}"] = float((best == k).float().mean())
        info["mamba/rollout_fraction"] = float((flat["controller"] != LEARNER).mean())
        bad = nonfinite_losses(info)
        if bad:
            self.stop_non_finite(bad)
        for k, v in info.items():
            if math.isfinite(v):
                self.accum.setdefault(k, []).append(v)

    def _add_rollouts(self, k: int, flat: dict[str, np.ndarray], done: np.ndarray, idx: np.ndarray) -> None:
        """Monte Carlo returns of source k's roll-out segments, into its FIFO buffer."""
        rewards = torch.as_tensor(flat["reward"][idx], dtype=torch.float32)
        seg_done = done[idx]
        ret, disc = segment_returns(rewards, torch.as_tensor(seg_done), self.learner.cfg.gamma)
        end = segment_ends(seg_done)
        boot = disc * torch.as_tensor(1.0 - flat["terminated"][idx][end].astype(np.float32))
        new = {"obs": torch.as_tensor(flat["obs"][idx]), "ret": ret, "boot": boot,
               "final_obs": torch.as_tensor(flat["next_obs"][idx][end])}
        cap = self.learner.cfg.value_buffer_steps
        buf = self.value_buffers[k]
        for name, v in new.items():
            buf[name] = torch.cat([buf[name], v.to(buf[name].dtype)])[-cap:]

    # ----- checkpoint ---------------------------------------------------------------------------
    def extra_state(self) -> tuple[dict[str, Any], dict[str, Any]]:
        return {"value_buffers": self.value_buffers, "minibatch_rng": self.minibatch_gen.get_state()}, {
            "accum": self.accum,
            "switch_rng": self.switch_rng.bit_generator.state,
            "ep_mixed": self.ep_mixed.tolist(), "ep_t": self.ep_t.tolist(), "ep_switch": self.ep_switch.tolist(),
            "controller": self.controller.tolist(),
            "steps_learner_eps": self.steps_learner_eps, "steps_mixed_eps": self.steps_mixed_eps,
        }

    def load_extra_state(self, state: dict[str, Any]) -> None:
        if len(state["value_buffers"]) != len(self.value_buffers):
            raise ValueError("a different number of sources")
        self.value_buffers = [dict(b) for b in state["value_buffers"]]

    def restore_extra(self, state: dict[str, Any], meta: dict[str, Any]) -> None:
        self.minibatch_gen.set_state(state["minibatch_rng"])
        self.switch_rng.bit_generator.state = meta["switch_rng"]
        self.accum = meta["accum"]
        self.ep_mixed = np.asarray(meta["ep_mixed"], dtype=bool)
        self.ep_t = np.asarray(meta["ep_t"], dtype=np.int64)
        self.ep_switch = np.asarray(meta["ep_switch"], dtype=np.int64)
        self.controller = np.asarray(meta["controller"], dtype=np.int64)
        self.steps_learner_eps, self.steps_mixed_eps = int(meta["steps_learner_eps"]), int(meta["steps_mixed_eps"])
