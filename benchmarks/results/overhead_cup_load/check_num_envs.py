"""CUP / SAC time per env step at 1 and 2 env copies, interleaved in one process (run from the repo root).

Reuses benchmarks/overhead_cup.py's trainer set-up with the cpu preset's `num_envs` replaced.
"""

import dataclasses
import sys
import tempfile

import torch

sys.path.insert(0, "benchmarks")
import overhead_cup  # noqa: E402

torch.set_num_threads(1)
original_preset = overhead_cup.preset


def with_num_envs(num_envs: int):
    def preset(name, algo="sac"):
        return dataclasses.replace(original_preset(name, algo), num_envs=num_envs)

    return preset


with tempfile.TemporaryDirectory() as tmp:
    trainers = {}
    for ne in (1, 2):
        overhead_cup.preset = with_num_envs(ne)
        for algo in ("sac", "cup"):
            trainers[(ne, algo)] = overhead_cup.make_trainer("cpu", algo, "fp32", f"{tmp}/{ne}")
    overhead_cup.preset = original_preset
    seconds = dict.fromkeys(trainers, 0.0)
    for _ in range(4):
        for key, trainer in trainers.items():
            seconds[key] += overhead_cup.advance(trainer, 400)
for ne in (1, 2):
    print(ne, "sac", 1600 / seconds[(ne, "sac")], "cup", 1600 / seconds[(ne, "cup")],
          "ratio", seconds[(ne, "cup")] / seconds[(ne, "sac")])
