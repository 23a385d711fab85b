"""Check, on every Meta-World v3 task, that a rewound evaluation pool replays a fresh pool's episodes.

The training loop builds its evaluation envs once and rewinds them (`cuprl.training.Evaluator`);
this is the exhaustive version of tests/test_envs.py's check. For each task: two evaluations of
two fixed random linear policies on freshly built pools, then the same policies in the order
0, 1, 0 on one rewound pool; every return and success must be bit-identical.

    python benchmarks/check_eval_rewind.py --out benchmarks/results/eval_rewind/check.json
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from cuprl.envs.factory import list_metaworld_tasks
from cuprl.training.evaluate import Evaluator, evaluate


def linear_policy(obs_dim: int, act_dim: int, seed: int):
    w = np.random.default_rng(seed).normal(0, 1.0, (obs_dim, act_dim))
    return lambda obs: np.tanh(obs @ w)


def check(task: str, episodes: int = 2, seed: int = 3) -> dict:
    start = time.perf_counter()
    policies = [linear_policy(39, 4, k) for k in range(2)]
    fresh = [evaluate(p, task, seed, episodes) for p in policies]
    evaluator = Evaluator(task, seed, episodes)
    same = True
    for k in (0, 1, 0):
        r = evaluator(policies[k])
        same &= r.returns == fresh[k].returns and r.successes == fresh[k].successes
    evaluator.close()
    return {"task": task, "identical": bool(same), "guard_rebuilds": evaluator.rebuilds,
            "seconds": time.perf_counter() - start}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/results/eval_rewind/check.json")
    args = ap.parse_args()
    rows = []
    for task in list_metaworld_tasks():
        rows.append(check(task))
        r = rows[-1]
        print(f"{task:32s} identical {r['identical']}  rebuilds {r['guard_rebuilds']}  {r['seconds']:.1f}s", flush=True)
    summary = {"tasks": len(rows), "identical": sum(r["identical"] for r in rows),
               "without_rebuild": sum(r["guard_rebuilds"] == 0 for r in rows), "rows": rows,
               "command": "python benchmarks/check_eval_rewind.py --out " + args.out}
    with open(args.out, "w") as f:
        json.dump(summary, f, indent=1)
    print(f"{summary['identical']} of {summary['tasks']} tasks identical, "
          f"{summary['without_rebuild']} without a guard rebuild")


if __name__ == "__main__":
    main()
