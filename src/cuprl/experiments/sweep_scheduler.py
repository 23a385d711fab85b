"""The sweep's scheduler: which run starts next, how many at once, what an interruption leaves behind.

Runs start in the order given (seed-major grids: a sweep cut short stays comparable) whenever the
backend has a free slot; every progress report and result updates the run's record, and the status
file is rewritten on each change (and every few seconds). Ctrl-C or SIGTERM stops the workers and
records the runs that were going as interrupted. The scheduler prints nothing: it tells a
`SweepEvents` (the display) what happened.
"""

from __future__ import annotations

import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from typing import Any, Protocol

from cuprl.experiments.grid import RunSpec
from cuprl.experiments.sweep_backends import Backend
from cuprl.experiments.sweep_state import FINAL_STATES, SweepSummary, now

POLL_S = 1.0  # how long one poll of the backend waits for news
WRITE_EVERY_S = 5.0  # the status file's refresh without changes (the runs' steps move on)


class SweepEvents(Protocol):
    """What the scheduler reports, as it happens."""

    def progress(self, key: str, step: int, success: float | None) -> None: ...

    def finished(self, key: str, result: dict[str, Any]) -> None: ...

    def polled(self, summary: SweepSummary) -> None: ...


def schedule(summary: SweepSummary, specs: dict[str, RunSpec], todo: Iterable[str | list[str]], backend: Backend,
             events: SweepEvents) -> None:
    """Train the jobs `todo` (a run key, or the keys of runs trained together: `pack_jobs`) on `backend`
    until every run is done or failed, keeping `summary` and its file up to date. Re-raises
    KeyboardInterrupt (also for SIGTERM) after recording the interruption."""
    queue: deque[list[str]] = deque([job] if isinstance(job, str) else list(job) for job in todo)
    last_write = time.monotonic()
    previous_term = _term_as_interrupt()
    try:
        while queue or backend.in_flight():
            in_flight, submitted = backend.in_flight(), False
            while queue and in_flight < backend.capacity:
                job = queue.popleft()
                backend.submit([specs[key] for key in job])
                in_flight, submitted = in_flight + 1, True
                for key in job:  # a Ray task may wait for resources: it is running once it reports a step
                    summary.runs[key].update(status="queued" if backend.name == "ray" else "running", started=now())
            if submitted:
                summary.write()
            progress, results = backend.poll(POLL_S)
            changed = bool(results)
            for key, (step, success) in progress.items():
                if key not in summary.runs or summary.runs[key]["status"] in FINAL_STATES:
                    continue  # a late report of a run already recorded (Ray's board outlives its tasks)
                rec = summary.runs[key]
                if rec["status"] != "running":
                    rec["status"], changed = "running", True
                rec["step"], rec["success"] = step, success
                events.progress(key, step, success)
            for key, res in results.items():
                rec = summary.runs[key]
                rec.update({k: v for k, v in res.items() if k != "run_dir"}, finished=now())
                if res.get("status") != "done":
                    rec["status"] = "failed"
                events.finished(key, res)
            events.polled(summary)
            if changed or time.monotonic() - last_write > WRITE_EVERY_S:
                summary.write()
                last_write = time.monotonic()
    except KeyboardInterrupt:
        backend.stop()
        for rec in summary.runs.values():
            if rec["status"] in ("running", "queued"):
                rec["status"] = "interrupted"
        summary.write()
        backend.close()
        raise
    finally:
        if previous_term is not None:
            signal.signal(signal.SIGTERM, previous_term)
    backend.close()
    summary.write()


def _term_as_interrupt():
    """SIGTERM (a scheduler's or `kill`'s stop) ends the sweep as Ctrl-C does: running runs are recorded as
    interrupted, not left "running". Returns the previous handler (None off the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def stop(signum, frame):
        raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, stop)


def pack_jobs(specs: dict[str, RunSpec], todo: Iterable[str], workers: int,
              group_size: int | Callable[[Any, int], int] | None = None, record: dict | None = None) -> list[list[str]]:
    """The runs `todo` as jobs: runs whose configs differ only in seed (and run directory), of a method
    with a stacked learner, and whose checkpoints are at the same step, train together in one process
    (cuprl.training.group); every other run is a job of its own. A set of such runs is cut into jobs of
    at most ceil(runs / workers), so that every core gets work, and at most `group_size` (a number, or a
    function of the config and the largest size worth timing; default: `measured_group_size`, what this
    machine runs fastest). Jobs keep the order of their first run. `record` (a dict) receives, per config
    set, the size used."""
    import dataclasses
    import json
    import math

    from cuprl.config import to_dict
    from cuprl.training.group import GROUPED_ALGOS
    from cuprl.training.rundir import latest_checkpoint

    todo = list(todo)
    chunk = max(1, math.ceil(len(todo) / max(1, workers)))
    sets: dict[str, list[str]] = {}
    for key in todo:
        cfg = specs[key].config
        if cfg.algo not in GROUPED_ALGOS:
            sets[key] = [key]
            continue
        ckpt = latest_checkpoint(specs[key].run_dir) if specs[key].run_dir.is_dir() else None
        shared = json.dumps(to_dict(dataclasses.replace(cfg, seed=0, run_dir=None)), sort_keys=True)
        sets.setdefault(f"{shared}|{ckpt.name if ckpt else ''}", []).append(key)
    jobs = []
    for keys in sets.values():
        size = min(chunk, len(keys))
        if size > 1:
            cfg = specs[keys[0]].config
            limit = group_size if isinstance(group_size, int) else (group_size or measured_group_size)(cfg, size)
            size = max(1, min(size, limit))
            if record is not None:
                record[f"{cfg.task} {cfg.algo} ({len(keys)} seeds)"] = size
        jobs += [keys[i:i + size] for i in range(0, len(keys), size)]
    return jobs


def measured_group_size(cfg: Any, max_size: int = 12) -> int:
    """`cuprl.training.group.best_group_size` for cfg's task (its spaces read from one env), timing sizes up
    to `max_size` only."""
    from cuprl.training.group import best_group_size

    spec = _spec_of(cfg.task)
    return best_group_size(cfg, spec.observation_dim, spec.action_dim, max_size)[0] if spec else 1


_SPECS: dict[str, Any] = {}


def _spec_of(task: str) -> Any:
    from cuprl.envs.factory import EnvSpec, make_env

    if task not in _SPECS:
        env = make_env(task, 0)
        _SPECS[task] = EnvSpec.of(task, env)
        env.close()
    return _SPECS[task]
