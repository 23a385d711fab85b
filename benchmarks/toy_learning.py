"""Learning curves on the PointGoal toy task (the settings of tests/test_learning.py), plus CUP with
guided exploration, 2 seeds each. Usage:

    python benchmarks/toy_learning.py --out benchmarks/results/toy_learning.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile

import numpy as np
import torch

from cuprl.config import CUPConfig, SACConfig, TrainConfig
from cuprl.sources import RandomSource
from cuprl.sources.toy import GoToGoalSource
from cuprl.training.loop import train
from cuprl.training.rundir import read_metrics

ARMS = {
    "sac": ("sac", lambda: None, 0.0),
    "cup-useful": ("cup", lambda: [GoToGoalSource()], 0.0),
    "cup-useful+guided0.5": ("cup", lambda: [GoToGoalSource()], 0.5),
    "cup-2random": ("cup", lambda: [RandomSource(4, 2, seed=1), RandomSource(4, 2, seed=2)], 0.0),
}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--out", default="benchmarks/results/toy_learning.json")
    p.add_argument("--seeds", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(1)
    results = {"task": "cuprl/PointGoalSparse-v0", "steps": 6000, "eval_every": 1000, "arms": {}}
    for name, (algo, sources, guided) in ARMS.items():
        curves = []
        for seed in range(args.seeds):
            with tempfile.TemporaryDirectory() as tmp:
                cfg = TrainConfig(
                    task="cuprl/PointGoalSparse-v0", algo=algo, steps=6000, seed=seed, run_dir=tmp + "/r",
                    random_steps=1000, eval_every=1000, eval_episodes=10, buffer_size=20_000, progress=False,
                    sac=SACConfig(hidden=(64, 64), batch_size=128, init_temperature=0.1),
                    cup=CUPConfig(kl_start=1000, guided_exploration=guided),
                )
                train(cfg, sources())
                curves.append([r["eval/success_rate"] for r in read_metrics(tmp + "/r")])
        c = np.array(curves)
        results["arms"][name] = {"curves": c.tolist(), "mean_curve": c.mean(0).tolist(), "auc": float(c.mean())}
        print(name, np.round(c.mean(0), 2).tolist(), "AUC", round(float(c.mean()), 3), flush=True)
    results["config"] = dataclasses.asdict(cfg)
    with open(args.out, "w") as f:
        json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
