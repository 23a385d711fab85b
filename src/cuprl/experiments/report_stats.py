"""Every number of a report, from the grouped runs: curve bands, the per-task table, IQM and P(improvement), cost.

One statistics path, `cuprl.experiments.stats` (numpy, always installed; tests/test_stats.py checks it
against scipy and rliable). "Final" success is read at the last step every run of a task has logged,
so a report of a sweep still in progress compares methods at the same point of training. The
numbers are drawn from one seeded generator in a fixed order (success bands, return bands, then the
table's intervals), so a report is reproducible to the digit.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from cuprl.experiments import stats
from cuprl.experiments.report_runs import RETURN, SUCCESS, Groups, curve
from cuprl.experiments.verdict import adjust_across_targets, compare, success_auc

BACKEND = "numpy"  # recorded in summary.json: how the aggregate intervals were computed


@dataclass
class Band:
    """One method's curve on one task: mean over seeds and its 95% bootstrap band at each step."""

    steps: np.ndarray
    mean: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    seeds: int


@dataclass
class ReportNumbers:
    """What the figures and report.md show."""

    success_bands: dict[str, dict[str, Band]]
    return_bands: dict[str, dict[str, Band]]
    scores: dict[str, dict[str, np.ndarray]]  # label -> task -> final success per seed
    at: dict[str, int]  # task -> the step "final" refers to
    table: list[dict]  # one row per task and method
    aggregate: dict
    wall_clock: dict[str, dict[str, float]]
    comparisons: list[dict] = field(default_factory=list)  # reference vs each other method, per task


def curve_bands(groups: Groups, key: str, rng: np.random.Generator) -> dict[str, dict[str, Band]]:
    """task -> label -> the mean over seeds of `key` and its 95% bootstrap band (across seeds)."""
    out: dict[str, dict[str, Band]] = {}
    for task, by in groups.items():
        out[task] = {}
        for label, recs in by.items():
            steps, vals = curve(recs, key)
            mean, lo, hi = stats.bootstrap_mean_band(vals, rng=rng)
            out[task][label] = Band(steps, mean, lo, hi, vals.shape[0])
    return out


def final_scores(groups: Groups, key: str = SUCCESS) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, int]]:
    """label -> task -> per-seed score at the task's last common step; and that step per task."""
    scores: dict[str, dict[str, np.ndarray]] = defaultdict(dict)
    at: dict[str, int] = {}
    for task, by in groups.items():
        step = min(r.last_step for recs in by.values() for r in recs)
        at[task] = step
        for label, recs in by.items():
            vals = []
            for r in recs:
                logged = [s for s in r.series(key) if s <= step]
                vals.append(r.series(key)[max(logged)] if logged else math.nan)
            scores[label][task] = np.array(vals, dtype=float)
    return dict(scores), at


def task_table(groups: Groups, scores: dict[str, dict[str, np.ndarray]], returns: dict[str, dict[str, np.ndarray]],
               at: dict[str, int], algo_of: dict[str, str], rng: np.random.Generator) -> list[dict]:
    """Per task and method: final success (mean over seeds, 95% percentile-bootstrap CI), AUC and return.

    AUC is the success rate averaged over every evaluation up to the task's final step (mean over seeds).
    """
    table = []
    for task, by in groups.items():
        for label, recs in by.items():
            s = scores[label][task]
            lo, hi = stats.percentile_bootstrap_ci(s, rng=rng)
            auc = float(np.nanmean([success_auc(r.series(SUCCESS), at[task]) for r in recs]))
            table.append({"task": task, "method": label, "algo": algo_of[label], "seeds": int(len(s)),
                          "at_step": at[task], "success": float(np.nanmean(s)), "lo": lo, "hi": hi, "auc": auc,
                          "return": float(np.nanmean(returns[label][task]))})
    return table


def wall_clock(groups: Groups) -> dict[str, dict[str, float]]:
    """Per method: mean wall-clock seconds per 1000 env steps (time_s over steps at each run's last row,
    evaluations included) across its runs, and the ratio to SAC's on the same tasks when SAC ran."""
    per: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for task, by in groups.items():
        for label, recs in by.items():
            for r in recs:
                t, n = r.rows[-1].get("time_s", math.nan), r.last_step
                if n > 0 and math.isfinite(t):
                    per[label][task].append(1000.0 * t / n)
    sac = {task: float(np.mean(v)) for task, v in per.get("sac", {}).items()}
    out = {}
    for label, by_task in per.items():
        cost = float(np.mean([c for v in by_task.values() for c in v]))
        common = [t for t in by_task if t in sac]
        ratio = float(np.mean([np.mean(by_task[t]) / sac[t] for t in common])) if common else math.nan
        out[label] = {"s_per_1k_steps": cost, "vs_sac": ratio, "runs": sum(len(v) for v in by_task.values())}
    return out


