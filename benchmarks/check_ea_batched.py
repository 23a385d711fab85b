"""Batched expected advantage (`cuprl.analysis.expected_advantage.ea_along_episode`) vs a state-by-state loop.

    python benchmarks/check_ea_batched.py RUN_DIR [--out benchmarks/results/ea_batched]

The loop is the earlier implementation: score each state of the episode as it is played (one
`candidate_scores` call per state, global torch RNG). The batched version plays the episode first and
scores the states 64 at a time with its own seeded generator. Both play the same episode, so the
rewards must agree exactly and the EAs within Monte-Carlo noise; CPU seconds of each, alternating.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from cuprl.analysis.expected_advantage import ea_along_episode, load_cup_learner
from cuprl.envs.factory import make_env
from cuprl.envs.pool import derive_seed
from cuprl.learners.cup import candidate_scores
from cuprl.training.evaluate import EVAL_TAG


@torch.no_grad()
def ea_state_by_state(run_dir: Path, num_samples: int = 32) -> list[dict[str, float]]:
    learner, saved = load_cup_learner(run_dir)
    cfg = saved["config"]
    env = make_env(cfg["task"], derive_seed(cfg["seed"], EVAL_TAG, 0), fixed_goals=cfg.get("fixed_goals", False))
    obs, _ = env.reset()
    rows = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for t in range(10_000):
            o = torch.as_tensor(np.asarray(obs, dtype=np.float32)[None])
            src = learner.source_outputs(o)
            mean, log_std = learner.actor(o)
            means = torch.cat([src["source_mean"], mean[:, None]], 1)
            log_stds = torch.cat([src["source_log_std"], log_std[:, None]], 1)
            s = candidate_scores(learner.critic_target, o, means, log_stds, learner.alpha, num_samples,
                                 learner.cup.critic_reduce, learner.cup.score_log_prob)[0]
            row = {"step": t, "value": float(s[-1])}
            row.update({f"ea/{n}": float(s[i] - s[-1]) for i, n in enumerate(learner.candidate_names[:-1])})
            obs, r, term, trunc, _ = env.step(torch.tanh(mean)[0].numpy())
            row["reward"] = float(r)
            rows.append(row)
            if term or trunc:
                break
    env.close()
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--repeats", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    times: dict[str, list[float]] = {"state_by_state": [], "batched": []}
    for _ in range(args.repeats):  # alternating
        for name, fn in (("state_by_state", ea_state_by_state), ("batched", ea_along_episode)):
            t = time.process_time()
            rows = fn(args.run_dir)
            times[name].append(time.process_time() - t)
            if name == "state_by_state":
                loop_rows = rows
            else:
                batched_rows = rows
    result = {"run_dir": str(args.run_dir), "steps": len(batched_rows), "cpu_s": times,
              "rewards_identical": [r["reward"] for r in loop_rows] == [r["reward"] for r in batched_rows]}
    for key in (k for k in batched_rows[0] if k == "value" or k.startswith("ea/")):
        a = np.array([r[key] for r in loop_rows])
        b = np.array([r[key] for r in batched_rows])
        result[key] = {"mean_state_by_state": float(a.mean()), "mean_batched": float(b.mean()),
                       "max_abs_diff": float(np.abs(a - b).max()), "std_state_by_state": float(a.std())}
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "result.json").write_text(text + "\n")
        command = "python benchmarks/check_ea_batched.py " + " ".join(argv or sys.argv[1:])
        (args.out / "command.txt").write_text(command + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
