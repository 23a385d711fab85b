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
from cuprl.experiments.sweep_scheduler import pack_jobs, schedule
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
    "lock_run_dir", "pack_jobs", "plan", "run_state", "run_sweep", "stale_status", "sweep_root",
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

    `pack`: runs that differ only in their seed train together in one process, their networks stacked
    (`sweep_scheduler.pack_jobs`); False gives every run a process of its own.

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
    be = make_backend(backend, workers, address, gpus_per_run, ea)
    display.starting(experiment, root, summary, be)
    packing: dict[str, int] = {}
    jobs = pack_jobs(specs, todo, workers or default_workers(), record=packing) if pack else list(todo)
    if packing:  # how many seeds share a process, as this machine measured it (training.group.best_group_size)
        summary.meta["seeds_per_process"] = packing
        summary.write()
        display.packing(packing)
    with display:
        schedule(summary, specs, jobs, be, display)
    display.ended(experiment, summary)
    return summary
