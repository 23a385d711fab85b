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
    load_resumable_checkpoint,
    read_config,
    save_checkpoint,
    write_config,
)

ENV_TAG, ACTION_TAG, BUFFER_TAG = 1, 3, 4
# Fields that may change when a run is resumed (applied, and recorded in config.json under "resumes");
# any other difference is refused. Dotted names are fields of a section. Everything here changes how
# far the run goes, how it is watched, where it runs or the optimisers' step sizes; nothing changes
# what was collected or the shape of any network or buffer.
RESUMABLE_CHANGES = {
    "steps", "resume", "progress", "device", "torch_threads", "run_dir",
    "eval_every", "eval_episodes", "checkpoint_every",
    "sac.actor_lr", "sac.critic_lr", "sac.alpha_lr",
    "ptf.option_lr", "ptf.termination_lr",
    "haar.high_lr", "haar.high_alpha_lr",
    "mamba.policy_lr", "mamba.value_lr",
}
# optimiser attribute of a learner -> the config field holding its learning rate
_OPTIMIZER_LR = {
    "critic_opt": "sac.critic_lr", "alpha_opt": "sac.alpha_lr",
    "option_q_opt": "ptf.option_lr", "option_beta_opt": "ptf.termination_lr",
    "high_opt": "haar.high_lr", "high_alpha_opt": "haar.high_alpha_lr",
}
_TMP_NAMES = ("config.json", "metrics.csv", "policy.json", "policy.safetensors")


def validate_config(cfg: TrainConfig, sources_given: bool = False) -> None:
    """One-line CuprlErrors for values no run can use (cuprl.validation has every check)."""
    from cuprl.validation import validate_train_config

    validate_task(cfg.task)
    validate_train_config(cfg)
    if cfg.algo in SOURCE_ALGOS and not (cfg.source_specs() or sources_given):
        raise CuprlError(f"--algo {cfg.algo} needs --sources (e.g. --sources zoo:reach-v3,zoo:push-v3)")


def default_run_dir(cfg: TrainConfig) -> Path:
    return Path("runs") / f"{cfg.task}-{cfg.algo}-s{cfg.seed}"