def score_matrix(per_task: dict[str, np.ndarray], tasks: Sequence[str]) -> np.ndarray:
    """(runs x tasks) with the first k seeds of every task, k the fewest any task has (rliable's layout)."""
    k = min(len(per_task[t]) for t in tasks)
    return np.stack([per_task[t][:k] for t in tasks], axis=1)


def aggregate(scores: dict[str, dict[str, np.ndarray]], reference: str | None, reps: int = 2_000,
              seed: int = 0) -> dict:
    """IQM per method and probability of improvement of `reference` over every other method, with 95%
    stratified-bootstrap CIs (Agarwal et al. 2021); each interval starts from `seed` afresh."""
    iqm_rows = {}
    for label, per_task in scores.items():
        tasks = sorted(t for t, v in per_task.items() if len(v) and not np.isnan(v).all())
        if not tasks:
            continue
        m = score_matrix(per_task, tasks)
        point, lo, hi = stats.stratified_bootstrap_ci([m], "iqm", reps=reps, rng=seed)
        iqm_rows[label] = {"iqm": point, "lo": lo, "hi": hi, "tasks": len(tasks), "runs_per_task": m.shape[0]}
    poi_rows = {}
    if reference is not None and reference in scores:
        for label, per_task in scores.items():
            if label == reference:
                continue
            tasks = sorted(set(per_task) & set(scores[reference]))
            if not tasks:
                continue
            x, y = score_matrix(scores[reference], tasks), score_matrix(per_task, tasks)
            point, lo, hi = stats.stratified_bootstrap_ci([x, y], "poi", reps=reps, rng=seed)
            poi_rows[label] = {"poi": point, "lo": lo, "hi": hi, "tasks": len(tasks)}
    # "notice" stays (always None) so that summary.json keeps the keys earlier reports have
    return {"backend": BACKEND, "notice": None, "reference": reference, "reps": reps, "iqm": iqm_rows,
            "poi": poi_rows}


def report_numbers(groups: Groups, reference: str | None, algo_of: dict[str, str], reps: int = 2_000,
                   seed: int = 0) -> ReportNumbers:
    """All of a report's numbers (`algo_of`: each label's algorithm, for the table); the generator's draws
    follow one fixed order (see the module docstring)."""
    rng = np.random.default_rng(seed)
    success_bands = curve_bands(groups, SUCCESS, rng)
    return_bands = curve_bands(groups, RETURN, rng)
    scores, at = final_scores(groups, SUCCESS)
    returns, _ = final_scores(groups, RETURN)
    agg = aggregate(scores, reference, reps=reps, seed=seed)
    table = task_table(groups, scores, returns, at, algo_of, rng)
    return ReportNumbers(success_bands, return_bands, scores, at, table, agg, wall_clock(groups),
                         task_comparisons(groups, reference, at, seed=seed))


def task_comparisons(groups: Groups, reference: str | None, at: dict[str, int], seed: int = 0) -> list[dict]:
    """Per task, the reference method against each other method on the area under the success curve up to
    the task's final step (`cuprl.experiments.verdict.compare`: intervals across seeds, the permutation p,
    P(ref > other), a verdict), the p Holm-adjusted across the tasks for each pair of methods. Its own
    generator per comparison, so the report's other numbers do not move."""
    if reference is None:
        return []
    out = []
    for task, by in groups.items():
        if reference not in by:
            continue
        ref_auc = [success_auc(r.series(SUCCESS), at[task]) for r in by[reference]]
        for label, recs in by.items():
            if label == reference:
                continue
            other_auc = [success_auc(r.series(SUCCESS), at[task]) for r in recs]
            try:
                out.append(compare(task, reference, label, ref_auc, other_auc, at[task], seed=seed))
            except ValueError:  # an arm without any evaluation up to that step
                continue
    return [c.to_dict() for c in adjust_across_targets(out)]
