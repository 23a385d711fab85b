"""Copy the small, committable part of run directories (config.json, metrics.csv, policy.json)
into benchmarks/results/NAME/ and draw their curves. Usage:

    python benchmarks/collect_runs.py NAME METHOD=RUN_DIR[,RUN_DIR...] [METHOD=...] [--key eval/success_rate]
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import strip_paths  # benchmarks/, beside this script

from cuprl.analysis.plots import plot_curves, plot_selection
from cuprl.experiments.report import markdown_table, summary_table


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("name")
    p.add_argument("groups", nargs="+", help="METHOD=RUN_DIR[,RUN_DIR...]")
    p.add_argument("--title", default="")
    args = p.parse_args()
    out = Path("benchmarks/results") / args.name
    out.mkdir(parents=True, exist_ok=True)
    runs: dict[str, list[Path]] = {}
    for group in args.groups:
        method, dirs = group.split("=", 1)
        for d in dirs.split(","):
            d = Path(d)
            dest = out / "runs" / d.name
            dest.mkdir(parents=True, exist_ok=True)
            for f in ("config.json", "metrics.csv", "policy.json"):
                if (d / f).exists():
                    shutil.copy(d / f, dest / f)
            runs.setdefault(method, []).append(dest)
    plot_curves(runs, out / "success_rate.png", title=args.title)
    plot_curves(runs, out / "return.png", key="eval/return", title=args.title)
    cup = [d for ds in runs.values() for d in ds if "cup" in d.name]
    if cup:
        plot_selection(cup, out / "cup_selection.png", title=args.title)
    strip_paths.main([str(out / "runs")])  # committed copies name no folder of this machine
    (out / "summary.md").write_text(markdown_table(summary_table(runs)) + "\n")
    print((out / "summary.md").read_text())


if __name__ == "__main__":
    main()
