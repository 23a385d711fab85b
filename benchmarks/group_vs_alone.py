"""Six seeds trained in one process (stacked) vs the same six seeds trained one per process.

Issue "many runs in one process", item 4: a run trained in a group must give the same metrics.csv as the
same seed trained alone. Trains `cuprl train --seeds S --run-dir OUT/grouped` and then, one after another on
the same core, `cuprl train --seed s --run-dir OUT/alone/s<s>` for each seed, at the demo's budget and
evaluation schedule; then compares every run's metrics.csv row by row (all but the wall-clock columns)
and its final policy's bytes, and writes `OUT/group_vs_alone.json` (whole-process wall and CPU times of
both ways included).

    taskset -c 0 python benchmarks/group_vs_alone.py --algo sac --out benchmarks/results/group_vs_alone
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

from cuprl.training.rundir import reproducible_metrics


def _cpu_model() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor()


def _timed(cmd: list[str], log: Path) -> dict:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    with log.open("w") as f:
        rc = subprocess.call(cmd, stdout=f, stderr=subprocess.STDOUT)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if rc != 0:
        sys.exit(f"{' '.join(cmd)} exited {rc}; see {log}")
    return {"command": cmd, "wall_s": round(wall, 1), "cpu_s": round(cpu, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--algo", default="sac", choices=["sac", "cup"])
    ap.add_argument("--task", default="hammer-v3")
    ap.add_argument("--sources", default="zoo:reach-v3,zoo:push-v3,zoo:pick-place-v3")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5])
    ap.add_argument("--steps", type=int, default=37_500)  # the demo's budget and schedule
    ap.add_argument("--eval-every", type=int, default=2500)
    ap.add_argument("--eval-episodes", type=int, default=10)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    common = ["cuprl", "train", "--task", args.task, "--algo", args.algo, "--preset", "cpu",
              "--steps", str(args.steps), "--eval-every", str(args.eval_every),
              "--eval-episodes", str(args.eval_episodes), "--no-progress"]
    if args.algo == "cup":
        common += ["--sources", args.sources]
    seeds = ",".join(map(str, args.seeds))
    grouped = _timed(common + ["--seeds", seeds, "--run-dir", str(args.out / "grouped")], args.out / "grouped.log")
    alone = []
    for s in args.seeds:
        alone.append(_timed(common + ["--seed", str(s), "--run-dir", str(args.out / "alone" / f"s{s}")],
                            args.out / f"alone_s{s}.log"))
    per_seed = {}
    for s in args.seeds:
        g, a = args.out / "grouped" / f"s{s}", args.out / "alone" / f"s{s}"
        rg, ra = reproducible_metrics(g), reproducible_metrics(a)
        differing = [i for i, (x, y) in enumerate(zip(rg, ra, strict=False)) if x != y]
        per_seed[s] = {
            "equal_but_timing": rg == ra,
            "rows": [len(rg), len(ra)],
            "first_differing_row": differing[0] if differing else None,
            "policy_sha256_equal": (g / "policy.safetensors").read_bytes() == (a / "policy.safetensors").read_bytes(),
            "final_eval": {k: ra[-1].get(k) for k in ("step", "eval/success_rate", "eval/return")},
        }
    result = {
        "cpu": _cpu_model(), "algo": args.algo, "task": args.task, "seeds": args.seeds, "steps": args.steps,
        "grouped": grouped, "alone": alone,
        "alone_wall_s": round(sum(r["wall_s"] for r in alone), 1),
        "alone_cpu_s": round(sum(r["cpu_s"] for r in alone), 1),
        "per_seed": per_seed,
        "all_metrics_equal_but_timing": all(v["equal_but_timing"] for v in per_seed.values()),
    }
    result["env_steps_per_s"] = {
        "grouped": round(len(args.seeds) * args.steps / grouped["wall_s"], 1),
        "alone": round(len(args.seeds) * args.steps / result["alone_wall_s"], 1),
    }
    (args.out / "group_vs_alone.json").write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({k: result[k] for k in ("all_metrics_equal_but_timing", "env_steps_per_s")}))


if __name__ == "__main__":
    main()
