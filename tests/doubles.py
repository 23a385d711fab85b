"""Test doubles shared by the test modules (not mocks of real parts: stand-in source policies)."""

from __future__ import annotations

import torch

from cuprl.sources.base import SourcePolicy


class ConstSource(SourcePolicy):
    """The same pre-tanh Gaussian (action dim 2) at every state; observation dim 4 like PointGoal."""

    def __init__(self, mean, log_std, name, observation_dim: int = 4):
        self.m, self.ls, self.name = torch.as_tensor(mean), torch.as_tensor(log_std), name
        self.observation_dim, self.action_dim = observation_dim, 2

    def distribution(self, obs):
        return self.m.expand(obs.shape[0], 2).clone(), self.ls.expand(obs.shape[0], 2).clone()
