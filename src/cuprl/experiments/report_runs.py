"""The report's input: run directories found on disk, labelled and grouped by task and method.

A run is any folder holding config.json with at least one logged evaluation; its method label is
the sweep's variant name (experiment.json) or, without one, its algorithm. The same label from two
experiments gets the experiment's name in front, so different runs are never pooled.
"""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cuprl.errors import CuprlError
from cuprl.training.rundir import read_metrics

SUCCESS, RETURN = "eval/success_rate", "eval/return"
EA_CSV = Path("analysis") / "ea_along_episode.csv"

Groups = dict[str, dict[str, list["RunRecord"]]]  # task -> label -> runs sorted by seed


@dataclass
class RunRecord:
    """One run directory as the report sees it."""

    path: Path
    task: str
    algo: str
    label: str
    experiment: str | None
    seed: int
    rows: list[dict[str, float]]

    def series(self, key: str) -> dict[int, float]:
        return {int(r["step"]): r.get(key, math.nan) for r in self.rows}

    @property
    def last_step(self) -> int:
        return int(self.rows[-1]["step"]) if self.rows else 0


def default_label(cfg: dict) -> str:
    """A run's label when no experiment named it: its algo, and for CUP the guided-exploration rate if any
    (a CUP arm that acts with the guidance is not the paper's CUP and must not be labelled as it)."""
    ge = float(cfg.get("cup", {}).get("guided_exploration", 0.0) or 0.0)
    return f"cup+ge{ge:g}" if cfg["algo"] == "cup" and ge > 0 else cfg["algo"]


def find_runs(dirs: Sequence[str | Path]) -> tuple[list[RunRecord], list[str]]:
    """Every run directory (holding config.json) under `dirs`, and notices about those left out."""
    paths: list[Path] = []
    for d in dirs:
        d = Path(d)
        if not d.exists():
            raise CuprlError(f"{d} does not exist")
        paths += [p.parent for p in ([d / "config.json"] if (d / "config.json").exists() else [])]
        paths += [p.parent for p in sorted(d.rglob("config.json")) if p.parent != d]
    runs, notices = [], []
    for path in dict.fromkeys(p.resolve() for p in paths):
        try:
            saved = json.loads((path / "config.json").read_text())
            cfg = saved["config"]
        except (json.JSONDecodeError, KeyError, OSError) as e:
            notices.append(f"{path}: unreadable config.json ({type(e).__name__}), left out")
            continue
        rows = read_metrics(path)
        if not rows:
            notices.append(f"{path}: no evaluation logged yet, left out")
            continue
        meta = {}
        if (path / "experiment.json").exists():
            try:
                meta = json.loads((path / "experiment.json").read_text())
            except json.JSONDecodeError:
                meta = {}
        runs.append(RunRecord(path, cfg["task"], cfg["algo"], meta.get("variant") or default_label(cfg),
                              meta.get("experiment"), int(cfg.get("seed", 0)), rows))
    # The same (task, label, seed) from two experiments are different runs: tell them apart.
    seen: dict[tuple[str, str, int], set] = defaultdict(set)
    for r in runs:
        seen[(r.task, r.label, r.seed)].add(r.experiment)
    if any(len(v) > 1 for v in seen.values()):
        for r in runs:
            if r.experiment:
                r.label = f"{r.experiment}/{r.label}"
    return runs, notices


def group_runs(runs: Sequence[RunRecord]) -> Groups:
    """task -> label -> runs sorted by seed."""
    out: dict[str, dict[str, list[RunRecord]]] = defaultdict(lambda: defaultdict(list))
    for r in runs:
        out[r.task][r.label].append(r)
    return {t: {m: sorted(rs, key=lambda r: r.seed) for m, rs in sorted(by.items())} for t, by in sorted(out.items())}


def curve(records: Sequence[RunRecord], key: str) -> tuple[np.ndarray, np.ndarray]:
    """Steps (union over seeds) and values[seed, step], NaN where a seed has not logged that step."""
    per = [r.series(key) for r in records]
    steps = sorted(set().union(*per))
    return np.array(steps), np.array([[p.get(s, math.nan) for s in steps] for p in per], dtype=float)


def choose_reference(runs: Sequence[RunRecord], reference: str | None) -> str | None:
    """The method the others are compared with: `reference` if given, else CUP's label (None without CUP)."""
    labels = sorted({r.label for r in runs})
    if reference:
        if reference not in labels:
            raise CuprlError(f"--reference {reference!r} is not a method of these runs; they have {', '.join(labels)}")
        return reference
    cup = sorted({r.label for r in runs if r.algo == "cup"}, key=lambda m: (m.split("/")[-1] != "cup", m))
    return cup[0] if cup else None


def read_ea(path: Path) -> dict[str, np.ndarray]:
    """A run's analysis/ea_along_episode.csv: source name -> expected advantage at each episode step."""
    with path.open() as f:
        rows = list(csv.DictReader(f))
    return {k[3:]: np.array([float(r[k]) for r in rows]) for k in (rows[0] if rows else {}) if k.startswith("ea/")}


def read_run_ea(records: Sequence[RunRecord]) -> list[dict[str, np.ndarray]]:
    """The non-empty EA tables of those runs that recorded one."""
    per = [read_ea(r.path / EA_CSV) for r in records if (r.path / EA_CSV).exists()]
    return [p for p in per if p]
