"""The training loop: collect with N env copies, store, update, evaluate, log, checkpoint, export.

Reads top to bottom like CleanRL's single-file SAC; everything algorithm-specific is behind the
learner (SACLearner and its subclasses CUP, MULTIPOLAR, PTF), so one loop serves all. A learner
that reuses sources says so (`uses_sources`); its `extra_fields` / `source_outputs` /
`observe_step` add per-transition fields to the buffer.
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
from cuprl.envs.factory import validate_task
from cuprl.envs.pool import EnvPool, derive_seed
from cuprl.errors import CuprlError
from cuprl.learners import SOURCE_ALGOS, make_learner
from cuprl.policies.export import save_policy
from cuprl.sources.base import SourcePolicy
from cuprl.sources.specs import load_sources
from cuprl.training.buffer import ReplayBuffer
from cuprl.training.evaluate import evaluate
from cuprl.training.rundir import (
    MetricsCSV,
    latest_checkpoint,
    load_checkpoint,
    read_config,
    save_checkpoint,
    write_config,
)

ENV_TAG, ACTION_TAG, BUFFER_TAG = 1, 3, 4
# Fields that may change when a run is resumed; any other difference is refused.
RESUMABLE_CHANGES = {"steps", "resume", "progress", "device", "torch_threads", "run_dir", "eval_episodes"}


def validate_config(cfg: TrainConfig, sources_given: bool = False) -> None:
    """One-line CuprlErrors for values no run can use."""
    validate_task(cfg.task)
    positive = {
        "steps": cfg.steps,
        "num_envs": cfg.num_envs,
        "eval_every": cfg.eval_every,
        "eval_episodes": cfg.eval_episodes,
        "buffer_size": cfg.buffer_size,
        "sac.batch_size": cfg.sac.batch_size,
        "cup.num_samples": cfg.cup.num_samples,
    }
    for name, value in positive.items():
        if value <= 0:
            raise CuprlError(f"--{name.replace('_', '-')} must be a positive integer, got {value}")
    if cfg.updates_per_iteration < 0 or cfg.random_steps < 0:
        raise CuprlError("--updates-per-iteration and --random-steps must be >= 0")
    if not 0.0 <= cfg.cup.guided_exploration <= 1.0:
        raise CuprlError(f"--cup.guided-exploration is a probability in [0, 1], got {cfg.cup.guided_exploration}")
    if cfg.algo in SOURCE_ALGOS and not (cfg.source_specs() or sources_given):
        raise CuprlError(f"--algo {cfg.algo} needs --sources (e.g. --sources zoo:reach-v3,zoo:push-v3)")
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise CuprlError(f"--device {cfg.device} requested but CUDA is not available; use --device cpu")


def default_run_dir(cfg: TrainConfig) -> Path:
    return Path("runs") / f"{cfg.task}-{cfg.algo}-s{cfg.seed}"


def prepare_run_dir(cfg: TrainConfig, d: Path) -> None:
    """Refuse to overwrite a run without --resume, or to resume with changed settings; create `d`.
    Shared by the off-policy Trainer and the on-policy trainer (cuprl.training.onpolicy)."""
    has_run = (d / "config.json").exists() or latest_checkpoint(d) is not None
    if has_run and not cfg.resume:
        raise CuprlError(
            f"run directory {d} already holds a run; pass --resume to continue it, or choose another --run-dir"
        )
    if cfg.resume and has_run:
        saved = read_config(d)["config"]
        now, defaults = to_dict(cfg), to_dict(TrainConfig())
        # a section added to TrainConfig after the run was made (e.g. `ptf`) counts as its default
        diff = sorted(
            k for k in now
            if k not in RESUMABLE_CHANGES and json.dumps(now[k]) != json.dumps(saved.get(k, defaults[k]))
        )
        if diff:
            raise CuprlError(f"cannot resume {d}: these settings differ from the saved run: {', '.join(diff)}")
    d.mkdir(parents=True, exist_ok=True)


def eval_row(step: int, result: Any, elapsed: float, interval_steps: int, interval_time: float,
             recent_episodes: list[dict]) -> dict[str, float]:
    """The metrics row every trainer logs at an evaluation: its results, wall time, throughput over
    the interval, and the training episodes finished since the last one."""
    row: dict[str, float] = {
        "step": step,
        "eval/success_rate": result.success_rate,
        "eval/return": result.mean_return,
        "time_s": round(elapsed, 3),
        "steps_per_s": round(interval_steps / max(interval_time, 1e-9), 2),
    }
    if recent_episodes:
        successes = [e["success"] for e in recent_episodes if not math.isnan(e["success"])]
        row["train/episode_return"] = float(np.mean([e["return"] for e in recent_episodes]))
        row["train/success_rate"] = float(np.mean(successes)) if successes else float("nan")
    return row


def log_row(metrics: MetricsCSV, tb: Any, row: dict[str, float]) -> None:
    """Append `row` to metrics.csv and its finite values to TensorBoard."""
    metrics.append(row)
    for k, v in row.items():
        if k != "step" and math.isfinite(v):
            tb.add_scalar(k, v, int(row["step"]))
    tb.flush()


class Trainer:
    """One run. `Trainer(cfg).run()` trains, or resumes when cfg.resume is set."""

    def __init__(self, cfg: TrainConfig, sources: list[SourcePolicy] | None = None):
        validate_config(cfg, sources_given=bool(sources))
        self.cfg = cfg
        self.run_dir = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg)
        self._prepare_run_dir()
        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)
        random.seed(cfg.seed)
        np.random.seed(cfg.seed % 2**32)
        torch.manual_seed(cfg.seed)
        self.device = torch.device(cfg.device)

        self.pool = EnvPool(
            cfg.task, [derive_seed(cfg.seed, ENV_TAG, i) for i in range(cfg.num_envs)], fixed_goals=cfg.fixed_goals
        )
        spec = self.pool.spec
        if sources is None and cfg.algo in SOURCE_ALGOS:
            sources = load_sources(cfg.source_specs(), spec.observation_dim, spec.action_dim, cfg.device)
        for s in sources or []:
            s.check_compatible(spec.observation_dim, spec.action_dim)
        self.sources = sources or []
        self.learner = make_learner(cfg, spec.observation_dim, spec.action_dim, self.sources)
        extra = self.learner.extra_fields()
        self.buffer = ReplayBuffer(
            cfg.buffer_size,
            spec.observation_dim,
            spec.action_dim,
            extra,
            cfg.device,
            seed=derive_seed(cfg.seed, BUFFER_TAG),
        )
        self.action_rng = np.random.default_rng(derive_seed(cfg.seed, ACTION_TAG))
        self.metrics = MetricsCSV(self.run_dir / "metrics.csv")

        self.step, self.next_eval, self.next_checkpoint = 0, cfg.eval_every, self._checkpoint_every()
        self.elapsed, self.train_time = 0.0, 0.0
        self.last_eval: dict[str, float] = {}
        self.recent_episodes: list[dict[str, float]] = []
        self.accum: dict[str, torch.Tensor] = {}
        self.accum_count = 0
        self.obs: np.ndarray | None = None
        if cfg.resume and latest_checkpoint(self.run_dir) is not None:
            self._restore(latest_checkpoint(self.run_dir))
        else:
            self.obs = self.pool.reset()
        from torch.utils.tensorboard import SummaryWriter

        self.tb = SummaryWriter(str(self.run_dir / "tb"), purge_step=self.step or None)
        write_config(
            self.run_dir,
            to_dict(cfg),
            {
                "seed": cfg.seed,
                "env_spec": dataclasses.asdict(spec),
                "sources": [s.name for s in self.sources],
                "resumed_from_step": self.step,
            },
        )

    # ----- run directory ---------------------------------------------------------------------------
    def _checkpoint_every(self) -> int:
        return self.cfg.checkpoint_every or self.cfg.eval_every

    def _prepare_run_dir(self) -> None:
        prepare_run_dir(self.cfg, self.run_dir)

    # ----- checkpoint -------------------------------------------------------------------------------
    def _state(self) -> dict[str, Any]:
        meta = {
            "step": self.step,
            "next_eval": self.next_eval,
            "next_checkpoint": self.next_checkpoint,
            "elapsed": self.elapsed,
            "train_time": self.train_time,
            "last_eval": self.last_eval,
            "recent_episodes": self.recent_episodes,
            "accum_count": self.accum_count,
            "action_rng": self.action_rng.bit_generator.state,
            "pool": self.pool.state_dict(),
        }
        return {
            "learner": self.learner.state_dict(),
            "buffer": self.buffer.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "accum": dict(self.accum),
            "meta_json": json.dumps(meta),
        }

    def _restore(self, path: Path) -> None:
        state = load_checkpoint(path)
        try:
            self.learner.load_state_dict(state["learner"])
            self.buffer.load_state_dict(state["buffer"])
            meta = json.loads(state["meta_json"])
            self.obs = self.pool.load_state_dict(meta["pool"])
        except (KeyError, ValueError, RuntimeError) as e:
            raise CuprlError(f"checkpoint {path} does not fit this run ({type(e).__name__}: {e})") from None
        torch.set_rng_state(state["torch_rng"])
        self.accum, self.accum_count = dict(state["accum"]), int(meta["accum_count"])
        self.action_rng.bit_generator.state = meta["action_rng"]
        self.step, self.next_eval = int(meta["step"]), int(meta["next_eval"])
        self.next_checkpoint = int(meta["next_checkpoint"])
        self.elapsed, self.train_time = float(meta["elapsed"]), float(meta["train_time"])
        self.last_eval, self.recent_episodes = meta["last_eval"], meta["recent_episodes"]
        self.metrics.truncate_after(self.step)

    def save(self) -> Path:
        return save_checkpoint(self.run_dir, self.step, self._state())

    # ----- one iteration --------------------------------------------------------------------------
    def collect(self) -> None:
        """One step of every env copy; the transitions (and source outputs) go into the buffer."""
        cfg, n = self.cfg, self.cfg.num_envs
        self.learner.env_step = self.step
        obs_t = torch.as_tensor(self.obs, dtype=torch.float32, device=self.device)
        extras = self.learner.source_outputs(obs_t) if self.learner.uses_sources else {}
        if self.step < cfg.random_steps:
            action = self.action_rng.uniform(-1.0, 1.0, (n, self.pool.spec.action_dim)).astype(np.float32)
        else:
            action_t = self.learner.act(obs_t)
            if extras and cfg.cup.guided_exploration > 0 and hasattr(self.learner, "guided_action"):
                guided = torch.as_tensor(self.action_rng.random(n) < cfg.cup.guided_exploration, device=self.device)
                if guided.any():
                    g = self.learner.guided_action(obs_t, extras["source_mean"], extras["source_log_std"])
                    action_t = torch.where(guided[:, None], g, action_t)
            action_t = self.learner.behaviour_action(obs_t, action_t, extras)  # HAAR: the active option acts
            action = action_t.cpu().numpy()
        next_obs, reward, terminated, truncated, obs, finished = self.pool.step(action)
        extras.update(  # a learner's per-step hook (PTF: the active option); SAC and CUP return nothing
            self.learner.observe_step(
                obs_t,
                torch.as_tensor(action, device=self.device),
                torch.as_tensor(next_obs, device=self.device),
                torch.as_tensor(obs, device=self.device),
                torch.as_tensor(np.logical_or(terminated, truncated), device=self.device),
            )
        )
        self.buffer.add(obs=self.obs, action=action, reward=reward, next_obs=next_obs, terminated=terminated, **extras)
        self.obs = obs
        self.step += n
        for ep in finished:
            self.recent_episodes.append({"return": ep.ret, "success": ep.success, "length": ep.length})

    def train(self) -> None:
        cfg = self.cfg
        self.learner.env_step = self.step
        if self.step < cfg.random_steps or len(self.buffer) < cfg.sac.batch_size:
            return
        for _ in range(cfg.updates_per_iteration):
            info = self.learner.update(self.buffer.sample(cfg.sac.batch_size))
            for k, v in info.items():
                self.accum[k] = self.accum[k] + v if k in self.accum else v.clone()
            self.accum_count += 1
            if self.learner.num_updates % 1000 == 0:
                self._check_finite()

    def _check_finite(self) -> None:
        bad = [k for k, v in self.accum.items() if k.startswith("loss/") and not torch.isfinite(v).all()]
        if bad:
            ckpt = latest_checkpoint(self.run_dir)
            kept = f"the checkpoint {ckpt.name} is kept" if ckpt else "no checkpoint was written yet"
            raise CuprlError(
                f"non-finite {', '.join(bad)} near step {self.step}; training stopped, {kept} "
                "(try a lower learning rate or --sac.precision fp32)"
            )

    # ----- evaluation and logging -------------------------------------------------------------------
    def evaluate_and_log(self, interval_steps: int, interval_time: float) -> dict[str, float]:
        self._check_finite()
        result = evaluate(
            self.learner.eval_policy(),  # the actor's mean action; HAAR: the hierarchy
            self.cfg.task,
            self.cfg.seed,
            self.cfg.eval_episodes,
            fixed_goals=self.cfg.fixed_goals,
        )
        row = eval_row(self.step, result, self.elapsed, interval_steps, interval_time, self.recent_episodes)
        if self.accum_count:
            row.update({k: float(v) / self.accum_count for k, v in sorted(self.accum.items())})
        row["num_updates"] = self.learner.num_updates
        log_row(self.metrics, self.tb, row)
        self.last_eval = {"step": self.step, "success_rate": result.success_rate, "return": result.mean_return}
        self.accum, self.accum_count, self.recent_episodes = {}, 0, []
        return row

    def export_policy(self) -> None:
        ev = self.last_eval
        save_policy(
            self.run_dir,
            self.learner.actor,
            {
                "name": f"{self.cfg.task}-{self.cfg.algo}-s{self.cfg.seed}",
                "task": self.cfg.task,
                "algo": self.cfg.algo,
                "made_by": f"cuprl train --algo {self.cfg.algo}",
                "env_steps": self.step,
                "eval": {
                    "episodes": self.cfg.eval_episodes,
                    "success_rate": ev.get("success_rate"),
                    "mean_return": ev.get("return"),
                    "at_step": ev.get("step"),
                },
                "action_low": list(self.pool.spec.action_low),
                "action_high": list(self.pool.spec.action_high),
                **self.learner.policy_card(),  # e.g. MULTIPOLAR: kind "multipolar" and its source specs
            },
        )

    # ----- the loop -----------------------------------------------------------------------------------
    def run(self, on_progress: Callable[[int, dict[str, float]], None] | None = None) -> dict[str, Any]:
        """Train to cfg.steps. `on_progress(step, last_eval)` is called every 100 transitions or so."""
        from cuprl.training.progress import Progress

        cfg = self.cfg
        last_step, last_time = self.step, self.train_time
        t_mark = time.perf_counter()
        with Progress(cfg, self.run_dir, start=self.step) as progress:
            while self.step < cfg.steps:
                t0 = time.perf_counter()
                self.collect()
                self.train()
                now = time.perf_counter()
                self.train_time += now - t0
                self.elapsed += now - t_mark
                t_mark = now
                progress.update(self.step, self.last_eval.get("success_rate"))
                if on_progress is not None and self.step % 100 < cfg.num_envs:
                    on_progress(self.step, self.last_eval)
                due_eval = self.step >= self.next_eval or self.step >= cfg.steps
                if due_eval:
                    row = self.evaluate_and_log(self.step - last_step, self.train_time - last_time)
                    progress.log_row(row)
                    if on_progress is not None:
                        on_progress(self.step, self.last_eval)
                    last_step, last_time = self.step, self.train_time
                    while self.next_eval <= self.step:
                        self.next_eval += cfg.eval_every
                now = time.perf_counter()
                self.elapsed += now - t_mark
                t_mark = now
                if self.step >= self.next_checkpoint or self.step >= cfg.steps:
                    self.save()
                    while self.next_checkpoint <= self.step:
                        self.next_checkpoint += self._checkpoint_every()
        if not self.last_eval or self.last_eval.get("step") != self.step:
            self.evaluate_and_log(self.step - last_step, self.train_time - last_time)
            self.save()
        self.export_policy()
        self.pool.close()
        self.tb.close()
        return {"run_dir": str(self.run_dir), "step": self.step, **self.last_eval}


def train(
    cfg: TrainConfig,
    sources: list[SourcePolicy] | None = None,
    on_progress: Callable[[int, dict[str, float]], None] | None = None,
) -> dict[str, Any]:
    """Library entry point: train (or resume) one run and return its final evaluation."""
    if cfg.algo == "mamba":  # on-policy (cuprl.training.onpolicy)
        from cuprl.training.onpolicy import OnPolicyTrainer

        return OnPolicyTrainer(cfg, sources).run(on_progress)
    return Trainer(cfg, sources).run(on_progress)
