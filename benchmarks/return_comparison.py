"""CUP against SAC on the evaluation return (the dense reward), where both arms' success is 0.

    python benchmarks/return_comparison.py ROOT [ROOT ...] [--ref cup --other sac]

For every task under the roots (run folders TASK/METHOD/sN/metrics.csv, as a sweep writes them): each
run's mean evaluation return over all its evaluations (the area under the return curve, per
evaluation) and its final return; the difference of the two arms' means with a 95% bootstrap interval
(seeds resampled per arm) and P(ref > other), by `cuprl.experiments.verdict.compare`, the same
statistics the report uses for the success AUC. Prints a markdown table.
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import numpy as np

from cuprl.experiments.verdict import compare
from cuprl.training.rundir import read_metrics


def runs_by_task(roots: list[Path]) -> dict[str, dict[str, list[list[float]]]]:
    """task -> method -> one list of evaluation returns per run."""
    out: dict[str, dict[str, list[list[float]]]] = defaultdict(lambda: defaultdict(list))
    for root in roots:
        for metrics in sorted(root.rglob("metrics.csv")):
            seed_dir = metrics.parent
            method, task = seed_dir.parent.name, seed_dir.parent.parent.name
            out[task][method].append([float(r["eval/return"]) for r in read_metrics(seed_dir)])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("roots", nargs="+", type=Path)
    ap.add_argument("--ref", default="cup")
    ap.add_argument("--other", default="sac")
    a = ap.parse_args()
    print("| task | seeds | measure | mean return " + a.ref + " | " + a.other + " | difference [95% CI] | "
          f"P({a.ref} > {a.other}) | verdict |")
    print("|---|---|---|---|---|---|---|---|")
    for task, methods in sorted(runs_by_task(a.roots).items()):
        ref, other = methods.get(a.ref, []), methods.get(a.other, [])
        if not ref or not other:
            continue
        steps = min(len(r) for r in ref + other)
        measures = {"mean over evaluations": ([float(np.mean(r[:steps])) for r in ref],
                                              [float(np.mean(r[:steps])) for r in other]),
                    "final": ([r[steps - 1] for r in ref], [r[steps - 1] for r in other])}
        for measure, (x, y) in measures.items():
            c = compare(task, a.ref, a.other, x, y, up_to=steps)
            verdict = {"ahead": f"{a.ref} ahead", "behind": f"{a.ref} behind",
                       "indistinguishable": "cannot be told apart"}[c.verdict]
            print(f"| {task} | {len(ref)} vs {len(other)} | {measure} | {c.ref_mean:.1f} | {c.other_mean:.1f} | "
                  f"{c.diff:+.1f} [{c.diff_ci[0]:+.1f}, {c.diff_ci[1]:+.1f}] | {c.poi:.2f} | {verdict} |")


if __name__ == "__main__":
    main()
