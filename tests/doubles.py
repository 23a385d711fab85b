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
