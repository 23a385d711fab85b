"""Env steps/s after warm-up: cuprl SAC vs Stable-Baselines3 2.9 SAC at identical settings, push-wall-v3.

Two settings: the paper's (3x400, batch 1280, 1 update per 10 transitions) and SB3's default
(2x256, batch 256, 1 update per transition). All variants live in this one process and are timed
in interleaved chunks (SB3, cuprl fp32, cuprl bf16, SB3, ...), so a change of machine load during
the run hits every variant alike. Same torch thread count for all. cuprl's SAC runs as `cuprl train --seed 0`
does: the group of one run (`GroupOfOne`, the stacked learner; results from before issue #31 timed the
one-run `Trainer`). Usage:

    python benchmarks/speed_sac.py --out benchmarks/results/speed_sac.json [--threads 1] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
import warnings

import torch

from cuprl.config import SACConfig, TrainConfig
from cuprl.envs import make_env
from cuprl.training.group import GroupOfOne

SETTINGS = {
    "paper": dict(hidden=(400, 400, 400), batch=1280, transitions_per_update=10, chunk=1000, starts=5000),
    "sb3_default": dict(hidden=(256, 256), batch=256, transitions_per_update=1, chunk=500, starts=2000),
}


class CuprlRunner:
    def __init__(self, s: dict, precision: str, tmp: str):
        cfg = TrainConfig(
            task="push-wall-v3", steps=10**9, seed=0, run_dir=tmp, random_steps=s["starts"],
            num_envs=s["transitions_per_update"], updates_per_iteration=1, buffer_size=200_000, progress=False,
            sac=SACConfig(hidden=s["hidden"], batch_size=s["batch"], precision=precision),
        )
        self.trainer = GroupOfOne(cfg)
        self.advance(s["starts"] + s["chunk"] // 2)  # random phase + warm-up

    def advance(self, steps: int) -> float:
        group, run = self.trainer.group, self.trainer.member  # the group collects and trains its one run
        t0, target = time.perf_counter(), run.step + steps
        while run.step < target:
            group.collect()
            group.train()
        return time.perf_counter() - t0


class SB3Runner:
    def __init__(self, s: dict):
        from stable_baselines3 import SAC

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.model = SAC(
                "MlpPolicy", make_env("push-wall-v3", seed=0), batch_size=s["batch"], learning_starts=s["starts"],
                train_freq=s["transitions_per_update"], gradient_steps=1, buffer_size=200_000,
                policy_kwargs=dict(net_arch=list(s["hidden"])), seed=0, device="cpu", verbose=0,
            )
        self.done = 0
        self.advance(s["starts"] + s["chunk"] // 2)

    def advance(self, steps: int) -> float:
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.model.learn(steps, reset_num_timesteps=self.done == 0)
        self.done += steps
        return time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--out", default="benchmarks/results/speed_sac.json")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--settings", nargs="+", default=list(SETTINGS))
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    results = {"task": "push-wall-v3", "threads": args.threads, "rounds": args.rounds, "torch": torch.__version__,
               "cpu_count": os.cpu_count(), "rows": []}
    for name in args.settings:
        s = SETTINGS[name]
        with tempfile.TemporaryDirectory() as tmp:
            runners = {"sb3": SB3Runner(s), "cuprl_fp32": CuprlRunner(s, "fp32", tmp + "/a"),
                       "cuprl_bf16": CuprlRunner(s, "bf16", tmp + "/b")}
            seconds = dict.fromkeys(runners, 0.0)
            load = []
            for _ in range(args.rounds):
                for k, r in runners.items():
                    seconds[k] += r.advance(s["chunk"])
                load.append(os.getloadavg()[0])
        row = {"setting": name, "hidden": list(s["hidden"]), "batch": s["batch"],
               "transitions_per_update": s["transitions_per_update"], "timed_env_steps": s["chunk"] * args.rounds,
               **{f"{k}_steps_per_s": s["chunk"] * args.rounds / v for k, v in seconds.items()},
               "load_avg_1min": load}
        row["speedup_fp32"] = row["cuprl_fp32_steps_per_s"] / row["sb3_steps_per_s"]
        row["speedup_bf16"] = row["cuprl_bf16_steps_per_s"] / row["sb3_steps_per_s"]
        results["rows"].append(row)
        print(json.dumps(row), flush=True)
    with open(args.out, "w") as f:
        json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
