"""What a sweep shows: its opening and closing lines, a line per finished or failed run, and either live
progress bars (a terminal) or a heartbeat line a minute with the ETA (logs, which bars would flood).

`SweepDisplay` is the scheduler's `SweepEvents`; it only reads the sweep's records, never changes them.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cuprl.experiments.grid import RunSpec
from cuprl.experiments.sweep_backends import UNLIMITED, Backend
from cuprl.experiments.sweep_state import FINAL_STATES, SweepSummary

if TYPE_CHECKING:
    from rich.console import Console

HEARTBEAT_S = 60.0


class SweepDisplay:
    """The console side of one sweep (used as a context manager around the scheduler: the live bars)."""

    def __init__(self, console: Console, specs: dict[str, RunSpec], todo: list[str], show_progress: bool = True):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.console = console
        self.specs = specs
        self.show_progress = show_progress
        self.live = show_progress and console.is_terminal
        self.bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                            TextColumn("{task.fields[info]}"), TimeElapsedColumn(), console=console,
                            disable=not self.live)
        self.bars: dict[str, Any] = {}
        self.overall: Any = None
        self.todo_steps = {key: specs[key].config.steps for key in todo}
        self.last_line = time.monotonic()
        self.eta_state = {"done": 0.0, "time": self.last_line}  # (re)started when training starts
        self.expected = ExpectedTime(specs, self.todo_steps)

    def _print(self, text: str, markup: bool = True) -> None:
        # run keys and error messages may hold brackets: those lines are printed without markup
        self.console.print(text, highlight=False, **({} if markup else {"markup": False}))

    # ----- before and after ------------------------------------------------------------------------
    def refused(self, summary: SweepSummary) -> None:
        for key, rec in summary.runs.items():
            if rec["status"] == "failed":
                self._print(f"REFUSED {key}: {rec['error']}", markup=False)

    def nothing_to_train(self, root: Path, summary: SweepSummary) -> None:
        self._print(f"{root}: nothing to train ({summary.count('skipped')} of {len(summary.runs)} runs finished, "
                    f"{summary.count('failed')} refused)")

    def starting(self, experiment: str, root: Path, summary: SweepSummary, backend: Backend) -> None:
        self._print(f"sweep {experiment}: {len(summary.runs)} runs, {len(self.todo_steps)} to train "
                    f"({summary.count('skipped')} finished, {summary.count('failed')} refused), backend "
                    f"{backend.name}, up to {backend.capacity if backend.capacity < UNLIMITED else 'cluster-wide'} "
                    f"at once -> {root}/")

    def packing(self, sizes: dict[str, int]) -> None:
        shown = ", ".join(f"{k}: {v}" for k, v in sizes.items())
        self._print(f"seeds per process (stacked networks; the size this machine trains fastest): {shown}",
                    markup=False)

    def precision(self, values: dict[str, str]) -> None:
        shown = "; ".join(f"{k} = {v}" for k, v in values.items())
        self._print(f"precision, decided once for every run: {shown}", markup=False)

    def expected_from_probe(self, packing: Any) -> None:
        """The schedule's expected wall time before anything trains: each job's seconds from this machine's
        probe (or the reference table, where there is none: the line says which), jobs longest first."""
        if not packing.jobs:
            return
        loads = ", ".join(f"{x / 60:.0f}" for x in packing.loads)
        self._print(f"expected: about {packing.wall_s / 60:.0f} min in all, {len(packing.jobs)} process(es) on "
                    f"{min(packing.workers, len(packing.jobs))} core(s), per-core loads {loads} min (costs from "
                    f"{packing.source})", markup=False)

    def ended(self, experiment: str, summary: SweepSummary) -> None:
        self._print(f"sweep {experiment}: {summary.count('done')} trained, {summary.count('skipped')} already "
                    f"finished, {summary.count('failed')} failed -> {summary.status_path}")

    def __enter__(self) -> SweepDisplay:
        # the clocks start with the training, not with a backend's start-up (a Ray instance takes seconds)
        self.last_line = time.monotonic()
        self.eta_state = {"done": 0.0, "time": self.last_line}
        self.expected.start(self.last_line)
        self.bar.__enter__()
        self.overall = self.bar.add_task("[bold]runs finished", total=len(self.specs), info="")
        return self

    def __exit__(self, *exc: object) -> None:
        self.bar.__exit__(*exc)

    # ----- SweepEvents -----------------------------------------------------------------------------
    def progress(self, key: str, step: int, success: float | None) -> None:
        if key not in self.bars:
            self.bars[key] = self.bar.add_task(f"  {key}", total=self.specs[key].config.steps, info="")
        self.bar.update(self.bars[key], completed=step, info="" if success is None else f"success {success:.2f}")

    def finished(self, key: str, result: dict[str, Any]) -> None:
        if key in self.bars:
            self.bar.remove_task(self.bars.pop(key))
        if result.get("status") == "done":
            succ = result.get("success")
            self._print(f"done    {key}  step {result.get('step')}  success "
                        f"{'-' if succ is None else f'{succ:.2f}'}  ({result.get('wall_s', 0):.0f} s)"
                        + (f"  [EA skipped: {result['ea_error']}]" if result.get("ea_error") else ""), markup=False)
        else:
            self._print(f"FAILED  {key}: {result.get('error')}", markup=False)

    def polled(self, summary: SweepSummary) -> None:
        finals = sum(summary.count(s) for s in FINAL_STATES)
        counts = (f"done {summary.count('done') + summary.count('skipped')}  running "
                  f"{summary.count('running')}  failed {summary.count('failed')}  "
                  f"pending {summary.count('pending') + summary.count('queued')}")
        self.bar.update(self.overall, completed=finals, info=counts)
        line = self.expected.update(summary, time.monotonic())
        if line and self.show_progress:
            self._print(line)
        if self.show_progress and not self.live and time.monotonic() - self.last_line > HEARTBEAT_S:
            self._print(f"runs of {len(self.specs)}: {counts}  "
                        f"{eta_line(summary, self.specs, self.todo_steps, self.eta_state)}")
            self.last_line = time.monotonic()


def eta_line(summary: SweepSummary, specs: dict[str, RunSpec], todo_steps: dict[str, int],
             last: dict[str, float]) -> str:
    """'env steps A/B, R steps/s, ETA M min' over the runs this sweep trains, from their reported steps.

    The rate is the last heartbeat interval's, not the average since the start: the uniform-random phase
    runs many times faster than learning, so while a run is still in it no ETA is given.
    """
    total = sum(todo_steps.values())
    done = 0
    warming = False
    for key, steps in todo_steps.items():
        rec = summary.runs[key]
        step = steps if rec["status"] in FINAL_STATES else int(rec.get("step") or 0)
        warming |= rec["status"] == "running" and step < specs[key].config.random_steps
        done += step
    now = time.monotonic()
    rate = (done - last.get("done", 0.0)) / max(now - last.get("time", now - 1.0), 1e-9)
    last.update(done=done, time=now)
    if warming:
        eta = "ETA once the random-action phase ends"
    else:
        eta = f"ETA {(total - done) / rate / 60:.0f} min" if rate > 0 else "ETA -"
    return f"env steps {done}/{total}, {rate:.0f} steps/s, {eta}"


class ExpectedTime:
    """The sweep's expected wall time, printed once the runs have left the uniform-random phase and again
    once CUP's KL term has started (the two changes of pace), from the env steps per second this machine
    measured since: `MEASURE_S` seconds into each phase, one line. Once every run has started, the slowest
    run's own pace decides (a faster job that ends early does not speed up the others)."""

    MEASURE_S = 30.0

    def __init__(self, specs: dict[str, RunSpec], todo_steps: dict[str, int]):
        self.specs, self.todo_steps = specs, todo_steps
        cfgs = [specs[k].config for k in todo_steps]
        # the step marks where the pace changes: after the random phase, and after the KL start of CUP runs
        self.marks = sorted({c.random_steps for c in cfgs} | {c.cup.kl_start for c in cfgs
                                                              if c.algo == "cup" and c.cup.kl_start < c.steps})
        self.phase = 0
        self.t0 = 0.0
        self.window: tuple[float, int, dict[str, int]] | None = None  # (time, steps done, each run's) at entry

    def start(self, now: float) -> None:
        self.t0, self.phase, self.window = now, 0, None

    def update(self, summary: SweepSummary, now: float) -> str | None:
        if self.phase >= len(self.marks):
            return None
        steps: dict[str, int] = {}
        done, pending = 0, False
        for key, total in self.todo_steps.items():
            rec = summary.runs[key]
            step = total if rec["status"] in FINAL_STATES else int(rec.get("step") or 0)
            done += step
            pending |= rec["status"] in ("pending", "queued")
            if rec["status"] == "running":
                steps[key] = step
        if not steps or min(steps.values()) < self.marks[self.phase]:
            return None
        if self.window is None:
            self.window = (now, done, dict(steps))
            return None
        t, d, before = self.window
        if now - t < self.MEASURE_S or done <= d:
            return None
        rate = (done - d) / (now - t)
        if pending:  # runs still to start: the whole sweep's rate
            left = (sum(self.todo_steps.values()) - done) / rate
        else:  # every run started: the slowest one decides (jobs run at their own paces, side by side)
            left = max((self.todo_steps[k] - s) / max((s - before.get(k, s)) / (now - t), 1e-9)
                       for k, s in steps.items())
        self.phase, self.window = self.phase + 1, None
        return (f"expected: about {left / 60:.0f} min more, {(now - self.t0 + left) / 60:.0f} min in all "
                f"({rate:.0f} env steps/s measured on this machine since step {self.marks[self.phase - 1]})")
