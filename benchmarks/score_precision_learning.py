"""Learning with CUP's scoring pass in bf16 vs fp32, side by side: PointGoalSparse (the settings of
tests/test_learning.py, CUP with the go-to-goal source), N seeds per arm, alternating arms. Success after
every 1000 of 6000 steps; the report gives the mean curve, the area under it per seed and the verdict of
cuprl.experiments.verdict (bf16 vs fp32). Usage:

    python benchmarks/score_precision_learning.py --seeds 5 --out benchmarks/results/score_precision
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from cuprl.config import CUPConfig, SACConfig, TrainConfig
from cuprl.experiments.verdict import compare
from cuprl.sources.toy import GoToGoalSource
from cuprl.training.loop import train
from cuprl.training.rundir import read_metrics


def curve(precision: str, seed: int) -> tuple[list[float], float]:
    with tempfile.TemporaryDirectory() as tmp:
        cfg = TrainConfig(
            task="cuprl/PointGoalSparse-v0", algo="cup", steps=6000, seed=seed, run_dir=tmp + "/r",
            random_steps=1000, eval_every=1000, eval_episodes=10, buffer_size=20_000, progress=False,
            sac=SACConfig(hidden=(64, 64), batch_size=128, init_temperature=0.1),
            cup=CUPConfig(kl_start=1000, score_precision=precision),
        )
        t0 = time.perf_counter()
        train(cfg, [GoToGoalSource()])
        return [r["eval/success_rate"] for r in read_metrics(tmp + "/r")], time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--out", default="benchmarks/results/score_precision")
    p.add_argument("--seeds", type=int, default=5)
    args = p.parse_args()
    torch.set_num_threads(1)
    arms: dict[str, dict] = {"fp32": {"curves": [], "seconds": []}, "bf16": {"curves": [], "seconds": []}}
    for seed in range(args.seeds):
        for precision in ("fp32", "bf16"):  # alternating, so load changes hit both arms alike
            c, s = curve(precision, seed)
            arms[precision]["curves"].append(c)
            arms[precision]["seconds"].append(s)
            print(precision, seed, c, f"{s:.0f} s", flush=True)
    auc = {k: [float(np.mean(c)) for c in v["curves"]] for k, v in arms.items()}
    cmp = compare("cuprl/PointGoalSparse-v0", "bf16", "fp32", auc["bf16"], auc["fp32"], 6000)
    result = {"argv": sys.argv, "task": "cuprl/PointGoalSparse-v0", "steps": 6000, "eval_every": 1000,
              "arms": {k: {**v, "mean_curve": np.mean(v["curves"], axis=0).tolist(), "auc": auc[k]}
                       for k, v in arms.items()},
              "comparison": cmp.to_dict()}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "learning_pointgoal.json").write_text(json.dumps(result, indent=2) + "\n")
    print(cmp.sentence())


if __name__ == "__main__":
    main()
