"""N environment copies stepped together, each with its own seed, resettable exactly from a checkpoint.

Why not gymnasium's vector envs: `make_vec` gives every Meta-World copy the same seed, its autoreset
hides the final observation behind an extra step, and on 2 cores a subprocess pool buys nothing.

Exact resume: MuJoCo is deterministic, so an episode in progress is stored as the env's random
generator state at the reset that began it plus the actions taken since. Restoring replays them.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from cuprl.envs.factory import EnvSpec, is_metaworld_task, make_env


def derive_seed(seed: int, *tags: int) -> int:
    """A 32-bit seed for (seed, *tags), independent across tags (numpy SeedSequence)."""
    return int(np.random.SeedSequence([seed, *tags]).generate_state(1)[0])


@dataclass
class EpisodeStats:
    ret: float
    length: int
    success: float  # 1.0 if info["success"] was true at any step, nan if the env reports no success


def _success_of(info: dict) -> float:
    for key in ("success", "is_success"):
        if key in info:
            return float(info[key])
    return float("nan")


def _merge_success(so_far: float, now: float) -> float:
    """Success-ever over an episode; stays nan for envs that never report success."""
    if np.isnan(now):
        return so_far
    return now if np.isnan(so_far) else max(so_far, now)


class EnvPool:
    """Steps `len(seeds)` copies of `task`; actions are in [-1, 1] and rescaled to the Box bounds."""

    def __init__(self, task: str, seeds: list[int], *, fixed_goals: bool = False, render_mode: str | None = None):
        self.task, self.seeds, self.fixed_goals = task, list(seeds), fixed_goals
        self.envs = [make_env(task, s, fixed_goals=fixed_goals, render_mode=render_mode) for s in self.seeds]
        self.spec = EnvSpec.of(task, self.envs[0])
        self._low = np.asarray(self.spec.action_low, dtype=np.float64)
        self._high = np.asarray(self.spec.action_high, dtype=np.float64)
        n = len(self.envs)
        self._ep_return = np.zeros(n)
        self._ep_length = np.zeros(n, dtype=np.int64)
        self._ep_success = np.full(n, np.nan)
        self._ep_rng_state: list[dict | None] = [None] * n  # None: episode began with the seeding reset
        self._ep_actions: list[list[np.ndarray]] = [[] for _ in range(n)]
        self._obs: np.ndarray | None = None
        self._built_rng_state = [env.unwrapped.np_random.bit_generator.state for env in self.envs]

    def __len__(self) -> int:
        return len(self.envs)

    @property
    def num_envs(self) -> int:
        return len(self.envs)

    def _reset_one(self, i: int, first: bool) -> np.ndarray:
        env = self.envs[i]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if first:
                # Meta-World ignores reset(seed=...): its constructor seed already fixed env.np_random.
                seed = None if is_metaworld_task(self.task) and not self.fixed_goals else self.seeds[i]
                self._ep_rng_state[i] = None
                obs, _ = env.reset(seed=seed)
            else:
                self._ep_rng_state[i] = env.unwrapped.np_random.bit_generator.state
                obs, _ = env.reset()
        self._ep_return[i], self._ep_length[i], self._ep_success[i] = 0.0, 0, float("nan")
        self._ep_actions[i] = []
        return np.asarray(obs, dtype=np.float32).ravel()

    def reset(self) -> np.ndarray:
        self._obs = np.stack([self._reset_one(i, first=True) for i in range(len(self.envs))])
        return self._obs.copy()

    def rewind(self) -> np.ndarray:
        """Reset as a freshly built pool with these seeds would: each copy's random generator goes
        back to its state after construction (Meta-World draws every layout from it; Gymnasium envs
        are reseeded by the first reset anyway). Returns the first observations."""
        for env, state in zip(self.envs, self._built_rng_state, strict=True):
            env.unwrapped.np_random.bit_generator.state = state
        return self.reset()

    def to_env_action(self, actions: np.ndarray) -> np.ndarray:
        return self._low + (np.clip(actions, -1.0, 1.0) + 1.0) * 0.5 * (self._high - self._low)

    def step(self, actions: np.ndarray):
        """Step every copy. Returns (next_obs, rewards, terminated, truncated, obs, finished).

        `next_obs` is the true successor of each transition (the final observation when an episode
        ended); `obs` is what the policy sees next (a fresh reset where an episode ended);
        `finished` lists EpisodeStats of the episodes that ended at this step.
        """
        n = len(self.envs)
        next_obs = np.empty_like(self._obs)
        rewards = np.empty(n, dtype=np.float32)
        terminated = np.zeros(n, dtype=bool)
        truncated = np.zeros(n, dtype=bool)
        obs = np.empty_like(self._obs)
        finished: list[EpisodeStats] = []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for i, env in enumerate(self.envs):
                action = np.asarray(actions[i], dtype=np.float64)
                o, r, term, trunc, info = env.step(self.to_env_action(action).astype(np.float32))
                self._ep_actions[i].append(action.astype(np.float32))
                next_obs[i] = np.asarray(o, dtype=np.float32).ravel()
                rewards[i], terminated[i], truncated[i] = r, term, trunc
                self._ep_return[i] += float(r)
                self._ep_length[i] += 1
                self._ep_success[i] = _merge_success(self._ep_success[i], _success_of(info))
                if term or trunc:
                    finished.append(EpisodeStats(self._ep_return[i], int(self._ep_length[i]), self._ep_success[i]))
                    obs[i] = self._reset_one(i, first=False)
                else:
                    obs[i] = next_obs[i]
        self._obs = obs
        return next_obs, rewards, terminated, truncated, obs.copy(), finished

    # ----- exact save/restore ---------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "seeds": self.seeds,
            "episode_rng_state": self._ep_rng_state,
            "episode_actions": [np.asarray(a, dtype=np.float32).tolist() for a in self._ep_actions],
        }

    def load_state_dict(self, state: dict) -> np.ndarray:
        """Rebuild each copy's episode in progress by replaying its actions; returns the current obs."""
        if list(state["seeds"]) != self.seeds:
            raise ValueError(f"env seeds differ from the checkpoint's: {self.seeds} vs {state['seeds']}")
        self.reset()
        for i, env in enumerate(self.envs):
            rng_state = state["episode_rng_state"][i]
            if rng_state is not None:
                env.unwrapped.np_random.bit_generator.state = rng_state
                self._obs[i] = self._reset_one(i, first=False)
                self._ep_rng_state[i] = rng_state
            for action in state["episode_actions"][i]:
                self._replay_step(i, np.asarray(action, dtype=np.float32))
        return self._obs.copy()

    def _replay_step(self, i: int, action: np.ndarray) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            o, r, _, _, info = self.envs[i].step(self.to_env_action(action.astype(np.float64)).astype(np.float32))
        self._ep_actions[i].append(action)
        self._obs[i] = np.asarray(o, dtype=np.float32).ravel()
        self._ep_return[i] += float(r)
        self._ep_length[i] += 1
        self._ep_success[i] = _merge_success(self._ep_success[i], _success_of(info))

    def render(self, i: int = 0):
        return self.envs[i].render()

    def close(self) -> None:
        for env in self.envs:
            env.close()
