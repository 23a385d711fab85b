"""CUP's (and the other source-reusing learners') wall-clock cost per env step relative to SAC, side
by side in one process, on push-wall-v3, timed in interleaved chunks (SAC, CUP, ..., SAC, CUP, ...),
so a change in machine load hits every method alike.

3 sources of the zoo's architecture (2x256 tanh-Gaussian MLPs; `random:1..3`, so the benchmark
does not depend on which zoo files exist), CUP's KL term active from the first update, PTF's
options from the first step. Timed after a warm-up past the random phase. Each method runs on the trainer
`cuprl train --seed N` gives it: the group of one run (`GroupOfOne`) for the methods with a stacked learner
(SAC, CUP since issue #31; results from before timed their one-run `Trainer`), the one-run `Trainer` for a
method still without one. Usage:

    python benchmarks/overhead_cup.py --out benchmarks/results/overhead_cup.json [--presets cpu paper]
    python benchmarks/overhead_cup.py --algos sac cup multipolar ptf haar --presets cpu \
        --out benchmarks/results/overhead_methods.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from typing import Any

import torch

from cuprl.config import TrainConfig, preset
from cuprl.registry import method

SOURCES = ("random:1", "random:2", "random:3")


def one_run(cfg: TrainConfig) -> Any:
    """The trainer `cuprl train --seed N` runs for cfg.algo (cuprl.registry): `GroupOfOne` for a method with a
    stacked learner, else its one-run trainer."""
    return method(cfg.algo).trainer_class()(cfg)


def make_trainer(preset_name: str, variant: str, precision: str, tmp: str) -> Any:
    """`variant` is an algo name, optionally with `+bf16score` or `+fp32score` (CUP's scoring precision;
    plain `cup` uses the preset's default)."""
    algo, _, option = variant.partition("+")
    cfg = preset(preset_name, algo)
    random_steps = 2000 if preset_name == "cpu" else 5000
    cfg = dataclasses.replace(
        cfg, task="push-wall-v3", algo=algo, steps=10**9, run_dir=f"{tmp}/{variant}", progress=False,
        random_steps=random_steps, buffer_size=100_000, torch_threads=torch.get_num_threads(),
        sources=SOURCES if algo != "sac" else (),
        cup=dataclasses.replace(cfg.cup, kl_start=0, **({"score_precision": option[:4]} if option else {})),
        ptf=dataclasses.replace(cfg.ptf, option_start=0),
        sac=dataclasses.replace(cfg.sac, precision=precision),
    )
    trainer = one_run(cfg)
    advance(trainer, random_steps + 10 * cfg.num_envs)
    return trainer


def advance(trainer: Any, steps: int) -> float:
    """Seconds for `steps` more env steps of collect + train. A `GroupOfOne` collects and trains through its
    group (every run of it: this one); its member holds the run's step count."""
    loop, run = getattr(trainer, "group", trainer), getattr(trainer, "member", trainer)
    t0, target = time.perf_counter(), run.step + steps
    while run.step < target:
        loop.collect()
        loop.train()
    return time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--out", default="benchmarks/results/overhead_cup.json")
    p.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    p.add_argument("--precision", default="fp32")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--algos", nargs="+", default=["sac", "cup"],
                   help="SAC first: the others are timed against it; cup+bf16score / cup+fp32score set "
                   "CUP's scoring precision")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    for name in args.presets:
        chunk = 500 if name == "cpu" else 1000
        with tempfile.TemporaryDirectory() as tmp:
            trainers = {algo: make_trainer(name, algo, args.precision, tmp) for algo in args.algos}
            seconds = dict.fromkeys(args.algos, 0.0)
            for _ in range(args.rounds):  # interleaved, so load changes hit every method alike
                for algo, trainer in trainers.items():
                    seconds[algo] += advance(trainer, chunk)
        timed = chunk * args.rounds
        rate = {algo: timed / seconds[algo] for algo in args.algos}
        row = {"preset": name, "precision": args.precision, "threads": args.threads, "timed_env_steps": timed}
        for algo in args.algos:
            row[f"{algo}_steps_per_s"] = rate[algo]
            if algo != "sac":
                row[f"{algo}_over_sac_time_per_step"] = rate["sac"] / rate[algo]
        rows.append(row)
        print(json.dumps(row), flush=True)
    with open(args.out, "w") as f:
        json.dump({"task": "push-wall-v3", "sources": SOURCES, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
