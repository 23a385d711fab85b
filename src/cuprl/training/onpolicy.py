"""The on-policy training path (MAMBA): collect a batch of roll-in / roll-out episodes, update, repeat.

`train(cfg)` in `cuprl.training.loop` sends `--algo mamba` here. The run directory is the same as the
off-policy Trainer's (`cuprl.training.rundir`): config.json, metrics.csv (same columns: step,
eval/success_rate, eval/return, time_s, steps_per_s, train/*, loss/*), tb/, atomic checkpoints
loaded with weights_only, policy.safetensors + policy.json; the same `evaluate` every
cfg.eval_every env steps, and `on_progress(step, last_eval)` every ~100 transitions and after each
evaluation.

Collection (see `cuprl.learners.mamba` for the equations). Each env copy runs episodes of two
kinds, balanced by env steps as the authors' code does: learner episodes (the learner acts
throughout), and mixed episodes (the learner rolls in for t_e ~ Uniform{0..H-1} steps, then a
uniformly drawn source k rolls out to the episode's end). Every env transition, roll-outs included,
counts toward cfg.steps. A batch is cfg.mamba.batch_steps transitions (fewer at the end of the
budget); at its end every segment in progress is cut (bootstrapped), then:
  1. each V_k is trained on its source's roll-out buffer (roll-out steps of source k only);
  2. the learner's steps get the max-baseline advantage with the updated V_k; PPO-clip epochs.

Checkpoints are written at batch boundaries only, with the env copies' episodes in progress (exact
EnvPool state), each copy's roll-in/roll-out phase and every RNG stream, so a run resumed from a
checkpoint continues exactly as the uninterrupted run would. Evaluations may fall inside a batch
(the policy does not change within one); a resumed run redoes those after its checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import math
import random
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cuprl.config import TrainConfig, to_dict
from cuprl.envs.pool import EnvPool, derive_seed
from cuprl.errors import CuprlError
from cuprl.learners.mamba import MAMBALearner, max_baseline_advantage, nonfinite_losses, segment_returns
from cuprl.policies.export import save_policy
from cuprl.sources.base import SourcePolicy, limit_source_means
from cuprl.sources.specs import load_sources
from cuprl.training.evaluate import actor_policy, evaluate
from cuprl.training.loop import (
    ENV_TAG,
    apply_resumable_changes,
    check_resume_steps,
    check_state_finite,
    default_run_dir,
    eval_row,
    log_row,
    prepare_run_dir,
    resume_record,
    validate_config,
)
from cuprl.training.rundir import (
    MetricsCSV,
    latest_checkpoint,
    load_resumable_checkpoint,
    save_checkpoint,
    write_config,
)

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


class OnPolicyTrainer:
    """One MAMBA run. `OnPolicyTrainer(cfg).run()` trains, or resumes when cfg.resume is set."""

    def __init__(self, cfg: TrainConfig, sources: list[SourcePolicy] | None = None):
        validate_config(cfg, sources_given=bool(sources))
        validate_mamba(cfg)
        self.cfg = cfg
        self.run_dir = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg)
        self._saved_config = prepare_run_dir(cfg, self.run_dir)
        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)
        random.seed(cfg.seed)
        np.random.seed(cfg.seed % 2**32)
        torch.manual_seed(cfg.seed)
        self.device = torch.device(cfg.device)
        n = cfg.num_envs
        self.pool = EnvPool(cfg.task, [derive_seed(cfg.seed, ENV_TAG, i) for i in range(n)],
                            fixed_goals=cfg.fixed_goals)
        spec = self.pool.spec
        if sources is None:
            sources = load_sources(cfg.source_specs(), spec.observation_dim, spec.action_dim, cfg.device)
        for s in sources:
            s.check_compatible(spec.observation_dim, spec.action_dim)
        self.sources = limit_source_means(sources, cfg.source_mean_limit)
        sources = self.sources
        self.learner = MAMBALearner(spec.observation_dim, spec.action_dim, cfg.mamba, sources, cfg.device)
        self.horizon = spec.max_episode_steps or DEFAULT_HORIZON
        self.switch_rng = np.random.default_rng(derive_seed(cfg.seed, SWITCH_TAG))
        self.minibatch_gen = torch.Generator().manual_seed(derive_seed(cfg.seed, MINIBATCH_TAG))
        obs_dim = spec.observation_dim
        self.value_buffers = [
            {"obs": torch.zeros(0, obs_dim), "ret": torch.zeros(0), "boot": torch.zeros(0),
             "final_obs": torch.zeros(0, obs_dim)}
            for _ in sources
        ]
        self.metrics = MetricsCSV(self.run_dir / "metrics.csv")
        self.step, self.next_eval, self.next_checkpoint = 0, cfg.eval_every, cfg.checkpoint_every or cfg.eval_every
        self.elapsed, self.train_time = 0.0, 0.0
        self.last_eval: dict[str, float] = {}
        self.recent_episodes: list[dict[str, float]] = []
        self.accum: dict[str, list[float]] = {}
        # per env copy: is its episode mixed, steps into it, switch time t_e, who acts (LEARNER or k)
        self.ep_mixed = np.zeros(n, dtype=bool)
        self.ep_t = np.zeros(n, dtype=np.int64)
        self.ep_switch = np.zeros(n, dtype=np.int64)
        self.controller = np.full(n, LEARNER, dtype=np.int64)
        self.steps_learner_eps, self.steps_mixed_eps = 0, 0
        if cfg.resume and latest_checkpoint(self.run_dir) is not None:
            self._restore(latest_checkpoint(self.run_dir))
            apply_resumable_changes(self, self._saved_config)
        else:
            self.obs = self.pool.reset()
            for i in range(n):
                self._start_episode(i)
            if self.metrics.rows:  # killed before its first checkpoint: those rows are redone
                self.metrics.truncate_after(0)
        from torch.utils.tensorboard import SummaryWriter

        self.tb = SummaryWriter(str(self.run_dir / "tb"), purge_step=self.step or None)
        write_config(self.run_dir, to_dict(cfg), {
            "seed": cfg.seed,
            "env_spec": dataclasses.asdict(spec),
            "sources": [s.name for s in sources],
            "resumed_from_step": self.step,
            "resumes": resume_record(self.run_dir, cfg, self._saved_config, self.step),
        })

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
            ckpt = latest_checkpoint(self.run_dir)
            kept = f"the checkpoint {ckpt.name} is kept" if ckpt else "no checkpoint was written yet"
            raise CuprlError(f"non-finite {', '.join(bad)} near step {self.step}; training stopped, {kept} "
                             "(try a lower --mamba.policy-lr or --mamba.value-lr)")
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

    # ----- evaluation, checkpoint, export ------------------------------------------------------
    def evaluate_and_log(self, interval_steps: int, interval_time: float) -> dict[str, float]:
        cfg = self.cfg
        result = evaluate(actor_policy(self.learner.actor, self.device), cfg.task, cfg.seed, cfg.eval_episodes,
                          fixed_goals=cfg.fixed_goals)
        row = eval_row(self.step, result, self.elapsed, interval_steps, interval_time, self.recent_episodes)
        row.update({k: float(np.mean(v)) for k, v in sorted(self.accum.items())})
        row["num_updates"] = self.learner.num_updates
        log_row(self.metrics, self.tb, row)
        self.last_eval = {"step": self.step, "success_rate": result.success_rate, "return": result.mean_return}
        self.accum, self.recent_episodes = {}, []
        return row

    def _state(self) -> dict[str, Any]:
        meta = {
            "step": self.step, "next_eval": self.next_eval, "next_checkpoint": self.next_checkpoint,
            "elapsed": self.elapsed, "train_time": self.train_time, "last_eval": self.last_eval,
            "recent_episodes": self.recent_episodes, "accum": self.accum,
            "switch_rng": self.switch_rng.bit_generator.state, "pool": self.pool.state_dict(),
            "ep_mixed": self.ep_mixed.tolist(), "ep_t": self.ep_t.tolist(), "ep_switch": self.ep_switch.tolist(),
            "controller": self.controller.tolist(),
            "steps_learner_eps": self.steps_learner_eps, "steps_mixed_eps": self.steps_mixed_eps,
        }
        return {
            "learner": self.learner.state_dict(),
            "value_buffers": self.value_buffers,
            "torch_rng": torch.get_rng_state(),
            "minibatch_rng": self.minibatch_gen.get_state(),
            "meta_json": json.dumps(meta),
        }

    def _restore(self, path: Path) -> None:
        path, state = load_resumable_checkpoint(self.run_dir)
        try:
            self.learner.load_state_dict(state["learner"])
            if len(state["value_buffers"]) != len(self.value_buffers):
                raise ValueError("a different number of sources")
            self.value_buffers = [dict(b) for b in state["value_buffers"]]
            meta = json.loads(state["meta_json"])
            self.obs = self.pool.load_state_dict(meta["pool"])
        except (KeyError, ValueError, RuntimeError) as e:
            raise CuprlError(f"checkpoint {path} does not fit this run ({type(e).__name__}: {e})") from None
        torch.set_rng_state(state["torch_rng"])
        self.minibatch_gen.set_state(state["minibatch_rng"])
        self.switch_rng.bit_generator.state = meta["switch_rng"]
        self.step, self.next_eval = int(meta["step"]), int(meta["next_eval"])
        self.next_checkpoint = int(meta["next_checkpoint"])
        self.elapsed, self.train_time = float(meta["elapsed"]), float(meta["train_time"])
        self.last_eval, self.recent_episodes, self.accum = meta["last_eval"], meta["recent_episodes"], meta["accum"]
        self.ep_mixed = np.asarray(meta["ep_mixed"], dtype=bool)
        self.ep_t = np.asarray(meta["ep_t"], dtype=np.int64)
        self.ep_switch = np.asarray(meta["ep_switch"], dtype=np.int64)
        self.controller = np.asarray(meta["controller"], dtype=np.int64)
        self.steps_learner_eps, self.steps_mixed_eps = int(meta["steps_learner_eps"]), int(meta["steps_mixed_eps"])
        check_resume_steps(self.cfg, self.step, path)
        self.metrics.truncate_after(self.step)

    def save(self) -> Path:
        """Checkpoint now, unless the networks or optimisers went non-finite (the last good one is kept)."""
        state = self._state()
        bad = check_state_finite(state["learner"])
        if bad:
            ckpt = latest_checkpoint(self.run_dir)
            kept = f"the checkpoint {ckpt.name} is kept" if ckpt else "no checkpoint was written yet"
            raise CuprlError(f"non-finite {', '.join(bad[:3])} near step {self.step}; training stopped, {kept} "
                             "(try a lower --mamba.policy-lr or --mamba.value-lr)")
        return save_checkpoint(self.run_dir, self.step, state)

    def export_policy(self) -> None:
        cfg, ev = self.cfg, self.last_eval
        save_policy(self.run_dir, self.learner.actor, {
            "name": f"{cfg.task}-{cfg.algo}-s{cfg.seed}",
            "task": cfg.task,
            "algo": cfg.algo,
            "made_by": f"cuprl train --algo {cfg.algo}",
            "env_steps": self.step,
            "eval": {"episodes": cfg.eval_episodes, "success_rate": ev.get("success_rate"),
                     "mean_return": ev.get("return"), "at_step": ev.get("step")},
            "action_low": list(self.pool.spec.action_low),
            "action_high": list(self.pool.spec.action_high),
        })

    # ----- the loop ----------------------------------------------------------------------------
    def run(self, on_progress: Callable[[int, dict[str, float]], None] | None = None) -> dict[str, Any]:
        """Train to cfg.steps. `on_progress(step, last_eval)` is called every 100 transitions or so."""
        from cuprl.training.progress import Progress

        cfg = self.cfg
        mark = {"step": self.step, "train_time": self.train_time, "t": time.perf_counter()}

        def tick() -> None:  # time accounting, progress, evaluations due inside a batch
            now = time.perf_counter()
            self.train_time += now - mark["t"]
            self.elapsed += now - mark["t"]
            mark["t"] = now
            progress.update(self.step, self.last_eval.get("success_rate"))
            if on_progress is not None and self.step % 100 < cfg.num_envs:
                on_progress(self.step, self.last_eval)
            if self.step >= self.next_eval:
                self._eval_now(progress, on_progress, mark)

        with Progress(cfg, self.run_dir, start=self.step) as progress:
            while self.step < cfg.steps:
                batch = self.collect(tick)
                t0 = time.perf_counter()
                self.update(batch)
                now = time.perf_counter()
                self.train_time += now - t0
                self.elapsed += now - mark["t"]
                mark["t"] = now
                if self.step >= self.next_checkpoint or self.step >= cfg.steps:
                    self.save()
                    while self.next_checkpoint <= self.step:
                        self.next_checkpoint += cfg.checkpoint_every or cfg.eval_every
            if not self.last_eval or self.last_eval.get("step") != self.step:
                self._eval_now(progress, on_progress, mark)
                self.save()
        self.export_policy()
        self.pool.close()
        self.tb.close()
        return {"run_dir": str(self.run_dir), "step": self.step, **self.last_eval}

    def _eval_now(self, progress: Any, on_progress: Callable | None, mark: dict[str, float]) -> None:
        t0 = time.perf_counter()
        row = self.evaluate_and_log(self.step - int(mark["step"]), self.train_time - mark["train_time"])
        progress.log_row(row)
        if on_progress is not None:
            on_progress(self.step, self.last_eval)
        mark["step"], mark["train_time"] = self.step, self.train_time
        while self.next_eval <= self.step:
            self.next_eval += self.cfg.eval_every
        mark["t"] = time.perf_counter()
        self.elapsed += mark["t"] - t0  # wall-clock includes evaluations, train_time does not (as in loop.py)
