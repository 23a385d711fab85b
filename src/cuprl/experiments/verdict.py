"""Is CUP ahead of SAC on a task? Area under the success curve per run, compared across seeds with intervals.

The final success of a short run swings between evaluations (one seed's 10-episode evaluations went
0.9, 0.0, 0.5 in a row), so the comparison uses each run's area under its success curve: the mean
success over every evaluation up to a common step. Both arms' seeds are resampled independently
(percentile bootstrap) for the interval of each mean and of their difference; P(CUP > SAC) is the
Mann-Whitney probability that a CUP run's AUC beats a SAC run's (ties 1/2), with a stratified
bootstrap interval. The verdict is "ahead" only when the difference's 95% interval lies above 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields

import numpy as np

from cuprl.experiments import stats


def success_auc(series: dict[int, float], up_to: int) -> float:
    """Mean success over the evaluations logged at steps <= up_to (NaN if none)."""
    vals = [v for step, v in sorted(series.items()) if step <= up_to and not math.isnan(v)]
    return float(np.mean(vals)) if vals else math.nan


@dataclass
class Comparison:
    """Method `ref` against `other` on one task, from per-seed AUCs."""

    task: str
    ref: str
    other: str
    up_to: int
    ref_auc: list[float]
    other_auc: list[float]
    ref_mean: float
    ref_ci: tuple[float, float]
    other_mean: float
    other_ci: tuple[float, float]
    diff: float
    diff_ci: tuple[float, float]
    poi: float
    poi_ci: tuple[float, float]

    @property
    def verdict(self) -> str:
        """ahead / behind when the difference's 95% interval excludes 0, else indistinguishable."""
        if self.diff_ci[0] > 0:
            return "ahead"
        if self.diff_ci[1] < 0:
            return "behind"
        return "indistinguishable"

    def sentence(self) -> str:
        seeds = f"{len(self.ref_auc)} vs {len(self.other_auc)} seeds"
        head = {
            "ahead": f"{self.ref} is ahead of {self.other} on {self.task}",
            "behind": f"{self.ref} is behind {self.other} on {self.task}",
            "indistinguishable": f"{self.ref} and {self.other} cannot be told apart on {self.task}",
        }[self.verdict]
        return (f"{head} ({seeds}, {self.up_to} env steps): area under the success curve "
                f"{self.ref_mean:.2f} vs {self.other_mean:.2f}, difference {self.diff:+.2f} "
                f"[95% CI {self.diff_ci[0]:+.2f}, {self.diff_ci[1]:+.2f}], "
                f"P({self.ref} > {self.other}) = {self.poi:.2f} [{self.poi_ci[0]:.2f}, {self.poi_ci[1]:.2f}].")

    def to_dict(self) -> dict:
        return {**asdict(self), "verdict": self.verdict, "sentence": self.sentence()}

    @classmethod
    def from_dict(cls, d: dict, **changes) -> Comparison:
        """The inverse of `to_dict` (as read back from summary.json), with `changes` applied (e.g. labels)."""
        kw = {f.name: d[f.name] for f in fields(cls)}
        kw.update({k: tuple(kw[k]) for k in ("ref_ci", "other_ci", "diff_ci", "poi_ci")}, **changes)
        return cls(**kw)


def compare(task: str, ref: str, other: str, ref_auc: Sequence[float], other_auc: Sequence[float], up_to: int,
            reps: int = 10_000, seed: int = 0) -> Comparison:
    """Bootstrap the two arms' mean AUCs, their difference and P(ref > other) (seeds resampled per arm)."""
    x = np.asarray([v for v in ref_auc if not math.isnan(v)], dtype=float)
    y = np.asarray([v for v in other_auc if not math.isnan(v)], dtype=float)
    if x.size == 0 or y.size == 0:
        raise ValueError(f"{task}: no AUC for {ref if x.size == 0 else other}")
    rng = np.random.default_rng(seed)
    xb = x[rng.integers(0, x.size, (reps, x.size))].mean(axis=1)
    yb = y[rng.integers(0, y.size, (reps, y.size))].mean(axis=1)
    lo, hi = np.percentile(xb - yb, [2.5, 97.5])
    poi, poi_lo, poi_hi = stats.stratified_bootstrap_ci([x[:, None], y[:, None]], "poi", reps=reps, rng=rng)
    return Comparison(
        task=task, ref=ref, other=other, up_to=int(up_to), ref_auc=x.tolist(), other_auc=y.tolist(),
        ref_mean=float(x.mean()), ref_ci=stats.percentile_bootstrap_ci(x, rng=rng),
        other_mean=float(y.mean()), other_ci=stats.percentile_bootstrap_ci(y, rng=rng),
        diff=float(x.mean() - y.mean()), diff_ci=(float(lo), float(hi)), poi=poi, poi_ci=(poi_lo, poi_hi),
    )
