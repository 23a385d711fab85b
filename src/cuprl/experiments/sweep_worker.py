"""One run of a sweep, inside whatever worker a backend gave it: train or resume it, never raise.

It runs in a spawned process or a Ray task, so it takes and returns plain JSON-able data; one torch
thread per run, because on a CPU box the runs are the parallelism (docs/design.md, Threads). The
run directory is locked while it trains (the lock `cuprl train` takes too), so two sweeps, or a sweep and a
`cuprl train`, never train one run at once.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from cuprl.config import from_dict
from cuprl.errors import CuprlError
from cuprl.experiments.sweep_state import EXPERIMENT_FILE

ProgressFn = Callable[[int, "float | None"], None]


def execute_run(cfg_dict: dict, meta: dict, report: ProgressFn | None = None, ea: bool = True) -> dict[str, Any]:
    """Train (or resume) one run; never raises for a failure of the run itself (`execute_job` of one)."""
    key = "run"
    return execute_job([cfg_dict], [meta], [key], (lambda k, s, ev: report(s, ev)) if report else None, ea)[key]


JobProgressFn = Callable[[str, int, "float | None"], None]


def execute_job(cfg_dicts: list[dict], metas: list[dict], keys: list[str], report: JobProgressFn | None = None,
                ea: bool = True) -> dict[str, dict[str, Any]]:
    """Train (or resume) the runs of one job: one run, or several seeds of one config trained together in
    stacked networks (cuprl.training.group). Never raises for a failure of the runs: a failure fails every
    run of the job (a group stops as one), with its error. Returns key -> result.

    A CUP run that finishes also records its sources' expected advantage along one evaluation episode
    (analysis/ea_along_episode.csv), which `cuprl report` plots.
    """
    import torch

    from cuprl.policies.export import atomic_write_json
    from cuprl.precision import decided_by_driver
    from cuprl.training.group import train_group
    from cuprl.training.loop import train
    from cuprl.training.rundir import hold_run_dir, latest_checkpoint

    torch.set_num_threads(1)
    t0 = time.time()
    cfgs = [from_dict(d) for d in cfg_dicts]
    metas = [dict(m) for m in metas]
    decided = [m.pop("precision", None) for m in metas]  # the driver's choice (one per job: one config)
    outs: dict[str, dict[str, Any]] = {k: {"run_dir": str(c.run_dir or "")} for k, c in zip(keys, cfgs, strict=True)}
    lock = contextlib.ExitStack()  # the run directories' locks (the ones `train` takes), held to the end
    try:
        for i, (key, cfg) in enumerate(zip(keys, cfgs, strict=True)):
            run_dir = Path(cfg.run_dir or "")
            run_dir.mkdir(parents=True, exist_ok=True)
            lock.enter_context(hold_run_dir(run_dir, take_now=True))  # before experiment.json is written
            atomic_write_json(run_dir / EXPERIMENT_FILE, metas[i])
            if (run_dir / "config.json").exists():
                if latest_checkpoint(run_dir) is None:
                    # killed before its first checkpoint: start over, without the orphaned evaluation rows
                    (run_dir / "metrics.csv").unlink(missing_ok=True)
                cfgs[i] = dataclasses.replace(cfg, resume=True)
                outs[key]["resumed"] = True
            if report is not None:
                report(key, 0, None)
        with decided_by_driver(decided[0]):  # config.json records the driver's reason, not "given"
            if len(cfgs) == 1:
                progress = (lambda s, ev: report(keys[0], s, ev.get("success_rate"))) if report else None
                results = [train(cfgs[0], on_progress=progress)]
            else:
                progress = [(lambda s, ev, k=k: report(k, s, ev.get("success_rate"))) for k in keys] \
                    if report else None
                results = train_group(cfgs, on_progress=progress)
        for key, result in zip(keys, results, strict=True):
            outs[key].update(status="done", step=int(result["step"]), success=result.get("success_rate"),
                             wall_s=round(time.time() - t0, 2), group=len(keys))
    except Exception as e:  # any failure of the job is reported, never propagated to the sweep
        error = str(e) if isinstance(e, CuprlError) else f"{type(e).__name__}: {e}"
        for out in outs.values():
            out.update(status="failed", error=error, traceback=traceback.format_exc(limit=8)[-4000:],
                       wall_s=round(time.time() - t0, 2))
        lock.close()
        return outs
    try:
        for key, cfg in zip(keys, cfgs, strict=True):
            if not (ea and cfg.algo == "cup"):
                continue
            try:
                from cuprl.analysis.expected_advantage import ea_along_episode, write_ea

                meta = metas[keys.index(key)]
                rows = ea_along_episode(Path(cfg.run_dir or ""))
                if rows:
                    write_ea(rows, Path(cfg.run_dir or "") / "analysis",
                             title=f"{cfg.task} {meta.get('variant', cfg.algo)} s{cfg.seed}")
            except Exception as e:  # the run itself is fine; only its EA figure is missing
                outs[key]["ea_error"] = f"{type(e).__name__}: {e}"
    finally:
        lock.close()
    return outs


def lock_run_dir(run_dir: Path) -> IO[str] | None:
    """An exclusive lock on RUN_DIR/.lock as an open file (closing it lets go), as another process
    training the run holds it: `train` (cuprl.training.rundir.hold_run_dir) then refuses the run,
    naming the holder's pid. The lock dies with its process (flock), so a killed run never leaves a
    stale lock behind. None where the filesystem has no flock."""
    from cuprl.training.rundir import flock_run_dir

    fd = flock_run_dir(Path(run_dir))
    return None if fd is None else os.fdopen(fd, "r+")
