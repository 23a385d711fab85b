"""Live progress on screen: a rich progress bar (env steps, steps/s, last success, ETA) and one
line per evaluation, which also reads well in logs that are not a terminal."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, TextColumn
from rich.progress import Progress as RichProgress

from cuprl.config import TrainConfig


def success_text(success: float, sep: str) -> str:
    """`success 0.40` + sep, or nothing for envs without a success flag (Pendulum-v1, ...: NaN), whose
    lines show what they have, the return."""
    return "" if math.isnan(success) else f"success {success:.2f}{sep}"

class Progress:
    def __init__(self, cfg: TrainConfig, run_dir: Path, start: int = 0, show_bar: bool = True, tag: str = ""):
        self.cfg, self.run_dir, self.start = cfg, run_dir, start
        self.console = Console(stderr=True, soft_wrap=True)  # a log line is one line, however long
        self.enabled = cfg.progress
        self.show_bar = show_bar  # runs trained in one process (cuprl.training.group): one bar, every run's lines
        self.tag = tag  # before each evaluation line ("s3 " in a group)
        self._bar: RichProgress | None = None
        self._last = start
        self._learning_start: tuple[int, float] | None = None  # (step, time) when updates began

    def __enter__(self) -> Progress:
        if self.enabled and not self.show_bar:
            self.console.print(f"training {self.cfg.algo} on {self.cfg.task} (seed {self.cfg.seed}) "
                               f"for {self.cfg.steps} steps -> {self.run_dir}", highlight=False)
        elif self.enabled:
            self._bar = RichProgress(
                TextColumn(f"[bold]{self.cfg.algo}[/] {self.cfg.task} s{self.cfg.seed}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.fields[sps]} steps/s"),
                TextColumn("success {task.fields[success]}"),
                TextColumn("ETA {task.fields[eta]}"),
                console=self.console,
                disable=not self.console.is_terminal,
            )
            self._bar.__enter__()
            self._task = self._bar.add_task("train", total=self.cfg.steps, completed=self.start,
                                            sps="-", success="-", eta="-")
            if not self.console.is_terminal:
                self.console.print(f"training {self.cfg.algo} on {self.cfg.task} (seed {self.cfg.seed}) "
                                   f"for {self.cfg.steps} steps -> {self.run_dir}", highlight=False)
        return self

    def update(self, step: int, success: float | None) -> None:
        if self._bar is None or step - self._last < 100:
            return
        self._last = step
        speed = self._bar.tasks[0].speed
        self._bar.update(self._task, completed=step, sps=f"{speed:.0f}" if speed else "-",
                         success="-" if success is None or math.isnan(success) else f"{success:.2f}",
                         eta=self.eta(step, time.monotonic()))

    def eta(self, step: int, now: float) -> str:
        """Time left at the learning phase's own rate: the uniform-random phase runs many times faster
        (no updates), so a rate that includes it promises far too little; during it there is no ETA."""
        if step < self.cfg.random_steps:
            return "after the random phase"
        if self._learning_start is None:
            self._learning_start = (step, now)
            return "-"
        s0, t0 = self._learning_start
        if step <= s0 or now <= t0:
            return "-"
        left = (self.cfg.steps - step) / ((step - s0) / (now - t0))
        return f"{int(left // 60)}:{int(left % 60):02d}"

    def log_row(self, row: dict) -> None:
        if not self.enabled:
            return
        extra = ""
        if "cup/ea" in row:
            sel = ", ".join(f"{k.split('/')[-1]} {v:.2f}" for k, v in row.items() if k.startswith("cup/select/"))
            kl = f" KL {row['cup/kl']:.3g}" if "cup/kl" in row else " (KL not started)"
            extra = f" | EA {row['cup/ea']:.3g} weight {row['cup/weight']:.3g}{kl} | {sel}"
        shown = success_text(row["eval/success_rate"], "  ")
        self.console.print(
            f"{self.tag}step {int(row['step']):>8}  {shown}return {row['eval/return']:8.1f}  "
            f"{row['steps_per_s']:.0f} steps/s{extra}", highlight=False)

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.__exit__(*exc)
        sys.stderr.flush()
