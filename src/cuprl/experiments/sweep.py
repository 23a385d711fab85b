"""Run a grid of runs (an expanded experiment) locally in spawned processes, or as Ray tasks.

Why it is built this way:
- *Resumable.* A sweep is a list of run directories. A run whose exported policy card says it
  reached its step budget is skipped; one with a config.json but no policy is continued from its
  latest checkpoint (`cfg.resume=True`), so killing a sweep and starting it again loses at most
  the transitions since each run's last checkpoint.
- *Failures stay local.* Each run executes in its own process (local) or Ray task; an exception,
  or a process that dies outright, marks that run failed in `sweep_status.json` and the others go
  on. A failed run is retried by the next sweep.

This module is the public face: `run_sweep` puts together the pieces, each with one job —
`sweep_state` (run states, the status file, stale drivers), `sweep_worker` (one run inside a worker),
`sweep_backends` (how runs are launched), `sweep_scheduler` (which run next, slots, interruption) and
`sweep_display` (what is printed). Their public names are re-exported here.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import TYPE_CHECKING

from cuprl.errors import CuprlError
from cuprl.experiments.grid import RunSpec
from cuprl.experiments.sweep_backends import (
    Backend,
    LocalBackend,
    RayBackend,
    default_workers,
    make_backend,
    require_ray,
)
from cuprl.experiments.sweep_display import SweepDisplay, eta_line
from cuprl.experiments.sweep_scheduler import Packing, pack_jobs, plan_jobs, schedule
from cuprl.experiments.sweep_state import (
    EXPERIMENT_FILE,
    FINAL_STATES,
    STATUS_FILE,
    SweepSummary,
    config_conflict,
    finished_steps,
    now,
    plan,
    run_state,
    stale_status,
    start_summary,
    sweep_root,
)
from cuprl.experiments.sweep_worker import ProgressFn, execute_job, execute_run, lock_run_dir

if TYPE_CHECKING:
    from rich.console import Console

__all__ = [
    "EXPERIMENT_FILE", "FINAL_STATES", "STATUS_FILE", "Backend", "LocalBackend", "ProgressFn", "RayBackend",
    "SweepSummary", "config_conflict", "default_workers", "eta_line", "execute_job", "execute_run", "finished_steps",
    "lock_run_dir", "pack_jobs", "plan", "plan_jobs", "resolve_once", "run_state", "run_sweep", "stale_status",
    "sweep_root",
]


def run_sweep(
    runs: Sequence[RunSpec],
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    gpus_per_run: float | None = None,
    ea: bool = True,
    show_progress: bool = True,
    console: Console | None = None,
    pack: bool = True,
) -> SweepSummary:
    """Train every run not finished yet; returns when all are done or failed.

    `pack`: runs that differ only in their seed train together in one process, their networks stacked,
    cut into jobs by their cost on this machine so that no core idles while work is pending
    (`sweep_scheduler.plan_jobs`); False gives every run a process of its own.

    Every `auto` precision is resolved here, once (`resolve_once`), and handed to the workers as an explicit
    value, so the runs of one sweep never mix precisions.

    Finished runs are skipped, interrupted ones resumed, and each failure is recorded in
    OUT/<experiment>/sweep_status.json (with its error) while the other runs continue.
    """
    from rich.console import Console

    if not runs:
        raise CuprlError("the sweep has no runs")
    if backend not in ("local", "ray"):
        raise CuprlError(f"unknown backend {backend!r}; choose local or ray")
    if workers is not None and workers <= 0:
        raise CuprlError(f"--workers must be positive, got {workers}")
    if backend == "ray":
        require_ray()  # before the status file is written
    console = console or Console(stderr=True, soft_wrap=True)
    root = sweep_root(runs)
    specs = {r.key: r for r in runs}
    if len(specs) != len(runs):
        raise CuprlError("two runs of the sweep share a run directory")
    experiment = runs[0].experiment
    meta = {"experiment": experiment, "backend": backend, "address": address, "started": now(),
            "total": len(runs), "driver_pid": os.getpid()}
    summary, todo = start_summary(specs, root, meta)
    summary.write()
    display = SweepDisplay(console, specs, todo, show_progress)
    display.refused(summary)
    if not todo:
        display.nothing_to_train(root, summary)
        return summary
    if gpus_per_run is None:
        gpus_per_run = 1.0 if runs[0].config.device.startswith("cuda") else 0.0
    specs, decided = resolve_once(specs, todo)
    be = make_backend(backend, workers, address, gpus_per_run, ea)
    be.extra_meta = {key: {"precision": record} for key, record in decided.items()}  # config.json's reason
    display.starting(experiment, root, summary, be)
    if decided:
        summary.meta["precision"] = _precision_summary(decided)
        display.precision(summary.meta["precision"])
    jobs: list = list(todo)
    if pack:
        packing = plan_jobs(specs, todo, workers or default_workers())
        jobs = packing.jobs
        if packing.record:  # how many seeds share a process, chosen by their cost on this machine
            summary.meta["seeds_per_process"] = packing.record
            display.packing(packing.record)
        summary.meta["expected"] = _expected(packing)
        summary.write()
        display.expected_from_probe(packing)
    with display:
        schedule(summary, specs, jobs, be, display)
    display.ended(experiment, summary)
    return summary


def resolve_once(specs: dict[str, RunSpec], todo: Sequence[str]) -> tuple[dict[str, RunSpec], dict[str, dict]]:
    """`specs` with every `auto` precision of the runs to train resolved here, in the driver, once per distinct
    config (cuprl.precision: the per-machine cache), and set explicitly in the configs the workers get; and,
    per run, the driver's records (for config.json). A run with a saved config.json keeps `auto`: a resume
    takes its saved value, so a run never changes precision midway."""
    import dataclasses

    from cuprl.experiments.sweep_scheduler import _spec_of
    from cuprl.precision import resolve_precision

    out, records = dict(specs), {}
    seen: dict[tuple, tuple] = {}
    for key in todo:
        spec = specs[key]
        cfg = spec.config
        if "auto" not in (cfg.sac.precision, cfg.cup.score_precision) or (spec.run_dir / "config.json").exists():
            continue
        try:
            env = _spec_of(cfg.task)
        except Exception:  # a task the driver cannot make: the worker resolves (and fails there, with its error)
            continue
        shape = (cfg.task, cfg.algo, cfg.device, cfg.sac.precision, cfg.cup.score_precision, tuple(cfg.sac.hidden),
                 cfg.sac.batch_size, cfg.cup.num_samples, len(cfg.source_specs()))
        if shape not in seen:
            resolved, record = resolve_precision(cfg, env.observation_dim, env.action_dim)
            seen[shape] = (resolved.sac.precision, resolved.cup.score_precision, record)
        sac_p, score_p, record = seen[shape]
        was = {"sac.precision": cfg.sac.precision, "cup.score_precision": cfg.cup.score_precision}
        out[key] = dataclasses.replace(spec, config=dataclasses.replace(
            cfg, sac=dataclasses.replace(cfg.sac, precision=sac_p),
            cup=dataclasses.replace(cfg.cup, score_precision=score_p)))
        records[key] = {k: r for k, r in record.items() if was.get(k) == "auto"}
    return out, records


def _precision_summary(decided: dict[str, dict]) -> dict[str, str]:
    """Per setting, the values the driver gave the runs (one value each, unless the configs differ)."""
    values: dict[str, set[str]] = {}
    for record in decided.values():
        for name, r in record.items():
            values.setdefault(name, set()).add(f"{r['value']} ({r['how']})")
    return {name: "; ".join(sorted(v)) for name, v in values.items()}


def _expected(packing: Packing) -> dict:
    return {"wall_s": round(packing.wall_s, 1), "core_s": round(packing.core_s, 1),
            "loads_s": [round(x, 1) for x in packing.loads], "source": packing.source,
            "jobs": [[len(j), round(s, 1)] for j, s in zip(packing.jobs, packing.seconds, strict=True)]}
