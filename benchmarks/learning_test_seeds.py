"""The sparse PointGoal learning test's arms over many seeds, each arm's seeds in one process
(tests/test_learning.py's settings).

    python benchmarks/learning_test_seeds.py sac OUT 0,1,2,3,4,5,6,7
    python benchmarks/learning_test_seeds.py cup-useful OUT 0,1,2,3,4,5,6,7
    python benchmarks/learning_test_seeds.py cup-useful OUT 0,1,2,3 '{"beta1": 0.0}'   # CUP options changed
    python benchmarks/learning_test_seeds.py cup-useful OUT 0,1,2 '{"compile": "on"}'  # TrainConfig fields too
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from cuprl.config import TrainConfig
from cuprl.sources import RandomSource
from cuprl.sources.toy import GoToGoalSource
from cuprl.training.group import GroupTrainer
from cuprl.training.rundir import read_metrics


def main() -> None:
    torch.set_num_threads(1)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_learning import _cfg  # the test's own settings

    kind, root, seeds = sys.argv[1], sys.argv[2], [int(s) for s in sys.argv[3].split(",")]
    algo, sources = {"sac": ("sac", None), "cup-useful": ("cup", [GoToGoalSource()]),
                     "cup-random": ("cup", [RandomSource(4, 2, seed=1), RandomSource(4, 2, seed=2)])}[kind]
    changes = json.loads(sys.argv[4]) if len(sys.argv) > 4 else {}
    top_fields = {f.name for f in dataclasses.fields(TrainConfig)}
    top = {k: v for k, v in changes.items() if k in top_fields}
    cup = {k: v for k, v in changes.items() if k not in top_fields}  # the rest are CUP options
    cfgs = [_cfg("cuprl/PointGoalSparse-v0", algo, s, 5000, f"{root}/{kind}-{s}") for s in seeds]
    cfgs = [dataclasses.replace(c, **top, cup=dataclasses.replace(c.cup, **cup)) for c in cfgs]
    t = time.time()
    GroupTrainer(cfgs, sources).run()
    curves = np.array([[r["eval/success_rate"] for r in read_metrics(c.run_dir)] for c in cfgs])
    print(kind, "per-seed AUC", curves.mean(1).round(2).tolist(), "mean", curves.mean().round(3),
          "final", curves[:, -1].mean().round(2), f"{time.time() - t:.0f}s", flush=True)
    print("  mean curve", curves.mean(0).round(3).tolist(), f"changed {changes}" if changes else "", flush=True)


if __name__ == "__main__":
    main()
