"""Sources for the PointGoal test tasks of cuprl.envs.toy (kept with the other sources: the envs layer
imports nothing from the layers above it)."""

from __future__ import annotations

import math

import torch

from cuprl.envs.toy import STEP
from cuprl.sources.base import SourcePolicy


class GoToGoalSource(SourcePolicy):
    """A scripted PointGoal controller (head straight for the goal) as a Gaussian source.

    The action is kept inside +-0.9: a mean at the tanh saturation would make the squashed density
    extremely peaked, and CUP's score (Q - alpha * log pi) would then all but rule the source out.
    """

    def __init__(self, std: float = 0.3, name: str = "go-to-goal"):
        self.std, self.name = std, name
        self.observation_dim, self.action_dim = 4, 2

    def distribution(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        direction = ((obs[:, 2:] - obs[:, :2]) / STEP).clamp(-0.9, 0.9)
        mean = torch.atanh(direction)
        return mean, torch.full_like(mean, math.log(self.std))
