"""CUP against SAC on the evaluation return (the dense reward), where both arms' success is 0.

    python benchmarks/return_comparison.py ROOT [ROOT ...] [--ref cup --other sac]

For every task under the roots (run directories found and labelled as `cuprl report` does): each
run's mean evaluation return over all its evaluations (the area under the return curve, per
evaluation) and its final return; the difference of the two arms' means with a 95% bootstrap interval
(seeds resampled per arm), Welch's interval, the exact permutation p and the pairs of runs each arm wins,
by `cuprl.experiments.verdict.compare`, the same statistics and verdict rule the report uses for the
success AUC (ahead / behind only at p <= 0.05 with the bootstrap interval excluding 0). Prints a markdown
table.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from cuprl.experiments.report_runs import find_runs, group_runs
from cuprl.experiments.verdict import compare


def returns_by_task(roots: list[Path]) -> dict[str, dict[str, list[list[float]]]]:
    """task -> method label -> one list of evaluation returns per run (the report's run discovery)."""
    runs, _ = find_runs(roots)
    return {task: {label: [[r["eval/return"] for r in rec.rows] for rec in recs] for label, recs in by.items()}
            for task, by in group_runs(runs).items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("roots", nargs="+", type=Path)
    ap.add_argument("--ref", default="cup")
    ap.add_argument("--other", default="sac")
    a = ap.parse_args()
    print("| task | seeds | measure | mean return " + a.ref + " | " + a.other + " | difference | bootstrap 95% CI | "
          "Welch 95% CI | p | pairs won | verdict |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for task, methods in sorted(returns_by_task(a.roots).items()):
        ref, other = methods.get(a.ref, []), methods.get(a.other, [])
        if not ref or not other:
            continue
        steps = min(len(r) for r in ref + other)
        measures = {"mean over evaluations": ([float(np.mean(r[:steps])) for r in ref],
                                              [float(np.mean(r[:steps])) for r in other]),
                    "final": ([r[steps - 1] for r in ref], [r[steps - 1] for r in other])}
        for measure, (x, y) in measures.items():
            c = compare(task, a.ref, a.other, x, y, up_to=steps)
            verdict = {"ahead": f"{a.ref} ahead", "behind": f"{a.ref} behind", "no verdict": "no verdict",
                       "indistinguishable": "cannot be told apart"}[c.verdict]
            print(f"| {task} | {len(ref)} vs {len(other)} | {measure} | {c.ref_mean:.1f} | {c.other_mean:.1f} | "
                  f"{c.diff:+.1f} | [{c.diff_ci[0]:+.1f}, {c.diff_ci[1]:+.1f}] | "
                  f"[{c.welch_ci[0]:+.1f}, {c.welch_ci[1]:+.1f}] | {c.p:.3f} | {c.pairs[0]} : {c.pairs[1]} | "
                  f"{verdict} |")

if __name__ == "__main__":
    main()
