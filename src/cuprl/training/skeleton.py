"""The run skeleton both trainers share: run-directory preparation, seeding, env copies, sources, the
learner (from cuprl.registry), config.json, metrics.csv and TensorBoard, checkpoints (save, exact
restore, non-finite guard), evaluation rows, policy export, progress, and the loop that ties them.

A trainer subclasses `RunSkeleton` and fills in the callbacks (Stable-Baselines3 style: the skeleton
calls them at fixed points): `setup` (its own buffers and generators), `fresh_start`, `iteration`
(collect and update; it calls `tick()` after every env step of all copies), `interval_means`,
`extra_state` / `restore_extra` (checkpointed state beyond the common part).
"""

from __future__ import annotations

import contextlib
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
from cuprl.envs.factory import EnvSpec, validate_task
from cuprl.envs.pool import EnvPool, derive_seed
from cuprl.errors import CuprlError
from cuprl.policies.export import save_policy
from cuprl.precision import resolve_precision
from cuprl.registry import method
from cuprl.sources.base import SourcePolicy, check_source_outputs, source_output_problem
from cuprl.training.allocator import keep_freed_memory
from cuprl.training.evaluate import Evaluator
from cuprl.training.rundir import (
    MetricsCSV,
    check_resume_steps,
    commit_run_dir,
    config_differences,  # noqa: F401  (re-exported for older imports)
    default_run_dir,
    flatten_config,
    latest_checkpoint,
    load_resumable_checkpoint,
    prepare_run_dir,
    read_config,
    resume_record,
    save_checkpoint,
    write_config,
)

ENV_TAG = 1
"""derive_seed tags: 1 env copies, 2 evaluation, 3 random actions, 4 replay sampling, 5-6 MAMBA, 7 PTF, 8 HAAR"""


def validate_config(cfg: TrainConfig, sources_given: bool = False) -> None:
    """One-line CuprlErrors for values no run can use (cuprl.validation has every check)."""
    from cuprl.validation import validate_train_config

    validate_task(cfg.task)
    validate_train_config(cfg)
    if method(cfg.algo).uses_sources and not (cfg.source_specs() or sources_given):
        raise CuprlError(f"--algo {cfg.algo} needs --sources (e.g. --sources zoo:reach-v3,zoo:push-v3)")


