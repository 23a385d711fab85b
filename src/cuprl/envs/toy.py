"""PointGoal: a tiny 2-D navigation task, fast enough for learning tests (thousands of steps/s).

A point starts near the origin and must reach a goal drawn on a ring of radius 0.6-0.9 at every
episode; obs = (position, goal), action = velocity in [-1, 1]^2 (step 0.1), 50 steps an episode.
`cuprl/PointGoal-v0` has a dense reward (-distance). `cuprl/PointGoalSparse-v0` pays
10 * max(0, 1 - distance / reward_radius) (Meta-World's 0-10 scale), nothing farther than
`reward_radius` (0.25) from the goal, so undirected exploration finds reward only now and then:
a policy that "goes to the goal" is a useful CUP source there (`cuprl.sources.toy.GoToGoalSource`), a
random one is not. Both ids are registered by cuprl.envs.factory (by name, so that importing the factory does not
import this module).
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

GOAL_RADIUS = 0.1
STEP = 0.1


class PointGoalEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, sparse: bool = False, reward_radius: float = 0.25, render_mode: str | None = None):
        self.sparse, self.reward_radius = sparse, reward_radius
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.pos = np.zeros(2)
        self.goal = np.zeros(2)

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.pos, self.goal]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        angle = self.np_random.uniform(0, 2 * math.pi)
        radius = self.np_random.uniform(0.6, 0.9)
        self.goal = radius * np.array([math.cos(angle), math.sin(angle)])
        self.pos = self.np_random.uniform(-0.05, 0.05, 2)
        return self._obs(), {}

    def step(self, action):
        self.pos = np.clip(self.pos + STEP * np.clip(np.asarray(action, dtype=np.float64), -1, 1), -1.0, 1.0)
        dist = float(np.linalg.norm(self.pos - self.goal))
        success = dist < GOAL_RADIUS
        reward = 10.0 * max(0.0, 1.0 - dist / self.reward_radius) if self.sparse else -dist
        return self._obs(), reward, False, False, {"success": float(success)}
