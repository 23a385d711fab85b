"""Per-run table of a main-experiment result folder, as its README shows it (every number from metrics.csv).

    python benchmarks/main_runs_table.py benchmarks/results/main_50k_pbsp/runs

One row per run: success and return at every evaluation, and for CUP the fraction of sampled states
guided by a source (1 - cup/select/target) at the last evaluation, with each source's share.
"""

from __future__ import annotations

import sys
from pathlib import Path

from cuprl.training.rundir import read_metrics


def table(root: Path) -> str:
    lines = ["| run | success at each evaluation | return at each evaluation | guided by a source at the end |",
             "|---|---|---|---|"]
    for metrics in sorted(root.rglob("metrics.csv")):
        run = metrics.parent
        rows = read_metrics(run)
        task, method, seed = run.parts[-3], run.parts[-2], run.parts[-1]
        succ = " ".join(f"{r['eval/success_rate']:.1f}" for r in rows)
        ret = " ".join(f"{r['eval/return']:.0f}" for r in rows)
        last = rows[-1]
        guided = "-"
        if "cup/select/target" in last:
            shares = {k.split("/", 2)[2]: v for k, v in last.items()
                      if k.startswith("cup/select/") and k != "cup/select/target"}
            guided = f"{1 - last['cup/select/target']:.0%} (" + ", ".join(
                f"{name.split(':')[-1]} {v:.0%}" for name, v in sorted(shares.items())) + ")"
        lines.append(f"| {task} {method} {seed} (to step {int(last['step'])}) | {succ} | {ret} | {guided} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(table(Path(sys.argv[1])))
