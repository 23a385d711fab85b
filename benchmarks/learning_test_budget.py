"""tests/test_learning.py's sparse-reward runs with one setting changed: CPU seconds and success curves.

    python benchmarks/learning_test_budget.py HIDDEN BATCH STEPS KINDS SEEDS [JSON]
    python benchmarks/learning_test_budget.py 64x64 128 5000 sac,cup-useful,cup-random 0,1 '{"num_envs": 4}'

KINDS: sac, cup-useful (the go-to-goal source), cup-random (two random sources). JSON: TrainConfig
fields to override, with "sac" for SACConfig fields. Results: benchmarks/results/learning_test_budget/.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time

import numpy as np
import torch

from cuprl.config import CUPConfig, SACConfig, TrainConfig
from cuprl.sources import RandomSource
from cuprl.sources.toy import GoToGoalSource
from cuprl.training.loop import train
from cuprl.training.rundir import read_metrics


def main(argv: list[str]) -> None:
    torch.set_num_threads(1)
    hidden = tuple(int(x) for x in argv[0].split("x"))
    batch, steps = int(argv[1]), int(argv[2])
    kinds, seeds = argv[3].split(","), [int(s) for s in argv[4].split(",")]
    extra = json.loads(argv[5]) if len(argv) > 5 else {}
    sac_extra = extra.pop("sac", {})
    root = tempfile.mkdtemp()
    for kind in kinds:
        for seed in seeds:
            algo, sources = {
                "sac": ("sac", None),
                "cup-useful": ("cup", [GoToGoalSource()]),
                "cup-random": ("cup", [RandomSource(4, 2, seed=1), RandomSource(4, 2, seed=2)]),
            }[kind]
            cfg = TrainConfig(
                task="cuprl/PointGoalSparse-v0", algo=algo, steps=steps, seed=seed, run_dir=f"{root}/{kind}-{seed}",
                random_steps=1000, eval_every=1000, eval_episodes=10, buffer_size=20_000, progress=False,
                sac=SACConfig(hidden=hidden, batch_size=batch, init_temperature=0.1, **sac_extra),
                cup=CUPConfig(kl_start=1000), **extra,
            )
            start = time.process_time()
            train(cfg, sources)
            cpu = time.process_time() - start
            curve = [r["eval/success_rate"] for r in read_metrics(cfg.run_dir)]
            print(f"{kind:10s} s{seed} cpu {cpu:5.1f}s curve {np.round(curve, 2).tolist()} auc {np.mean(curve):.2f}",
                  flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
