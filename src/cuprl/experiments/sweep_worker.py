"""One run of a sweep, inside whatever worker a backend gave it: train or resume it, never raise.

It runs in a spawned process or a Ray task, so it takes and returns plain JSON-able data; one torch
thread per run, because on a CPU box the runs are the parallelism (docs/design.md, Threads). The
run directory is locked while it trains, so two sweeps never train one run at once.
"""

from __future__ import annotations

import dataclasses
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
    """Train (or resume) one run; never raises for a failure of the run itself.

    A CUP run that finishes also records its sources' expected advantage along one evaluation
    episode (analysis/ea_along_episode.csv), which `cuprl report` plots.
    """
    import torch

    from cuprl.policies.export import atomic_write_json
    from cuprl.training.loop import train
    from cuprl.training.rundir import latest_checkpoint

    torch.set_num_threads(1)
    t0 = time.time()
    cfg = from_dict(cfg_dict)
    run_dir = Path(cfg.run_dir or "")
    out: dict[str, Any] = {"run_dir": str(run_dir)}
    lock = None
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        lock = lock_run_dir(run_dir)
        atomic_write_json(run_dir / EXPERIMENT_FILE, meta)
        if (run_dir / "config.json").exists():
            if latest_checkpoint(run_dir) is None:
                # killed before its first checkpoint: start over, without the orphaned evaluation rows
                (run_dir / "metrics.csv").unlink(missing_ok=True)
            cfg = dataclasses.replace(cfg, resume=True)
            out["resumed"] = True
        if report is not None:
            report(0, None)
        result = train(cfg, on_progress=(lambda s, ev: report(s, ev.get("success_rate"))) if report else None)
        out.update(status="done", step=int(result["step"]), success=result.get("success_rate"),
                   wall_s=round(time.time() - t0, 2))
    except Exception as e:  # any failure of this run is reported, never propagated to the sweep
        out.update(status="failed", error=str(e) if isinstance(e, CuprlError) else f"{type(e).__name__}: {e}",
                   traceback=traceback.format_exc(limit=8)[-4000:], wall_s=round(time.time() - t0, 2))
        if lock is not None:
            lock.close()
        return out
    try:
        if ea and cfg.algo == "cup":
            from cuprl.analysis.expected_advantage import ea_along_episode, write_ea

            rows = ea_along_episode(run_dir)
            if rows:
                write_ea(rows, run_dir / "analysis", title=f"{cfg.task} {meta.get('variant', cfg.algo)} s{cfg.seed}")
    except Exception as e:  # the run itself is fine; only its EA figure is missing
        out["ea_error"] = f"{type(e).__name__}: {e}"
    finally:
        if lock is not None:
            lock.close()
    return out


def lock_run_dir(run_dir: Path) -> IO[str] | None:
    """Hold an exclusive lock on RUN_DIR/.lock while training, so two sweeps never train one run at once.

    The lock dies with its process (flock), so a killed run never leaves a stale lock behind. Where
    the filesystem has no flock the run goes on unlocked.
    """
    try:
        import fcntl
    except ImportError:  # Windows
        return None
    f = open(run_dir / ".lock", "w")  # held open for the whole run
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        raise CuprlError(f"{run_dir} is being trained by another process right now (its .lock is held)") from None
    except OSError:
        return f
    return f
