"""Whole-process time of one SAC job: `cuprl train` vs Stable-Baselines3 2.9 at identical settings.

What a user feels: each job is a fresh `python` process (imports, env creation, random phase,
learning, one final evaluation episode, exit), timed from outside with a wall clock. The jobs
alternate (cuprl, SB3, cuprl, SB3, ...) so a change of machine load hits both alike; the medians are
compared. Same env (cuprl's Meta-World factory: fresh goals each episode), one torch thread each.

    python benchmarks/e2e_vs_sb3.py --rounds 3 --out benchmarks/results/e2e_vs_sb3.json

Settings: SB3's default (2x256, batch 256, 1 update per transition) and the paper's (3x400, batch
1280, 10 env copies, 1 update per 10 transitions). `--extra` adds cuprl variants (e.g. bf16).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

TASK = "push-wall-v3"
SETTINGS = {
    "sb3_default": dict(hidden=(256, 256), batch=256, num_envs=1, steps=4000, random=1000),
    "paper": dict(hidden=(400, 400, 400), batch=1280, num_envs=10, steps=20000, random=5000),
}


def cuprl_cmd(s: dict, run_dir: str, extra: list[str]) -> list[str]:
    return [sys.executable, "-m", "cuprl.cli.main", "train", "--task", TASK, "--algo", "sac",
            "--steps", str(s["steps"]), "--random-steps", str(s["random"]), "--num-envs", str(s["num_envs"]),
            "--sac.hidden", *map(str, s["hidden"]), "--sac.batch-size", str(s["batch"]),
            "--sac.init-temperature", "1.0", "--buffer-size", "200000", "--eval-every", str(s["steps"]),
            "--eval-episodes", "1", "--torch-threads", "1", "--no-progress", "--run-dir", run_dir, *extra]


def sb3_job(name: str) -> None:
    """The SB3 side, run as its own process: the same job as `cuprl_cmd`."""
    import warnings

    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import DummyVecEnv

    from cuprl.envs import make_env

    torch.set_num_threads(1)
    s = SETTINGS[name]
    env = DummyVecEnv([lambda i=i: make_env(TASK, seed=i) for i in range(s["num_envs"])])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = SAC("MlpPolicy", env, batch_size=s["batch"], learning_starts=s["random"], train_freq=1,
                    gradient_steps=1, buffer_size=200_000, policy_kwargs=dict(net_arch=list(s["hidden"])),
                    seed=0, device="cpu", verbose=0)
        model.learn(s["steps"])
        evaluate_policy(model, make_env(TASK, seed=123), n_eval_episodes=1)


def timed(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "MUJOCO_GL": "egl"})
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{r.stderr[-2000:]}")
    return time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--out", default="benchmarks/results/e2e_vs_sb3.json")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--settings", nargs="+", default=list(SETTINGS))
    p.add_argument("--extra", nargs="*", default=["bf16=--sac.precision bf16"],
                   help="cuprl variants NAME=OPTIONS timed beside plain cuprl")
    p.add_argument("--sb3-job", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.sb3_job:
        sb3_job(args.sb3_job)
        return
    variants = {"cuprl": []} | {v.split("=", 1)[0]: v.split("=", 1)[1].split() for v in args.extra}
    rows = []
    for name in args.settings:
        s = SETTINGS[name]
        times: dict[str, list[float]] = {"sb3": [], **{k: [] for k in variants}}
        loads = []
        with tempfile.TemporaryDirectory() as tmp:
            for r in range(args.rounds):
                for k, extra in variants.items():
                    times[k].append(timed(cuprl_cmd(s, f"{tmp}/{k}-{r}", extra)))
                times["sb3"].append(timed([sys.executable, __file__, "--sb3-job", name]))
                loads.append(os.getloadavg()[0])
        med = {k: statistics.median(v) for k, v in times.items()}
        row = {"setting": name, **s, "seconds": times, "median_s": med, "load_avg_1min": loads,
               **{f"{k}_speedup_vs_sb3": med["sb3"] / med[k] for k in variants}}
        rows.append(row)
        print(json.dumps(row), flush=True)
    with open(args.out, "w") as f:
        json.dump({"task": TASK, "rounds": args.rounds, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