def _flatten(d: dict, defaults: dict, prefix: str = "") -> dict[str, Any]:
    """{"sac": {"gamma": 0.99}} -> {"sac.gamma": 0.99}; keys missing from `d` take `defaults`
    (a section or field added to TrainConfig after the run was made counts as its default)."""
    out: dict[str, Any] = {}
    for k, default in defaults.items():
        v = d.get(k, default) if isinstance(d, dict) else default
        if isinstance(default, dict):
            out.update(_flatten(v if isinstance(v, dict) else {}, default, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def config_differences(now: dict, saved: dict) -> list[tuple[str, Any, Any]]:
    """(dotted field, value now, saved value) for every field of two config dicts that differs."""
    defaults = to_dict(TrainConfig())
    a, b = _flatten(now, defaults), _flatten(saved, defaults)
    return [(k, a[k], b[k]) for k in sorted(a) if json.dumps(a[k]) != json.dumps(b[k])]


def _show(value: Any) -> str:
    if isinstance(value, (list, tuple)):
        return " ".join(map(str, value)) or "(none)"
    return str(value)


def _check_writable(d: Path) -> None:
    """`d` (or, when it does not exist yet, the folder it would be made in) is a writable folder."""
    if d.exists() and not d.is_dir():
        raise CuprlError(f"--run-dir {d} exists and is not a directory; choose another --run-dir")
    probe = d
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise CuprlError(f"--run-dir {d}: {probe} is a file, not a directory; choose another --run-dir")
    import tempfile

    try:
        with tempfile.TemporaryFile(dir=probe):
            pass
    except OSError as e:
        raise CuprlError(f"--run-dir {d}: cannot write in {probe} ({e.strerror}); choose a writable --run-dir") \
            from None


def _remove_stale_temp_files(d: Path) -> None:
    """Temp files of writes that a kill interrupted (atomic writes leave `.NAME.*.tmp` beside NAME)."""
    from cuprl.training.rundir import checkpoint_dir

    for folder in (d, checkpoint_dir(d)):
        if not folder.is_dir():
            continue
        for p in folder.glob(".*.tmp"):
            name = p.name[1:]
            if name.startswith(("step_", *_TMP_NAMES)) and p.is_file():
                p.unlink(missing_ok=True)


def prepare_run_dir(cfg: TrainConfig, d: Path) -> dict | None:
    """Check `d` before anything is written: refuse to overwrite a run without --resume, to resume
    with changed settings (naming each; RESUMABLE_CHANGES may change), or to resume a run whose
    checkpoints are gone but whose results are there. Returns the saved config when resuming.
    Creates nothing (the trainer's first write makes `d`), so a run refused later leaves no folder.
    Shared by the off-policy Trainer and the on-policy trainer (cuprl.training.onpolicy)."""
    _check_writable(d)
    has_run = (d / "config.json").exists() or latest_checkpoint(d) is not None
    if has_run and not cfg.resume:
        raise CuprlError(
            f"run directory {d} already holds a run; pass --resume to continue it, or choose another --run-dir"
        )
    if not (cfg.resume and has_run):
        return None
    saved = read_config(d)["config"]
    diff = [(k, a, b) for k, a, b in config_differences(to_dict(cfg), saved) if k not in RESUMABLE_CHANGES]
    if diff:
        shown = ", ".join(f"{k.replace('_', '-')} {_show(a)} (saved: {_show(b)})" for k, a, b in diff)
        raise CuprlError(
            f"cannot resume {d}: {shown} differ from the saved run; a resumed run may change only "
            "--steps, --eval-every, --eval-episodes, --checkpoint-every, learning rates, --device, "
            "--torch-threads and --progress (start a new run with another --run-dir to change the rest)"
        )
    if latest_checkpoint(d) is None:
        _refuse_resume_without_checkpoint(cfg, d, saved)
    _remove_stale_temp_files(d)
    return saved


def _refuse_resume_without_checkpoint(cfg: TrainConfig, d: Path, saved: dict) -> None:
    """A run with no checkpoint restarts from step 0, which is right only if it never got past its
    first checkpoint (killed before, or between logging and saving it); otherwise its checkpoints
    were deleted and a restart would redo and overwrite its results."""
    from cuprl.training.rundir import read_metrics

    steps = [int(r["step"]) for r in read_metrics(d) if math.isfinite(r.get("step", math.nan))]
    every = saved.get("checkpoint_every") or saved.get("eval_every") or cfg.eval_every
    slack = cfg.mamba.batch_steps if cfg.algo == "mamba" else cfg.num_envs
    exported = (d / "policy.json").exists()
    if exported or (steps and max(steps) >= every + slack):
        what = [f"metrics.csv runs to step {max(steps)}"] if steps else []
        what += ["its policy was exported"] if exported else []
        raise CuprlError(
            f"cannot resume {d}: it has no checkpoint ({d / 'checkpoints'} is empty or missing) but "
            f"{' and '.join(what)}; resuming would redo and overwrite them. Restore the checkpoint, or start a "
            "new run with another --run-dir"
        )


def apply_resumable_changes(trainer: Any, saved: dict | None) -> None:
    """After a checkpoint is restored: give the optimisers the configured learning rates and put the
    evaluation / checkpoint schedule on the configured cadence (both may differ from the saved run)."""
    cfg = trainer.cfg
    flat = _flatten(to_dict(cfg), to_dict(TrainConfig()))
    learner = trainer.learner
    opts = {**_OPTIMIZER_LR, "actor_opt": "mamba.policy_lr" if cfg.algo == "mamba" else "sac.actor_lr"}
    for attr, key in opts.items():
        opt = getattr(learner, attr, None)
        if isinstance(opt, torch.optim.Optimizer):
            for group in opt.param_groups:
                group["lr"] = flat[key]
    for opt in getattr(learner, "value_opts", None) or []:
        for group in opt.param_groups:
            group["lr"] = cfg.mamba.value_lr
    saved = saved or {}
    if saved.get("eval_every", cfg.eval_every) != cfg.eval_every:
        trainer.next_eval = (trainer.step // cfg.eval_every + 1) * cfg.eval_every
    every = cfg.checkpoint_every or cfg.eval_every
    if (saved.get("checkpoint_every") or saved.get("eval_every", cfg.eval_every)) != every:
        trainer.next_checkpoint = (trainer.step // every + 1) * every
    while trainer.next_checkpoint <= trainer.step:  # written by older versions: the restored step itself
        trainer.next_checkpoint += every


def resume_record(run_dir: Path, cfg: TrainConfig, saved: dict | None, step: int) -> list[dict]:
    """config.json's "resumes": one entry per resume, with the settings it changed (old, new)."""
    if saved is None:
        return []
    try:
        history = list(read_config(run_dir).get("resumes", []))
    except CuprlError:
        history = []
    changed = {
        k: [b, a] for k, a, b in config_differences(to_dict(cfg), saved) if k not in ("resume", "run_dir")
    }
    return [*history, {"at_step": step, "changed": changed}]


def check_resume_steps(cfg: TrainConfig, step: int, path: Path) -> None:
    if cfg.steps < step:
        raise CuprlError(
            f"--steps {cfg.steps} is below the step of the checkpoint {path.name} ({step}); "
            f"a resumed run can only go on: pass --steps {step} or more"
        )


def check_state_finite(state: Any, path: str = "") -> list[str]:
    """Names of the floating-point tensors (nested in dicts / lists) that hold NaN or infinity."""
    if isinstance(state, torch.Tensor):
        return [path or "tensor"] if state.is_floating_point() and not torch.isfinite(state).all() else []
    if isinstance(state, dict):
        return [b for k, v in state.items() for b in check_state_finite(v, f"{path}.{k}" if path else str(k))]
    if isinstance(state, (list, tuple)):
        return [b for i, v in enumerate(state) for b in check_state_finite(v, f"{path}[{i}]")]
    return []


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
        self._saved_config = self._prepare_run_dir()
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
        self.accum_counts: dict[str, int] = {}
        self.accum_count = 0
        self.obs: np.ndarray | None = None
        if cfg.resume and latest_checkpoint(self.run_dir) is not None:
            self._restore(latest_checkpoint(self.run_dir))
            apply_resumable_changes(self, self._saved_config)
        else:
            self.obs = self.pool.reset()
            if self.metrics.rows:  # killed before its first checkpoint: those rows are redone
                self.metrics.truncate_after(0)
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
                "resumes": resume_record(self.run_dir, cfg, self._saved_config, self.step),
            },
        )

    # ----- run directory ---------------------------------------------------------------------------
    def _checkpoint_every(self) -> int:
        return self.cfg.checkpoint_every or self.cfg.eval_every

    def _prepare_run_dir(self) -> dict | None:
        return prepare_run_dir(self.cfg, self.run_dir)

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
            "accum_counts": self.accum_counts,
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
        path, state = load_resumable_checkpoint(self.run_dir)
        try:
            self.learner.load_state_dict(state["learner"])
            self.buffer.load_state_dict(state["buffer"])
            meta = json.loads(state["meta_json"])
            self.obs = self.pool.load_state_dict(meta["pool"])
        except (KeyError, ValueError, RuntimeError) as e:
            raise CuprlError(f"checkpoint {path} does not fit this run ({type(e).__name__}: {e})") from None
        torch.set_rng_state(state["torch_rng"])
        self.accum, self.accum_count = dict(state["accum"]), int(meta["accum_count"])
        self.accum_counts = meta.get("accum_counts", dict.fromkeys(self.accum, self.accum_count))
        self.action_rng.bit_generator.state = meta["action_rng"]
        self.step, self.next_eval = int(meta["step"]), int(meta["next_eval"])
        self.next_checkpoint = int(meta["next_checkpoint"])
        self.elapsed, self.train_time = float(meta["elapsed"]), float(meta["train_time"])
        self.last_eval, self.recent_episodes = meta["last_eval"], meta["recent_episodes"]
        check_resume_steps(self.cfg, self.step, path)
        self.metrics.truncate_after(self.step)

    def save(self) -> Path:
        """Checkpoint now, unless the state went non-finite: then stop with the last good one kept."""
        self._check_finite()
        state = self._state()
        bad = check_state_finite(state["learner"])
        if bad:
            self._stop_non_finite(bad)
        return save_checkpoint(self.run_dir, self.step, state)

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
            for k, v in info.items():  # sums and per-key counts: some keys come only from some updates
                self.accum[k] = self.accum[k] + v if k in self.accum else v.clone()
                self.accum_counts[k] = self.accum_counts.get(k, 0) + 1
            self.accum_count += 1
            if self.learner.num_updates % 1000 == 0:
                self._check_finite()

    def _check_finite(self) -> None:
        bad = [k for k, v in self.accum.items() if k.startswith("loss/") and not torch.isfinite(v).all()]
        if bad:
            self._stop_non_finite(bad)

    def _stop_non_finite(self, bad: list[str]) -> None:
        ckpt = latest_checkpoint(self.run_dir)
        kept = f"the checkpoint {ckpt.name} is kept" if ckpt else "no checkpoint was written yet"
        shown = ", ".join(bad[:3]) + (f" and {len(bad) - 3} more" if len(bad) > 3 else "")
        raise CuprlError(
            f"non-finite {shown} near step {self.step}; training stopped, {kept} "
            "(try a lower learning rate or --sac.precision fp32; a resume may lower learning rates)"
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
            row.update({k: float(v) / self.accum_counts[k] for k, v in sorted(self.accum.items())})
        row["num_updates"] = self.learner.num_updates
        log_row(self.metrics, self.tb, row)
        self.last_eval = {"step": self.step, "success_rate": result.success_rate, "return": result.mean_return}
        self.accum, self.accum_counts, self.accum_count, self.recent_episodes = {}, {}, 0, []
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