def apply_resumable_changes(trainer: Any, saved: dict | None) -> None:
    """After a checkpoint is restored: give the optimisers the configured learning rates (the method's
    `optimizer_lrs` in cuprl.registry) and put the evaluation / checkpoint schedule on the configured
    cadence (both may differ from the saved run)."""
    cfg = trainer.cfg
    flat = flatten_config(to_dict(cfg), to_dict(TrainConfig()))
    for attr, key in method(cfg.algo).optimizer_lrs.items():
        opts = getattr(trainer.learner, attr, None)
        for opt in opts if isinstance(opts, (list, tuple)) else [opts]:
            if isinstance(opt, torch.optim.Optimizer):
                for group in opt.param_groups:
                    group["lr"] = flat[key]
    saved = saved or {}
    if saved.get("eval_every", cfg.eval_every) != cfg.eval_every:
        trainer.next_eval = (trainer.step // cfg.eval_every + 1) * cfg.eval_every
    every = cfg.checkpoint_every or cfg.eval_every
    if (saved.get("checkpoint_every") or saved.get("eval_every", cfg.eval_every)) != every:
        trainer.next_checkpoint = (trainer.step // every + 1) * every
    while trainer.next_checkpoint <= trainer.step:  # written by older versions: the restored step itself
        trainer.next_checkpoint += every


def kept_precision_record(run_dir: Path, record: dict[str, Any], section: str = "precision") -> dict[str, Any]:
    """A resumed run's config.json "precision": the saved entry of every precision the resume kept (with
    the timings that chose it), the new one of a precision the resume changed (cuprl.precision resolves
    a saved value as "given", which would drop how the run's first start chose it). `section` "compile":
    the same for the compile record (config.json's "compile", one entry: record = {"compile": entry})."""
    try:
        saved = read_config(run_dir).get(section) or {}
    except CuprlError:
        return record
    if section == "compile":
        saved = {"compile": saved}
    if not isinstance(saved, dict):
        return record
    return {k: saved[k] if isinstance(saved.get(k), dict) and saved[k].get("value") == v.get("value") else v
            for k, v in record.items()}


def check_state_finite(state: Any, path: str = "") -> list[str]:
    """Names of the floating-point tensors (nested in dicts / lists) that hold NaN or infinity."""
    if isinstance(state, torch.Tensor):
        return [path or "tensor"] if state.is_floating_point() and not torch.isfinite(state).all() else []
    if isinstance(state, dict):
        return [b for k, v in state.items() for b in check_state_finite(v, f"{path}.{k}" if path else str(k))]
    if isinstance(state, (list, tuple)):
        return [b for i, v in enumerate(state) for b in check_state_finite(v, f"{path}[{i}]")]
    return []


def first_non_finite(rows: np.ndarray) -> tuple[int, int, float] | None:
    """(row, column, value) of the first non-finite entry of a 2-D array, in row order, or None."""
    bad = ~np.isfinite(rows)
    if not bad.any():
        return None
    row, col = (int(i) for i in np.argwhere(bad)[0])
    return row, col, float(rows[row, col])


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


class RunSkeleton:
    """One run of any method. `Trainer(cfg).run()` trains, or resumes when cfg.resume is set."""

    non_finite_hint = "(try a lower learning rate; a resume may lower learning rates)"
    evaluate_at_budget = True
    """evaluate inside the loop when the budget is reached (else after the last iteration's update)"""
    defer_writes = False
    """build the run without writing its directory; `commit()` writes it (a group commits every run only
    once every run of the group passed its checks: cuprl.training.group)"""

    def __init__(self, cfg: TrainConfig, sources: list[SourcePolicy] | None = None):
        validate_config(cfg, sources_given=bool(sources))
        self.cfg = cfg
        self.method = method(cfg.algo)
        self.run_dir = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg)
        self._saved_config = prepare_run_dir(cfg, self.run_dir, self.resume_slack())
        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)
        self.allocator_record = keep_freed_memory()  # where tensors live, never what is computed
        random.seed(cfg.seed)
        np.random.seed(cfg.seed % 2**32)
        torch.manual_seed(cfg.seed)
        self.device = torch.device(cfg.device)
        self.pool = EnvPool(
            cfg.task, [derive_seed(cfg.seed, ENV_TAG, i) for i in range(cfg.num_envs)], fixed_goals=cfg.fixed_goals
        )
        spec = self.pool.spec
        # `auto` precisions become fp32 or bf16 here, by this machine's capability and a timing (cuprl.precision);
        # config.json records the resolved values and how they were chosen
        self.cfg, self.precision_record = resolve_precision(
            cfg, spec.observation_dim, spec.action_dim, self._saved_config)
        if self._saved_config is not None:
            self.precision_record = kept_precision_record(self.run_dir, self.precision_record)
        cfg = self.cfg
        if sources is None and self.method.uses_sources:
            from cuprl.sources.specs import load_sources

            sources = load_sources(cfg.source_specs(), spec.observation_dim, spec.action_dim, cfg.device)
        for s in sources or []:
            s.check_compatible(spec.observation_dim, spec.action_dim)
            check_source_outputs(s, spec.observation_dim, self.device)
        self.sources = list(sources or [])
        # `auto` compile becomes on or off here, by a timing cached per machine (cuprl.learners.compiled)
        self.cfg, self.compile_record = self.resolve_compile(spec)
        if self._saved_config is not None:  # as the precision record: how the first start chose it, if kept
            kept = kept_precision_record(self.run_dir, {"compile": self.compile_record}, section="compile")
            self.compile_record = kept["compile"]
        cfg = self.cfg
        self.learner = self.make_learner(spec)
        self.setup(spec)
        self.metrics = MetricsCSV(self.run_dir / "metrics.csv")
        self.step, self.next_eval, self.next_checkpoint = 0, cfg.eval_every, self.checkpoint_every
        self.elapsed, self.train_time = 0.0, 0.0
        self.last_eval: dict[str, float] = {}
        self.evaluator: Evaluator | None = None  # built at the first evaluation, rewound for each later one
        self.recent_episodes: list[dict[str, float]] = []
        self.obs: np.ndarray | None = None
        found = self.resume_checkpoint()
        self.restored = found is not None
        if found is not None:
            self._restore(*found)
            apply_resumable_changes(self, self._saved_config)
        else:
            self.obs = self.pool.reset()
            self.fresh_start()
        self.tb: Any = None
        if not self.defer_writes:
            self.commit()

    def commit(self) -> None:
        """The run's first writes, once every start-up check passed: make and lock the run directory,
        truncate metrics.csv to the restored step (a resume redoes the rows after its checkpoint; a run
        killed before its first checkpoint redoes them all), open TensorBoard, write config.json."""
        cfg, spec = self.cfg, self.pool.spec
        commit_run_dir(self.run_dir)
        if self.restored:
            self.metrics.truncate_after(self.step)
        elif self.metrics.rows:
            self.metrics.truncate_after(0)
        from torch.utils.tensorboard import SummaryWriter

        self.tb = SummaryWriter(str(self.run_dir / "tb"), purge_step=self.step or None)
        write_config(self.run_dir, to_dict(cfg), {
            "seed": cfg.seed,
            "env_spec": dataclasses.asdict(spec),
            "sources": [s.name for s in self.sources],
            "resumed_from_step": self.step,
            "resumes": resume_record(self.run_dir, cfg, self._saved_config, self.step),
            "precision": self.precision_record,
            "compile": self.compile_record,
            "allocator": self.allocator_record,
        })

    def resume_checkpoint(self) -> tuple[Path, dict] | None:
        """The checkpoint a resume restores, as (path, loaded state), or None for a fresh start: the newest
        one that loads (`load_resumable_checkpoint`). A group overrides it with the step all its runs hold."""
        if self.cfg.resume and latest_checkpoint(self.run_dir) is not None:
            return load_resumable_checkpoint(self.run_dir)
        return None

    # ----- callbacks a trainer fills in ---------------------------------------------------------------
    def resume_slack(self) -> int:
        """Env steps a checkpoint may come after its due step (the collection unit)."""
        return self.cfg.num_envs

    def resolve_compile(self, spec: EnvSpec) -> tuple[TrainConfig, dict[str, Any]]:
        """The run's config with `compile` resolved, and config.json's record of how. Only SAC's and CUP's
        stacked updates compile (cuprl.learners.compiled); every other method runs eager."""
        from cuprl.learners.compiled import eager_record

        return dataclasses.replace(self.cfg, compile="off"), eager_record(self.cfg)

    def make_learner(self, spec: EnvSpec) -> Any:
        raise NotImplementedError

    def setup(self, spec: EnvSpec) -> None:
        """The trainer's own buffers, generators and accumulators (before any restore)."""

    def fresh_start(self) -> None:
        """A new run, after the env copies' first reset."""

    def iteration(self, tick: Callable[[], None]) -> None:
        """Collect and update; call `tick()` after every env step of all copies."""
        raise NotImplementedError

    def interval_means(self) -> dict[str, float]:
        """The logged training values averaged over the evaluation interval, then reset."""
        return {}

    def check_accumulated(self) -> None:
        """Stop (CuprlError) if a logged loss went non-finite."""

    def eval_policy(self) -> Callable[[np.ndarray], np.ndarray]:
        return self.learner.eval_policy()

    def policy_card(self) -> dict:
        return self.learner.policy_card()

    def extra_state(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """(checkpoint entries, JSON meta entries) beyond the common ones."""
        return {}, {}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        """Checkpoint entries that must fit this run (errors become 'does not fit this run')."""

    def restore_extra(self, state: dict[str, Any], meta: dict[str, Any]) -> None:
        """Everything else `extra_state` saved."""

    # ----- checkpoints ----------------------------------------------------------------------------------
    @property
    def checkpoint_every(self) -> int:
        return self.cfg.checkpoint_every or self.cfg.eval_every

    def _state(self) -> dict[str, Any]:
        extra, extra_meta = self.extra_state()
        meta = {
            "step": self.step,
            "next_eval": self.next_eval,
            "next_checkpoint": self.next_checkpoint,
            "elapsed": self.elapsed,
            "train_time": self.train_time,
            "last_eval": self.last_eval,
            "recent_episodes": self.recent_episodes,
            **extra_meta,
            "pool": self.pool.state_dict(),
        }
        return {"learner": self.learner.state_dict(), **extra, "torch_rng": self.global_rng_state(),
                "meta_json": json.dumps(meta)}

    def global_rng_state(self) -> torch.Tensor:
        """The global torch generator's state a checkpoint saves (the one-run learners draw from it)."""
        return torch.get_rng_state()

    def _restore(self, path: Path, state: dict) -> None:
        """Restore the run from `state`, loaded from the checkpoint `path`. Writes nothing (`commit` then
        truncates metrics.csv to the restored step)."""
        try:
            self.learner.load_state_dict(state["learner"])
            self.load_extra_state(state)
            meta = json.loads(state["meta_json"])
            self.obs = self.pool.load_state_dict(meta["pool"])
        except (KeyError, ValueError, RuntimeError) as e:
            raise CuprlError(f"checkpoint {path} does not fit this run ({type(e).__name__}: {e})") from None
        torch.set_rng_state(state["torch_rng"])
        self.restore_extra(state, meta)
        self.step, self.next_eval = int(meta["step"]), int(meta["next_eval"])
        self.next_checkpoint = int(meta["next_checkpoint"])
        self.elapsed, self.train_time = float(meta["elapsed"]), float(meta["train_time"])
        self.last_eval, self.recent_episodes = meta["last_eval"], meta["recent_episodes"]
        check_resume_steps(self.cfg, self.step, path)

    def save(self) -> Path:
        """Checkpoint now, unless the state went non-finite: then stop with the last good one kept."""
        self.check_accumulated()
        state = self._state()
        bad = check_state_finite(state["learner"])
        if bad:
            self.stop_non_finite(bad)
        return save_checkpoint(self.run_dir, self.step, state)

    def stop_non_finite(self, bad: list[str]) -> None:
        """Stop with one line naming the cause: a non-finite observation or reward from the environment,
        else a source's non-finite outputs, else the learning rates (and bf16, in a bf16 run)."""
        ckpt = latest_checkpoint(self.run_dir)
        kept = f"the checkpoint {ckpt.name} is kept" if ckpt else "no checkpoint was written yet"
        shown = ", ".join(bad[:3]) + (f" and {len(bad) - 3} more" if len(bad) > 3 else "")
        from_env = self.non_finite_env_data()
        if from_env:  # then neither the learning rate nor the precision is the cause
            raise CuprlError(f"non-finite {shown} near step {self.step}: the environment returned {from_env}; "
                             f"training stopped, {kept} (a task's observations and rewards must be finite numbers)")
        hint = self.non_finite_hint
        culprit = self.non_finite_source()
        if culprit:  # then the learning rate is not the cause: say which source's outputs were
            hint = f"(source {culprit}; a source must return finite (mean, log_std))"
        raise CuprlError(f"non-finite {shown} near step {self.step}; training stopped, {kept} {hint}")

    def non_finite_env_data(self) -> str | None:
        """The first non-finite observation or reward the environment returned, with its step (e.g.
        "a non-finite observation (obs[3] = nan) at step 121"), or None. Here the envs' current
        observations; a trainer that stores transitions searches them (oldest first) too."""
        if self.obs is None:
            return None
        problem = first_non_finite(np.asarray(self.obs, dtype=np.float64).reshape(len(self.obs), -1))
        if problem is None:
            return None
        _, col, value = problem
        return f"a non-finite observation (obs[{col}] = {value}) at step {self.step}"

    def recent_observations(self) -> torch.Tensor:
        """Observations to re-run the sources on when the losses go non-finite: the envs' current ones
        (a trainer with a replay buffer adds its newest)."""
        return torch.as_tensor(np.asarray(self.obs), dtype=torch.float32, device=self.device)

    def non_finite_source(self) -> str | None:
        """The first source whose outputs are non-finite on `recent_observations()`, with what it
        returned, or None."""
        if not self.sources or self.obs is None:
            return None
        batch = self.recent_observations()
        for s in self.sources:
            problem = source_output_problem(s, batch)
            if problem:
                return f"{s.name!r} {problem}"
        return None

    # ----- evaluation, export -------------------------------------------------------------------------
    def evaluate_and_log(self, interval_steps: int, interval_time: float) -> dict[str, float]:
        self.check_accumulated()
        cfg = self.cfg
        if self.evaluator is None:  # cfg is final by now (a resume's changes were applied in __init__)
            self.evaluator = Evaluator(cfg.task, cfg.seed, cfg.eval_episodes, fixed_goals=cfg.fixed_goals)
        result = self.evaluator(self.eval_policy())
        row = eval_row(self.step, result, self.elapsed, interval_steps, interval_time, self.recent_episodes)
        row.update(self.interval_means())
        row["num_updates"] = self.learner.num_updates
        log_row(self.metrics, self.tb, row)
        self.last_eval = {"step": self.step, "success_rate": result.success_rate, "return": result.mean_return}
        self.recent_episodes = []
        return row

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
            **self.policy_card(),  # e.g. MULTIPOLAR: kind "multipolar" and its source specs
        })

    # ----- the loop -------------------------------------------------------------------------------------
    def run(self, on_progress: Callable[[int, dict[str, float]], None] | None = None) -> dict[str, Any]:
        """Train to cfg.steps. `on_progress(step, last_eval)` is called every 100 transitions or so and
        after each evaluation. Wall time (time_s) counts everything, train time (steps_per_s) collection
        and updates only."""
        with self.running(on_progress):
            while self.step < self.cfg.steps:
                self.iteration(self.tick)
                self.end_iteration()
        return self.finish()

    # The loop's pieces, also driven by cuprl.training.group (several runs of one process in lockstep).
    @contextlib.contextmanager
    def running(self, on_progress: Callable[[int, dict[str, float]], None] | None = None, show_bar: bool = True,
                tag: str = ""):
        """Around the loop: the progress display and the time accounting; at the end, the last
        evaluation and checkpoint if the loop did not just make them."""
        from cuprl.training.progress import Progress

        self._on_progress = on_progress
        self._mark = {"step": self.step, "train_time": self.train_time, "t": time.perf_counter()}
        with Progress(self.cfg, self.run_dir, start=self.step, show_bar=show_bar, tag=tag) as self._progress:
            yield self
            if not self.last_eval or self.last_eval.get("step") != self.step:
                self.evaluate_now()
                self.save()

    def account(self, train: bool = True) -> None:
        now = time.perf_counter()
        if train:
            self.train_time += now - self._mark["t"]
        self.elapsed += now - self._mark["t"]
        self._mark["t"] = now

    def evaluate_now(self) -> None:
        mark = self._mark
        row = self.evaluate_and_log(self.step - int(mark["step"]), self.train_time - mark["train_time"])
        self._progress.log_row(row)
        if self._on_progress is not None:
            self._on_progress(self.step, self.last_eval)
        mark["step"], mark["train_time"] = self.step, self.train_time
        while self.next_eval <= self.step:
            self.next_eval += self.cfg.eval_every
        self.account(train=False)

    def tick(self) -> None:
        """After every env step of all copies: time, progress, and the evaluation when one is due."""
        self.account()
        self._progress.update(self.step, self.last_eval.get("success_rate"))
        if self._on_progress is not None and self.step % 100 < self.cfg.num_envs:
            self._on_progress(self.step, self.last_eval)
        if self.step >= self.next_eval or (self.evaluate_at_budget and self.step >= self.cfg.steps):
            self.evaluate_now()

    def end_iteration(self) -> None:
        """After each iteration: the checkpoint when one is due."""
        self.account()
        if self.step >= self.next_checkpoint or self.step >= self.cfg.steps:
            self.save()
            self.account(train=False)
            while self.next_checkpoint <= self.step:
                self.next_checkpoint += self.checkpoint_every

    def finish(self) -> dict[str, Any]:
        """After the loop: export the policy, close envs and logs; the final evaluation."""
        self.export_policy()
        self.pool.close()
        if self.evaluator is not None:
            self.evaluator.close()
        self.tb.close()
        from cuprl.training.rundir import release_run_dir_lock

        release_run_dir_lock(self.run_dir)  # taken when the run directory was prepared (or first written)
        return {"run_dir": str(self.run_dir), "step": self.step, **self.last_eval}
