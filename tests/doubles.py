"""Test doubles shared by the test modules (not mocks of real parts: stand-in source policies, and a small
terminating Gymnasium environment)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from cuprl.sources.base import SourcePolicy


class ConstSource(SourcePolicy):
    """The same pre-tanh Gaussian (action dim 2) at every state; observation dim 4 like PointGoal."""

    def __init__(self, mean, log_std, name, observation_dim: int = 4):
        self.m, self.ls, self.name = torch.as_tensor(mean), torch.as_tensor(log_std), name
        self.observation_dim, self.action_dim = observation_dim, 2

    def distribution(self, obs):
        return self.m.expand(obs.shape[0], 2).clone(), self.ls.expand(obs.shape[0], 2).clone()


class LinearSource(SourcePolicy):
    """A source with trainable weights (requires_grad, no no_grad inside): a learner must never give it
    gradients. Mean = a fixed random linear map of the observation; log-std -1. Action dim 2."""

    def __init__(self, name, observation_dim: int = 4, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        self.net = torch.nn.Linear(observation_dim, 2)
        with torch.no_grad():
            self.net.weight.copy_(torch.randn(2, observation_dim, generator=g) * 0.5)
            self.net.bias.copy_(torch.randn(2, generator=g) * 0.5)
        self.name, self.observation_dim, self.action_dim = name, observation_dim, 2

    def parameters(self):
        return list(self.net.parameters())

    def distribution(self, obs):
        return self.net(obs), torch.full((obs.shape[0], 2), -1.0)


class EdgeWalkEnv(gym.Env):
    """Test double (not a cuprl task): a point on the plane that the action pushes by 0.15 * action a step.
    The episode terminates (a true terminal state, `terminated` True) when the point leaves the square
    |x|, |y| < 0.4, and is truncated by its registration's time limit (12 steps) otherwise; random actions
    reach both ends often. obs = (x, y, steps / 10, reward of the last step), so every observation differs
    from the next. Every instance records what it returned (`returned`: one (obs before the step, action,
    obs returned, reward, terminated) per step), so a test can compare a replay buffer with it."""

    metadata = {"render_modes": []}

    def __init__(self, render_mode: str | None = None):
        self.observation_space = gym.spaces.Box(-10.0, 10.0, (4,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.pos, self.t, self.last_reward = np.zeros(2), 0, 0.0
        self.returned: list[tuple[np.ndarray, np.ndarray, np.ndarray, float, bool]] = []

    def _obs(self) -> np.ndarray:
        return np.array([*self.pos, self.t / 10.0, self.last_reward], dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.pos, self.t, self.last_reward = self.np_random.uniform(-0.1, 0.1, 2), 0, 0.0
        return self._obs(), {}

    def step(self, action):
        before = self._obs()
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self.pos = self.pos + 0.15 * action
        self.t += 1
        terminated = bool(np.abs(self.pos).max() >= 0.4)
        self.last_reward = float(self.pos[0] - 0.5 * self.pos[1] + (1.0 if terminated else 0.0))
        obs = self._obs()
        self.returned.append((before, action.astype(np.float32), obs, self.last_reward, terminated))
        return obs, self.last_reward, terminated, False, {"success": float(terminated)}


EDGE_WALK = "cuprl-test/EdgeWalk-v0"
EDGE_WALK_STEPS = 12
if EDGE_WALK not in gym.registry:
    gym.register(EDGE_WALK, entry_point=EdgeWalkEnv, max_episode_steps=EDGE_WALK_STEPS)
