"""Is CUP ahead of SAC on a task? Area under the success curve per run, compared across seeds.

The final success of a short run swings between evaluations (one seed's 10-episode evaluations went
0.9, 0.0, 0.5 in a row), so the comparison uses each run's area under its success curve: the mean
success over every evaluation up to a common step. Three kinds of evidence are reported side by side:
- the exact two-sample permutation test of the difference of mean AUCs (`stats.permutation_test`:
  every split of the pooled runs up to 8 vs 8 seeds, Monte Carlo beyond, the draws stated);
- the percentile-bootstrap 95% interval of the difference (each arm's seeds resampled on their own);
- Welch's t interval, a second opinion that is wider than the bootstrap at few seeds.
P(CUP > SAC) is the share of pairs of runs in which the CUP run's AUC beats the SAC run's (ties 1/2).

The verdict rule: "ahead" / "behind" only when the two-sided permutation p (Holm-adjusted across the
targets of one report) is <= 0.05 AND the bootstrap interval excludes 0 on the same side; otherwise
"cannot be told apart". Fewer than MIN_SEEDS runs per arm get no verdict. Why this strict: at 3 vs 3
seeds any complete separation has a bootstrap interval that excludes 0, yet its two-sided permutation p is
2/20 = 0.10; a null simulation of the bootstrap-only rule said ahead or behind 19.7% of the time at
3 vs 3 and 10.6% at 6 vs 6 instead of 5% (tests/test_verdict.py holds the new rule to 5%).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields

import numpy as np

from cuprl.experiments import stats

ALPHA = 0.05
MIN_SEEDS = 3
"""runs per arm below which no verdict is given (at 2 vs 2 the smallest two-sided p is 2/6 = 0.33)"""


def success_auc(series: dict[int, float], up_to: int) -> float:
    """Mean success over the evaluations logged at steps <= up_to (NaN if none)."""
    vals = [v for step, v in sorted(series.items()) if step <= up_to and not math.isnan(v)]
    return float(np.mean(vals)) if vals else math.nan


def interval_text(lo: float, hi: float, what: str = "95% CI") -> str:
    """'[95% CI -0.01, +0.12]', or a plain statement when the interval is a point (one run per arm, or
    every resample alike): a point is not a confidence interval."""
    if math.isnan(lo) or math.isnan(hi):
        return f"no {what}"
    if lo == hi:
        return f"no {what}: every resample gives {lo:+.2f}"
    return f"{what} {lo:+.2f}, {hi:+.2f}"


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
    p: float
    """two-sided permutation p of the difference of mean AUCs"""
    p_exact: bool
    p_splits: int
    """splits enumerated (exact) or drawn (Monte Carlo)"""
    p_min: float
    """the smallest two-sided p these arm sizes can give"""
    welch_ci: tuple[float, float]
    welch_p: float
    pairs: tuple[int, int, int]
    """pairs of runs (ref run, other run) in which ref's AUC is higher, lower, equal"""
    p_holm: float | None = None
    """p after Holm's correction across the report's targets for this pair of methods (None: one target)"""
    holm_family: int = 1

    @property
    def p_used(self) -> float:
        return self.p if self.p_holm is None else self.p_holm

    @property
    def verdict(self) -> str:
        """ahead / behind (p <= ALPHA and the bootstrap interval excludes 0), indistinguishable, or
        no verdict (fewer than MIN_SEEDS runs in an arm)."""
        if min(len(self.ref_auc), len(self.other_auc)) < MIN_SEEDS:
            return "no verdict"
        if self.p_used <= ALPHA and self.diff_ci[0] > 0:
            return "ahead"
        if self.p_used <= ALPHA and self.diff_ci[1] < 0:
            return "behind"
        return "indistinguishable"

    def p_text(self) -> str:
        how = "exact permutation test" if self.p_exact else f"permutation test, {self.p_splits:,} random splits"
        text = f"p = {self.p:.3f} ({how})"
        if self.p_holm is not None:
            text += f", Holm-adjusted over {self.holm_family} targets p = {self.p_holm:.3f}"
        return text

    def pairs_text(self) -> str:
        wins, losses, ties = self.pairs
        total = wins + losses + ties
        return (f"{wins} of {total} pairs of runs favour {self.ref}, {losses} favour {self.other}"
                + (f", {ties} tied" if ties else ""))

    def sentence(self) -> str:
        seeds = f"{len(self.ref_auc)} vs {len(self.other_auc)} seeds"
        verdict = self.verdict
        if verdict == "no verdict":
            head = (f"No verdict for {self.ref} against {self.other} on {self.task}: {seeds}, a verdict needs at "
                    f"least {MIN_SEEDS} per arm")
        elif verdict == "indistinguishable":
            head = f"{self.ref} and {self.other} cannot be told apart on {self.task} ({self.p_text()}"
            if self.p_min > ALPHA:
                head += (f"; {seeds} can give no two-sided p below {self.p_min:.2f}: pool a second group of seeds "
                         "to decide")
            head += ")"
        else:
            head = (f"{self.ref} is {'ahead of' if verdict == 'ahead' else 'behind'} {self.other} on {self.task} "
                    f"({self.p_text()})")
        welch = interval_text(*self.welch_ci, what="Welch 95% CI") if len(self.ref_auc) > 1 and len(
            self.other_auc) > 1 else "no Welch interval"
        return (f"{head}; {seeds}, {self.up_to} env steps: area under the success curve "
                f"{self.ref_mean:.2f} vs {self.other_mean:.2f}, difference {self.diff:+.2f} "
                f"[{interval_text(*self.diff_ci, what='bootstrap 95% CI')}; {welch}]; {self.pairs_text()}.")

    def to_dict(self) -> dict:
        return {**asdict(self), "verdict": self.verdict, "sentence": self.sentence()}

    @classmethod
    def from_dict(cls, d: dict, **changes) -> Comparison:
        """The inverse of `to_dict` (as read back from summary.json), with `changes` applied (e.g. labels).
        A record from before the permutation test was added is recomputed from its AUCs."""
        if "p" not in d:
            c = compare(d["task"], d["ref"], d["other"], d["ref_auc"], d["other_auc"], d["up_to"])
            return dataclasses.replace(c, **changes)
        kw = {f.name: d[f.name] for f in fields(cls) if f.name in d}
        kw.update({k: tuple(kw[k]) for k in ("ref_ci", "other_ci", "diff_ci", "poi_ci", "welch_ci", "pairs")},
                  **changes)
        return cls(**kw)


