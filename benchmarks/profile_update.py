"""Where an update's time goes (torch.profiler), SAC and CUP at the cpu preset, and the cheap levers timed
side by side: fused Adam, bf16 autocast for the networks, bf16 for CUP's scoring pass. The learner is the
stacked one SAC and CUP train with (cuprl.learners.grouped) as a group of one run (`--seed N`); results from
before issue #31 (benchmarks/results/profile_update.md) profiled the one-run SACLearner/CUPLearner. One torch
thread, a fixed random batch (39-dim obs, 4-dim actions as Meta-World), 3 random sources for CUP. Usage:

    python benchmarks/profile_update.py --out benchmarks/results/profile_update.md
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

from cuprl.config import CUPConfig, preset
from cuprl.learners.grouped import GroupCUP, GroupSAC
from cuprl.sources.base import RandomSource

OBS, ACT = 39, 4


def batch_for(learner: GroupSAC, b: int) -> dict[str, torch.Tensor]:
    """A fixed batch of the one run, (1, b, ...), with the sources' outputs."""
    g = torch.Generator().manual_seed(0)
    out = {"obs": torch.randn(1, b, OBS, generator=g), "action": torch.rand(1, b, ACT, generator=g) * 2 - 1,
           "reward": torch.randn(1, b, generator=g), "next_obs": torch.randn(1, b, OBS, generator=g),
           "terminated": torch.zeros(1, b)}
    out.update(learner.source_outputs(out["obs"]))
    return out


def variants() -> dict[str, GroupSAC]:
    sac = preset("cpu", "sac").sac
    sources = [RandomSource(OBS, ACT, seed=i) for i in range(3)]
    cup = lambda **kw: GroupCUP([0], OBS, ACT, sac, CUPConfig(kl_start=0, **kw), sources)  # noqa: E731
    fused = GroupSAC([0], OBS, ACT, sac)
    for name in ("actor_opt", "critic_opt", "alpha_opt"):
        opt = getattr(fused, name)
        setattr(fused, name, torch.optim.Adam(opt.param_groups[0]["params"], lr=3e-4, fused=True))
    return {
        "sac": GroupSAC([0], OBS, ACT, sac),
        "sac fused Adam": fused,
        "sac bf16 autocast": GroupSAC([0], OBS, ACT, dataclasses.replace(sac, precision="bf16")),
        "cup fp32 scoring": cup(score_precision="fp32"),
        "cup bf16 scoring": cup(score_precision="bf16"),
    }


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--out", default="benchmarks/results/profile_update.md")
    p.add_argument("--updates", type=int, default=50)
    p.add_argument("--rounds", type=int, default=4)
    args = p.parse_args()
    torch.set_num_threads(1)
    learners = variants()
    batches = {k: batch_for(v, preset("cpu").sac.batch_size) for k, v in learners.items()}
    seconds = dict.fromkeys(learners, 0.0)
    for name, lr in learners.items():  # warm-up
        for _ in range(5):
            lr.update(batches[name])
    for _ in range(args.rounds):  # interleaved: load changes hit every variant alike
        for name, lr in learners.items():
            t0 = time.perf_counter()
            for _ in range(args.updates):
                lr.update(batches[name])
            seconds[name] += time.perf_counter() - t0
    n = args.updates * args.rounds
    ms = {k: 1e3 * v / n for k, v in seconds.items()}
    lines = ["# One update at the cpu preset (2x256, batch 256, one thread; the stacked learner of one run): time "
             "and where it goes", "",
             f"Command: `{' '.join(['python'] + sys.argv)}`", "",
             "| variant | ms per update | vs SAC fp32 |", "|---|---:|---:|"]
    lines += [f"| {k} | {v:.2f} | {v / ms['sac']:.2f}x |" for k, v in ms.items()]
    for name in ("sac", "cup bf16 scoring"):
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(20):
                learners[name].update(batches[name])
        table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12)
        lines += ["", f"## torch.profiler, {name}, 20 updates", "", "```", table.strip(), "```"]
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:12]))


if __name__ == "__main__":
    main()
