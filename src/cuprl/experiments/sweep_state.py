"""What the disk says about a sweep's runs: each run's state, the sweep's status file, stale drivers.

A run directory is new, interrupted (config.json but no finished policy card: resume it from its
checkpoint), finished, or holds a run with other settings (conflict). OUT/<experiment>/sweep_status.json
is rewritten atomically on every change, so another shell (or a crashed driver's successor) can always
read which runs are done, running, failed or pending; `stale_status` spots a driver that died.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from cuprl.config import to_dict
from cuprl.experiments.grid import RunSpec

STATUS_FILE = "sweep_status.json"
EXPERIMENT_FILE = "experiment.json"
FINAL_STATES = ("done", "skipped", "failed")
# every state a record can be in, in the order the status file counts them
STATES = ("done", "skipped", "failed", "running", "queued", "pending", "interrupted")


def now() -> str:
    """A timestamp for the status file (UTC, seconds)."""
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


# ----- one run ------------------------------------------------------------------------------------
def finished_steps(run_dir: Path) -> int | None:
    """env_steps of the exported policy card, or None when the run has not exported one yet."""
    card = Path(run_dir) / "policy.json"
    if not card.exists():
        return None
    try:
        return int(json.loads(card.read_text()).get("env_steps", 0))
    except (json.JSONDecodeError, ValueError, TypeError):
        return None


def config_conflict(spec: RunSpec) -> str | None:
    """Why an existing run directory cannot be this run (settings differ), or None.

    The same rule as `Trainer` applies on resume; checking it here as well keeps a finished run
    made with other settings (say another preset) from being silently taken as this one.
    """
    from cuprl.training.rundir import RESUMABLE_CHANGES, config_differences

    path = spec.run_dir / "config.json"
    if not path.exists():
        return None
    try:
        saved = json.loads(path.read_text())["config"]
    except (json.JSONDecodeError, KeyError) as e:
        return f"{path} is unreadable ({type(e).__name__})"
    # field by field (dotted names), as a resume compares: `auto` precisions resolve to the saved values
    diff = [k for k, _, _ in config_differences(to_dict(spec.config), saved) if k not in RESUMABLE_CHANGES]
    return f"{spec.run_dir} holds a run with other settings ({', '.join(diff)})" if diff else None


def run_state(spec: RunSpec) -> str:
    """new, resume (interrupted: continue from its checkpoint), finished, or conflict."""
    if config_conflict(spec):
        return "conflict"
    done = finished_steps(spec.run_dir)
    if done is not None and done >= spec.config.steps:
        return "finished"
    return "resume" if (spec.run_dir / "config.json").exists() else "new"


def plan(runs: Sequence[RunSpec]) -> list[tuple[RunSpec, str]]:
    """Each run and what a sweep would do with it (new / resume / finished / conflict), without training."""
    return [(r, run_state(r)) for r in runs]


# ----- the sweep's status file --------------------------------------------------------------------
def sweep_root(runs: Sequence[RunSpec]) -> Path:
    """OUT/<experiment>: the folder above every run's <task>/<variant>/s<seed>."""
    return runs[0].run_dir.parent.parent.parent


@dataclass
class SweepSummary:
    """What a sweep did: per-run records (as in sweep_status.json) and the counts.

    `meta` is the sweep's own part of the status file (experiment, backend, driver pid, ...).
    """

    status_path: Path
    runs: dict[str, dict] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    def count(self, state: str) -> int:
        return sum(1 for r in self.runs.values() if r["status"] == state)

    @property
    def failed(self) -> list[str]:
        return [k for k, r in self.runs.items() if r["status"] == "failed"]

    def write(self) -> None:
        """Rewrite the status file atomically (a reader never sees half a file)."""
        from cuprl.policies.export import atomic_write_json

        counts = {s: self.count(s) for s in STATES}
        atomic_write_json(self.status_path, {**self.meta, "updated": now(), "counts": counts, "runs": self.runs})


def start_summary(specs: dict[str, RunSpec], root: Path, meta: dict[str, Any]) -> tuple[SweepSummary, list[str]]:
    """The sweep's records before it trains anything, and the keys left to train, in order.

    A finished run is skipped and a run whose directory holds other settings is refused (failed,
    with the reason); every other run is pending.
    """
    summary = SweepSummary(root / STATUS_FILE, meta=meta)
    todo: list[str] = []
    for key, spec in specs.items():
        rec = {"status": "pending", "run_dir": str(spec.run_dir), "algo": spec.config.algo,
               "steps": spec.config.steps, **spec.meta()}
        conflict = config_conflict(spec)
        if conflict:
            rec.update(status="failed", error=conflict)
        elif run_state(spec) == "finished":
            rec.update(status="skipped", step=finished_steps(spec.run_dir))
        else:
            todo.append(key)
        summary.runs[key] = rec
    return summary, todo


def stale_status(root: Path) -> str | None:
    """A notice when OUT/<experiment>/sweep_status.json lists runs as running or queued but the driver that
    wrote it is gone (killed with SIGKILL, or the machine restarted): those runs are interrupted."""
    path = Path(root) / STATUS_FILE
    try:
        status = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    active = [k for k, r in status.get("runs", {}).items() if r.get("status") in ("running", "queued")]
    pid = status.get("driver_pid")
    if not active or not isinstance(pid, int):
        return None
    try:
        os.kill(pid, 0)
        return None  # still running
    except ProcessLookupError:
        pass
    except PermissionError:
        return None
    return (f"{path}: its driver (pid {pid}) is not running, so the {len(active)} run(s) it lists as running "
            f"were interrupted (last update {status.get('updated')}); rerunning the sweep resumes them")
