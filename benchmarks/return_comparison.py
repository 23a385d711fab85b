"""CUP against SAC on the evaluation return (the dense reward), where both arms' success is 0.

    python benchmarks/return_comparison.py ROOT [ROOT ...] [--ref cup --other sac]

For every task under the roots (run directories found and labelled as `cuprl report` does): each
run's mean evaluation return over all its evaluations (the area under the return curve, per
evaluation) and its final return; the difference of the two arms' means with a 95% bootstrap interval
(seeds resampled per arm), Welch's interval, the exact permutation p and the pairs of runs each arm wins,
by `cuprl.experiments.verdict.compare`, the same statistics and verdict rule the report uses for the
success AUC (ahead / behind only at p <= 0.05, Holm-adjusted across the tasks of each measure, with the
bootstrap interval excluding 0). Prints a markdown table.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from cuprl.experiments.report_runs import find_runs, group_runs
from cuprl.experiments.verdict import adjust_across_targets, compare


def returns_by_task(roots: list[Path]) -> dict[str, dict[str, list[list[float]]]]:
    """task -> method label -> one list of evaluation returns per run (the report's run discovery)."""
    runs, _ = find_runs(roots)
    return {task: {label: [[r["eval/return"] for r in rec.rows] for rec in recs] for label, recs in by.items()}
            for task, by in group_runs(runs).items()}


def interval(ci: tuple[float, float]) -> str:
    """[lo, hi]; a point (no spread in either arm) is not shown as an interval."""
    return "- (a point)" if ci[0] == ci[1] else f"[{ci[0]:+.1f}, {ci[1]:+.1f}]"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("roots", nargs="+", type=Path)
    ap.add_argument("--ref", default="cup")
    ap.add_argument("--other", default="sac")
    a = ap.parse_args()
    print("| task | seeds | measure | mean return " + a.ref + " | " + a.other + " | difference | bootstrap 95% CI | "
          "Welch 95% CI | p | Holm p | pairs won | verdict |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    by_measure: dict[str, list] = {"mean over evaluations": [], "final": []}
    for task, methods in sorted(returns_by_task(a.roots).items()):
        ref, other = methods.get(a.ref, []), methods.get(a.other, [])
        if not ref or not other:
            continue
        steps = min(len(r) for r in ref + other)
        by_measure["mean over evaluations"].append(compare(
            task, a.ref, a.other, [float(np.mean(r[:steps])) for r in ref], [float(np.mean(r[:steps])) for r in other],
            up_to=steps))
        by_measure["final"].append(compare(task, a.ref, a.other, [r[steps - 1] for r in ref],
                                           [r[steps - 1] for r in other], up_to=steps))
    # Holm across the tasks, for each measure on its own: the verdicts use the adjusted p
    rows = {(c.task, measure): c for measure, cs in by_measure.items() for c in adjust_across_targets(cs)}
    for (task, measure), c in sorted(rows.items()):
        verdict = {"ahead": f"{a.ref} ahead", "behind": f"{a.ref} behind", "no verdict": "no verdict",
                   "indistinguishable": "cannot be told apart"}[c.verdict]
        holm = "-" if c.p_holm is None else f"{c.p_holm:.3f}"
        seeds = f"{len(c.ref_auc)} vs {len(c.other_auc)}"
        print(f"| {task} | {seeds} | {measure} | {c.ref_mean:.1f} | {c.other_mean:.1f} | "
              f"{c.diff:+.1f} | {interval(c.diff_ci)} | {interval(c.welch_ci)} | {c.p:.3f} | {holm} | "
              f"{c.pairs[0]} : {c.pairs[1]} | "
              f"{verdict} |")

if __name__ == "__main__":
    main()
