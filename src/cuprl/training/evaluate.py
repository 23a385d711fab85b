"""Evaluation: deterministic (mean) actions, E episodes, success = info["success"] at any step.

Evaluation envs are built fresh with seeds derived from the run seed, so every evaluation of a run
sees the same E goal layouts (lower variance between points of a curve), and evaluating never
touches the training RNG streams (a resumed run evaluates exactly as an uninterrupted one).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cuprl.envs.pool import EnvPool, derive_seed
from cuprl.policies.networks import actor_policy  # noqa: F401  (re-exported: cuprl eval, the demo)

EVAL_TAG = 2
MAX_PARALLEL_EVAL_ENVS = 10


@dataclass
class EvalResult:
    success_rate: float
    mean_return: float
    returns: list[float]
    successes: list[float]


def evaluate(
    policy: Callable[[np.ndarray], np.ndarray],
    task: str,
    seed: int,
    episodes: int,
    *,
    fixed_goals: bool = False,
) -> EvalResult:
    """Run `episodes` episodes of `policy` (batched over up to 10 env copies)."""
    n_envs = max(1, min(episodes, MAX_PARALLEL_EVAL_ENVS))
    pool = EnvPool(task, [derive_seed(seed, EVAL_TAG, i) for i in range(n_envs)], fixed_goals=fixed_goals)
    returns: list[float] = []
    successes: list[float] = []
    obs = pool.reset()
    observe_done = getattr(policy, "observe_done", None)  # a policy with per-episode state (HAAR's hierarchy)
    try:
        while len(returns) < episodes:
            _, _, terminated, truncated, obs, finished = pool.step(policy(obs))
            if observe_done is not None:
                observe_done(np.logical_or(terminated, truncated))
            for ep in finished[: episodes - len(returns)]:
                returns.append(float(ep.ret))
                successes.append(float(ep.success))
    finally:
        pool.close()
    return EvalResult(
        success_rate=float(np.mean(successes)) if not np.isnan(successes).all() else float("nan"),
        mean_return=float(np.mean(returns)),
        returns=returns,
        successes=successes,
    )
