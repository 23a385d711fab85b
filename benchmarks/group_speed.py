"""Env steps per second per core: seeds trained in one process (stacked networks) vs one run per process.

    python benchmarks/group_speed.py --out benchmarks/results/group_speed [--algos sac cup] [--sizes 1 2 4 6 12]
    python benchmarks/group_speed.py --core 0 --algos multipolar ptf haar --sizes 1 6 --profile-size 0 \
        --out benchmarks/results/group_speed_baselines

Whole processes (`cuprl train`, start-up included), at the cpu preset on hammer-v3 with the demo's zoo
sources for every method but SAC, CUP's KL on from the first update (`--cup.kl-start 0`), one torch thread,
each pinned to one core:

1. side by side (two idle cores): a process training a group of 6 seeds on core 0 while core 1 trains
   single runs back to back until it ends; then the cores swapped. Rate per core = env steps the process
   made / its wall time. `--core N` instead: everything on core N, alternating a group of 6 and six single
   runs one after another (for a machine whose other core is busy with something steady).
2. the curve over S runs per process: the stacked update alone, seconds per run-update at each S
   (cuprl.training.group.best_group_size's timing, the same numbers `auto` packing uses), and a breakdown
   of where a whole group's time goes (--profile-size).

State the CPU: the script writes `lscpu`'s model name and flags next to the numbers.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from pathlib import Path

SOURCES = "zoo:reach-v3,zoo:push-v3,zoo:pick-place-v3"


def cpu_info() -> dict:
    out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    model = next((ln.split(":", 1)[1].strip() for ln in out.splitlines() if ln.startswith("Model name")), "?")
    flags = next((ln.split(":", 1)[1].split() for ln in out.splitlines() if ln.startswith("Flags")), [])
    return {"model": model, "vector_extensions": sorted(f for f in flags if f.startswith(("avx", "amx", "sse4")))}


def command(algo: str, seeds: list[int], run_dir: Path, steps: int, random_steps: int) -> list[str]:
    cmd = [sys.executable, "-m", "cuprl.cli.main", "train", "--task", "hammer-v3", "--algo", algo,
           "--steps", str(steps), "--random-steps", str(random_steps), "--eval-every", str(steps),
           "--eval-episodes", "1", "--no-progress", "--run-dir", str(run_dir)]
    if algo != "sac":  # every other off-policy method reuses the sources (its source outputs are stored too)
        cmd += ["--sources", SOURCES]
    if algo == "cup":
        cmd += ["--cup.kl-start", "0"]
    cmd += ["--seeds", ",".join(map(str, seeds))] if len(seeds) > 1 else ["--seed", str(seeds[0])]
    cmd += ["--buffer-size", "20000"]  # the runs are short: a 1M buffer per seed would only cost allocation
    return cmd


def launch(cmd: list[str], core: int, log: Path) -> subprocess.Popen:
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(["taskset", "-c", str(core), *cmd], stdout=log.open("w"), stderr=subprocess.STDOUT,
                            env=env)


def side_by_side(algo: str, size: int, group_core: int, work: Path, steps: int, random_steps: int,
                 tag: str) -> dict:
    """The group on `group_core`, single runs back to back on the other core while it trains."""
    other = 1 - group_core
    t0 = time.perf_counter()
    group = launch(command(algo, list(range(size)), work / f"{tag}-group", steps, random_steps), group_core,
                   work / f"{tag}-group.log")
    singles, n = [], 0
    while group.poll() is None:
        s0 = time.perf_counter()
        p = launch(command(algo, [100 + n], work / f"{tag}-single{n}", steps, random_steps), other,
                   work / f"{tag}-single{n}.log")
        p.wait()
        if p.returncode != 0:
            raise RuntimeError(f"single run failed: {work}/{tag}-single{n}.log")
        singles.append(time.perf_counter() - s0)
        n += 1
    group_wall = time.perf_counter() - t0
    if group.returncode != 0:
        raise RuntimeError(f"group failed: {work}/{tag}-group.log")
    # singles still running when the group ended were waited for: their walls are full runs too
    single = sum(singles) / len(singles)
    return {"algo": algo, "size": size, "group_core": group_core, "group_wall_s": round(group_wall, 2),
            "group_steps_per_s_per_core": round(size * steps / group_wall, 1),
            "single_runs": len(singles), "single_wall_s": round(single, 2),
            "single_steps_per_s_per_core": round(steps / single, 1),
            "ratio": round((size * steps / group_wall) / (steps / single), 3)}


def alternating(algo: str, size: int, core: int, work: Path, steps: int, random_steps: int, tag: str) -> dict:
    """On one core: the group of `size`, then `size` single runs one after another."""
    t0 = time.perf_counter()
    p = launch(command(algo, list(range(size)), work / f"{tag}-group", steps, random_steps), core,
               work / f"{tag}-group.log")
    p.wait()
    group_wall = time.perf_counter() - t0
    singles = []
    for n in range(size):
        s0 = time.perf_counter()
        q = launch(command(algo, [n], work / f"{tag}-single{n}", steps, random_steps), core, work / f"{tag}-s{n}.log")
        q.wait()
        singles.append(time.perf_counter() - s0)
    if p.returncode or q.returncode:
        raise RuntimeError(f"a run failed: {work}/{tag}-*.log")
    return {"algo": algo, "size": size, "core": core, "group_wall_s": round(group_wall, 2),
            "group_steps_per_s_per_core": round(size * steps / group_wall, 1),
            "single_wall_s": round(sum(singles), 2),
            "single_steps_per_s_per_core": round(size * steps / sum(singles), 1),
            "ratio": round(sum(singles) / group_wall, 3)}


def update_curve(algo: str, sizes: list[int]) -> list[dict]:
    """Seconds per run-update of the stacked update at each size (cpu preset, hammer-v3's shapes)."""
    import dataclasses

    from cuprl.config import preset
    from cuprl.training import group

    cfg = dataclasses.replace(preset("cpu", algo), task="hammer-v3", sources=tuple(SOURCES.split(",")) if algo != "sac"
                              else ())
    group.PROBE_SIZES = tuple(sizes)
    chosen, seconds = group.best_group_size(cfg, 39, 4, max_size=max(sizes))
    return [{"algo": algo, "size": k, "ms_per_run_update": round(v * 1000, 2),
             "vs_one_run": round(seconds[min(seconds)] / v, 3), "chosen": k == chosen} for k, v in seconds.items()]


def profile(algo: str, size: int, steps: int, random_steps: int, work: Path, core: int = 0) -> dict:
    """Where a group's time goes: env stepping and buffer writes, batched inference, updates, evaluation."""
    code = f"""
import json, time, torch
torch.set_num_threads(1)
from cuprl.cli.train_cmd import parse_group
from cuprl.training import group as G
cfgs = parse_group({command(algo, list(range(size)), work / f'profile-{algo}', steps, random_steps)[4:]!r})
t = {{"collect": 0.0, "train": 0.0, "env_step": 0.0}}
orig_collect, orig_train = G.GroupTrainer.collect, G.GroupTrainer.train
from cuprl.envs import pool as P
orig_step = P.EnvPool.step
def timed(name, fn):
    def w(*a, **k):
        s = time.perf_counter(); r = fn(*a, **k); t[name] += time.perf_counter() - s; return r
    return w
G.GroupTrainer.collect = timed("collect", orig_collect)
G.GroupTrainer.train = timed("train", orig_train)
P.EnvPool.step = timed("env_step", orig_step)
s = time.perf_counter(); G.train_group(cfgs); wall = time.perf_counter() - s
print(json.dumps({{"wall_s": wall, **t}}))
"""
    out = subprocess.run(["taskset", "-c", str(core), sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "MUJOCO_GL": "egl"})
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-2000:])
    t = json.loads(out.stdout.strip().splitlines()[-1])
    wall = t["wall_s"]
    return {"algo": algo, "size": size, "wall_s": round(wall, 2),
            "env_step_share (training and evaluation envs)": round(t["env_step"] / wall, 3),
            "collection_other_than_env_steps_share": round(max(t["collect"] - t["env_step"], 0.0) / wall, 3),
            "update_share": round(t["train"] / wall, 3),
            "rest_share (start-up, evaluation, checkpoints)": round(1 - (t["collect"] + t["train"]) / wall, 3)}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--out", default="benchmarks/results/group_speed")
    p.add_argument("--algos", nargs="+", default=["sac", "cup"])
    p.add_argument("--sizes", nargs="+", type=int, default=[1, 2, 4, 6, 12])
    p.add_argument("--steps", type=int, default=2500)
    p.add_argument("--random-steps", type=int, default=500)
    p.add_argument("--profile-size", type=int, default=6)
    p.add_argument("--work", default="/tmp/cuprl-group-speed")
    p.add_argument("--core", type=int, help="run everything on this core, alternating (default: both, side by side)")
    args = p.parse_args()
    out, work = Path(args.out), Path(args.work)
    out.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    result = {"argv": sys.argv, "cpu": cpu_info(), "steps_per_run": args.steps, "random_steps": args.random_steps,
              "six_vs_six": [], "curve": [], "profile": []}

    def save() -> None:
        (out / "group_speed.json").write_text(json.dumps(result, indent=2) + "\n")

    for algo in args.algos:
        if args.core is None:
            for core in (0, 1):  # alternate which core the group gets
                result["six_vs_six"].append(side_by_side(algo, 6, core, work, args.steps, args.random_steps,
                                                         f"{algo}-6v6-c{core}"))
                print(result["six_vs_six"][-1], flush=True)
                save()
        else:
            result["six_vs_six"].append(alternating(algo, 6, args.core, work, args.steps, args.random_steps,
                                                    f"{algo}-6v6"))
            print(result["six_vs_six"][-1], flush=True)
            save()
    for algo in args.algos:
        result["curve"] += update_curve(algo, args.sizes)
        print(result["curve"][-len(args.sizes):], flush=True)
        save()
        if args.profile_size:
            result["profile"].append(profile(algo, args.profile_size, args.steps, args.random_steps, work,
                                             args.core or 0))
            print(result["profile"][-1], flush=True)
            save()
    with (out / "curve.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(result["curve"][0]))
        w.writeheader()
        w.writerows(result["curve"])


if __name__ == "__main__":
    main()
