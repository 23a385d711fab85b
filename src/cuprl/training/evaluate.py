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


class Evaluator:
    """One run's evaluation env copies, built once and rewound before every evaluation.

    Why: building 10 MuJoCo envs took about half of each Meta-World evaluation (1.9 s of 3.7 s on
    hammer-v3). A rewound pool starts the same episodes as a fresh one (`EnvPool.rewind`); as a
    guard, the first observations of every evaluation are compared with the first one's, and the
    pool is rebuilt if a task's reset ever depended on its history.
    """

    def __init__(self, task: str, seed: int, episodes: int, *, fixed_goals: bool = False):
        self.task, self.episodes, self.fixed_goals = task, episodes, fixed_goals
        self.seeds = [derive_seed(seed, EVAL_TAG, i) for i in range(max(1, min(episodes, MAX_PARALLEL_EVAL_ENVS)))]
        self.pool: EnvPool | None = None
        self._first_obs: np.ndarray | None = None
        self.rebuilds = 0  # times the guard found a rewind that did not reproduce the first layout

    def _build(self) -> np.ndarray:
        self.pool = EnvPool(self.task, self.seeds, fixed_goals=self.fixed_goals)
        return self.pool.reset()

    def _start(self) -> np.ndarray:
        obs = self._build() if self.pool is None else self.pool.rewind()
        if self._first_obs is None:
            self._first_obs = obs.copy()
        elif not np.array_equal(obs, self._first_obs):
            self.close()
            self.rebuilds += 1
            obs = self._build()
        return obs

    def __call__(self, policy: Callable[[np.ndarray], np.ndarray]) -> EvalResult:
        """Run `episodes` episodes of `policy`, batched over the env copies."""
        obs = self._start()
        assert self.pool is not None
        returns: list[float] = []
        successes: list[float] = []
        observe_done = getattr(policy, "observe_done", None)  # a policy with per-episode state (HAAR's hierarchy)
        while len(returns) < self.episodes:
            _, _, terminated, truncated, obs, finished = self.pool.step(policy(obs))
            if observe_done is not None:
                observe_done(np.logical_or(terminated, truncated))
            for ep in finished[: self.episodes - len(returns)]:
                returns.append(float(ep.ret))
                successes.append(float(ep.success))
        return EvalResult(
            success_rate=float(np.mean(successes)) if not np.isnan(successes).all() else float("nan"),
            mean_return=float(np.mean(returns)),
            returns=returns,
            successes=successes,
        )

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
            self.pool = None


def evaluate(
    policy: Callable[[np.ndarray], np.ndarray],
    task: str,
    seed: int,
    episodes: int,
    *,
    fixed_goals: bool = False,
) -> EvalResult:
    """Run `episodes` episodes of `policy` once (batched over up to 10 env copies built for it)."""
    evaluator = Evaluator(task, seed, episodes, fixed_goals=fixed_goals)
    try:
        return evaluator(policy)
    finally:
        evaluator.close()