def compare(task: str, ref: str, other: str, ref_auc: Sequence[float], other_auc: Sequence[float], up_to: int,
            reps: int = 10_000, seed: int = 0) -> Comparison:
    """Every number of one comparison: the arms' means with bootstrap intervals, the difference with its
    bootstrap and Welch intervals, the permutation p, P(ref > other) and the pairs of runs."""
    x = np.asarray([v for v in ref_auc if not math.isnan(v)], dtype=float)
    y = np.asarray([v for v in other_auc if not math.isnan(v)], dtype=float)
    if x.size == 0 or y.size == 0:
        raise ValueError(f"{task}: no AUC for {ref if x.size == 0 else other}")
    rng = np.random.default_rng(seed)
    xb = x[rng.integers(0, x.size, (reps, x.size))].mean(axis=1)
    yb = y[rng.integers(0, y.size, (reps, y.size))].mean(axis=1)
    lo, hi = np.percentile(xb - yb, [2.5, 97.5])
    poi, poi_lo, poi_hi = stats.stratified_bootstrap_ci([x[:, None], y[:, None]], "poi", reps=reps, rng=rng)
    perm = stats.permutation_test(x, y, rng=rng)
    if x.size > 1 and y.size > 1:
        welch = stats.welch_interval(x, y)
        welch_ci, welch_p = (float(welch["ci"][0]), float(welch["ci"][1])), float(welch["p"])
    else:
        welch_ci, welch_p = (math.nan, math.nan), math.nan
    pairs = (int((x[:, None] > y[None]).sum()), int((x[:, None] < y[None]).sum()), int((x[:, None] == y[None]).sum()))
    return Comparison(
        task=task, ref=ref, other=other, up_to=int(up_to), ref_auc=x.tolist(), other_auc=y.tolist(),
        ref_mean=float(x.mean()), ref_ci=stats.percentile_bootstrap_ci(x, rng=rng),
        other_mean=float(y.mean()), other_ci=stats.percentile_bootstrap_ci(y, rng=rng),
        diff=float(x.mean() - y.mean()), diff_ci=(float(lo), float(hi)), poi=poi, poi_ci=(poi_lo, poi_hi),
        p=perm["p"], p_exact=perm["exact"], p_splits=perm["splits"], p_min=perm["min_p"],
        welch_ci=welch_ci, welch_p=welch_p, pairs=pairs,
    )


def adjust_across_targets(comparisons: list[Comparison]) -> list[Comparison]:
    """Holm's correction of the permutation p over the targets of one report, per pair of methods: a
    report that tests CUP against SAC on six targets makes six tests, and "ahead somewhere" must not come
    from the number of targets. One target: unchanged (p_holm None)."""
    families: dict[tuple[str, str], list[int]] = {}
    for i, c in enumerate(comparisons):
        families.setdefault((c.ref, c.other), []).append(i)
    out = list(comparisons)
    for idx in families.values():
        if len(idx) < 2:
            continue
        adjusted = stats.holm([comparisons[i].p for i in idx])
        for i, p in zip(idx, adjusted, strict=True):
            out[i] = dataclasses.replace(comparisons[i], p_holm=float(p), holm_family=len(idx))
    return out
