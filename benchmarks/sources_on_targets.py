"""Each source policy acting alone (deterministic, its mean action) on each target task: how much of a
target a source solves with no learning at all, the reference for what reusing it can give. Usage:

    python benchmarks/sources_on_targets.py --out benchmarks/results/sources_on_targets/sources_on_targets.csv
    python benchmarks/sources_on_targets.py --targets peg-insert-side-v3,push-back-v3,shelf-place-v3 \
        --out benchmarks/results/sources_on_targets/sources_on_evaluation_targets.csv
"""

from __future__ import annotations

import argparse
import csv
import sys

import torch

from cuprl.analysis.rank_sources import act_alone
from cuprl.envs.pool import EnvPool
from cuprl.sources.specs import load_sources

SOURCES = ("zoo:reach-v3", "zoo:push-v3", "zoo:pick-place-v3")
TARGETS = ("push-wall-v3", "pick-place-wall-v3", "hammer-v3")


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--out", default="benchmarks/results/sources_on_targets/sources_on_targets.csv")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=12345)
    p.add_argument("--targets", default=",".join(TARGETS), help="comma-separated target tasks")
    args = p.parse_args()
    torch.set_num_threads(1)
    rows = []
    for target in args.targets.split(","):
        env_spec = EnvPool(target, [args.seed]).spec
        sources = load_sources(list(SOURCES), env_spec.observation_dim, env_spec.action_dim)
        for spec, src in zip(SOURCES, sources, strict=True):
            res = act_alone(src, target, args.seed, args.episodes)  # the one implementation (cuprl rank-sources')
            rows.append({"target": target, "source": spec, "episodes": args.episodes,
                         "success_rate": res.success_rate, "mean_return": res.mean_return})
            print(rows[-1], flush=True)
    with open(args.out, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(" ".join(sys.argv))


if __name__ == "__main__":
    main()
