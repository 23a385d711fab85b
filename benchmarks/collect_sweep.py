"""Copy the small, committable files of sweep run directories (config.json, experiment.json,
metrics.csv, policy.json, analysis/*.csv|png) into DEST, keeping each run's path below its sweep
root, so that `cuprl report DEST/...` rebuilds the report from the copy. Checkpoints, TensorBoard
logs and weights stay behind. Usage:

    python benchmarks/collect_sweep.py DEST SWEEP_ROOT [SWEEP_ROOT ...] [--min-steps N]

`--min-steps N` leaves out runs whose last logged step is below N (runs stopped before the end),
so that the report compares complete runs at the same step.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import strip_paths  # benchmarks/, beside this script

from cuprl.training.rundir import read_metrics

REPO = Path(__file__).resolve().parents[1]

FILES = ("config.json", "experiment.json", "metrics.csv", "policy.json")


def collect(dest: Path, roots: list[Path], min_steps: int = 0) -> tuple[int, list[str]]:
    n, left_out = 0, []
    for root in roots:
        for cfg in sorted(root.rglob("config.json")):
            run = cfg.parent
            rows = read_metrics(run) if (run / "metrics.csv").exists() else []
            if not rows or int(rows[-1]["step"]) < min_steps:
                left_out.append(f"{run} ({int(rows[-1]['step']) if rows else 0} steps)")
                continue
            out = dest / root.name / run.relative_to(root)
            out.mkdir(parents=True, exist_ok=True)
            for name in FILES:
                if (run / name).exists():
                    shutil.copy2(run / name, out / name)
            for extra in sorted((run / "analysis").glob("*")) if (run / "analysis").is_dir() else []:
                if extra.suffix in (".csv", ".png"):
                    (out / "analysis").mkdir(exist_ok=True)
                    shutil.copy2(extra, out / "analysis" / extra.name)
            n += 1
    return n, left_out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dest")
    p.add_argument("roots", nargs="+")
    p.add_argument("--min-steps", type=int, default=0)
    args = p.parse_args()
    n, left_out = collect(Path(args.dest), [Path(r) for r in args.roots], args.min_steps)
    print(f"copied {n} run(s) into {args.dest}")
    if Path(args.dest).resolve().is_relative_to(REPO):  # the copies are for committing: no paths of this machine
        strip_paths.main([args.dest])
    for run in left_out:
        print(f"left out (incomplete): {run}")


if __name__ == "__main__":
    main()
