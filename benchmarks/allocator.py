"""glibc keeping freed memory (cuprl.training.allocator) vs glibc's defaults, whole processes, alternating.

Each workload runs as a fresh process with CUPRL_KEEP_FREED_MEMORY=0 (glibc's defaults) and =1 (the default:
mmap threshold 32 MiB, trim threshold 512 MiB), alternating, `--reps` times; records each process's CPU
seconds, wall seconds and minor page faults, and whether metrics.csv (all but the wall-clock columns) and
the final policies are the same bytes.

    taskset -c 1 python benchmarks/allocator.py --reps 2 --out benchmarks/results/allocator
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

from cuprl.training.rundir import reproducible_metrics

ROOT = Path(__file__).resolve().parents[1]

# the learning tests' sparse comparison, CUP with two random sources, 4 seeds stacked (tests/test_learning.py)
LEARNING_ARM = """
import sys
sys.path.insert(0, {tests!r})
from test_learning import _cfg
from cuprl.sources import RandomSource
from cuprl.training.group import GroupTrainer
cfgs = [_cfg("cuprl/PointGoalSparse-v0", "cup", s, 3000, f"{{sys.argv[1]}}/s{{s}}") for s in range(4)]
GroupTrainer(cfgs, [RandomSource(4, 2, seed=1), RandomSource(4, 2, seed=2)]).run()
"""


def workloads(out: Path) -> dict[str, list[str]]:
    hammer = ["-m", "cuprl.cli.main", "train", "--task", "hammer-v3", "--algo", "cup", "--sources",
              "zoo:reach-v3,zoo:push-v3,zoo:pick-place-v3", "--seeds", "0,1", "--steps", "1500", "--random-steps",
              "500", "--cup.kl-start", "500", "--eval-every", "1500", "--eval-episodes", "1", "--no-progress",
              "--run-dir"]
    return {
        "learning test arm: PointGoalSparse, CUP + 2 random sources, 4 seeds x 3000 steps, 64x64":
            ["-c", LEARNING_ARM.format(tests=str(ROOT / "tests"))],
        "hammer-v3 CUP, 3 zoo sources, 2 seeds x 1500 steps (KL from 500), cpu preset 2x256": hammer,
    }


def run_once(args: list[str], run_dir: Path, keep: bool) -> dict:
    shutil.rmtree(run_dir, ignore_errors=True)
    env = {**os.environ, "CUPRL_KEEP_FREED_MEMORY": "1" if keep else "0"}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, *args, str(run_dir)], check=True, env=env, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_s = after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime
    return {"wall_s": round(wall, 2), "cpu_s": round(cpu_s, 2),
            "minor_faults": after.ru_minflt - before.ru_minflt}


def fingerprint(run_dir: Path) -> list:
    out = []
    for m in sorted(run_dir.rglob("metrics.csv")):
        out.append(reproducible_metrics(m.parent))
        out.append((m.parent / "policy.safetensors").read_bytes().hex())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    scratch = args.out / "_runs"
    cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")), platform.processor())
    result: dict = {"cpu": cpu, "python": platform.python_version(), "libc": " ".join(platform.libc_ver()),
                    "reps": args.reps, "workloads": {}}
    for name, wl in workloads(args.out).items():
        rows: dict[str, list] = {"defaults": [], "keep_freed": []}
        prints = {}
        for _ in range(args.reps):
            for keep in (False, True):
                label = "keep_freed" if keep else "defaults"
                rows[label].append(run_once(wl, scratch / label, keep))
                prints[label] = fingerprint(scratch / label)
                print(name[:40], label, rows[label][-1], flush=True)
        best = {k: min(r["cpu_s"] for r in v) for k, v in rows.items()}
        result["workloads"][name] = {**rows, "best_cpu_s": best,
                                     "cpu_ratio_defaults_over_keep": round(best["defaults"] / best["keep_freed"], 3),
                                     "bit_identical": prints["defaults"] == prints["keep_freed"]}
    shutil.rmtree(scratch, ignore_errors=True)
    (args.out / "allocator.json").write_text(json.dumps(result, indent=1) + "\n")
    summary = {k: (v["cpu_ratio_defaults_over_keep"], v["bit_identical"]) for k, v in result["workloads"].items()}
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
