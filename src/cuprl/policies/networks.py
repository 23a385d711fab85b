"""The networks: a tanh-Gaussian actor and an ensemble of Q heads evaluated in one batched matmul.

Distributions are described everywhere in cuprl by their pre-tanh Gaussian (mean, log_std); the
action is tanh(u), u ~ N(mean, std). Sources, the target policy and CUP's KL all use that form.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
from torch import nn

LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(in_dim, h), nn.ReLU()]
        in_dim = h
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


def tanh_gaussian_log_prob(u: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """log pi(tanh(u)) for u ~ N(mean, exp(log_std)^2), summed over the last (action) dimension.

    The change-of-variables term log(1 - tanh(u)^2) is computed stably as
    2 * (log 2 - u - softplus(-2u)).
    """
    gauss = -0.5 * ((u - mean) / log_std.exp()).pow(2) - log_std - LOG_SQRT_2PI
    return (gauss - tanh_log_det(u)).sum(-1)


def tanh_log_det(u: torch.Tensor) -> torch.Tensor:
    """log |d tanh(u) / du| = log(1 - tanh(u)^2) per element, computed stably as 2 (log 2 - u - softplus(-2u))."""
    return 2.0 * (math.log(2.0) - u - nn.functional.softplus(-2.0 * u))


def sample_tanh_gaussian(
    mean: torch.Tensor, log_std: torch.Tensor, generator: torch.Generator | None = None,
    noise: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Reparameterised sample a = tanh(mean + std * eps) and its log-probability; eps = `noise` when given
    (stacked runs draw each run's noise from its own generator), else drawn from `generator`."""
    eps = noise if noise is not None else torch.randn(mean.shape, generator=generator, device=mean.device,
                                                      dtype=mean.dtype)
    u = mean + log_std.exp() * eps
    return torch.tanh(u), tanh_gaussian_log_prob(u, mean, log_std)


class TanhGaussianActor(nn.Module):
    """pi(a|s) = tanh(N(mean(s), std(s))); log_std clamped to [log_std_min, log_std_max]."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: tuple[int, ...] = (256, 256),
        log_std_min: float = -20.0,
        log_std_max: float = 2.0,
    ):
        super().__init__()
        self.obs_dim, self.act_dim, self.hidden = obs_dim, act_dim, tuple(hidden)
        self.log_std_min, self.log_std_max = log_std_min, log_std_max
        self.net = mlp(obs_dim, self.hidden, 2 * act_dim)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pre-tanh mean and log-std, each (..., act_dim)."""
        mean, log_std = self.net(obs).chunk(2, dim=-1)
        return mean, log_std.clamp(self.log_std_min, self.log_std_max)

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None):
        """(action, log_prob, mean, log_std) with a reparameterised action in (-1, 1)."""
        mean, log_std = self(obs)
        action, log_prob = sample_tanh_gaussian(mean, log_std, generator)
        return action, log_prob, mean, log_std

    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool, generator: torch.Generator | None = None) -> torch.Tensor:
        mean, log_std = self(obs)
        if deterministic:
            return torch.tanh(mean)
        return sample_tanh_gaussian(mean, log_std, generator)[0]


class EnsembleLinear(nn.Module):
    """E independent linear layers applied to E batches at once: (E, B, in) -> (E, B, out)."""

    def __init__(self, ensemble: int, in_dim: int, out_dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(ensemble, in_dim, out_dim))
        self.bias = nn.Parameter(torch.empty(ensemble, 1, out_dim))
        bound = 1.0 / math.sqrt(in_dim)  # nn.Linear's default init, per member
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class QEnsemble(nn.Module):
    """`num_heads` Q(s, a) networks (SAC's twin critics) run as one stacked network."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...] = (256, 256), num_heads: int = 2):
        super().__init__()
        self.num_heads = num_heads
        dims = (obs_dim + act_dim, *hidden)
        layers: list[nn.Module] = []
        for d_in, d_out in zip(dims[:-1], dims[1:], strict=True):
            layers += [EnsembleLinear(num_heads, d_in, d_out), nn.ReLU()]
        layers.append(EnsembleLinear(num_heads, dims[-1], 1))
        self.net = nn.Sequential(*layers)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q values of every head, shape (num_heads, *batch) for obs (*batch, obs_dim)."""
        x = torch.cat([obs, action], dim=-1)
        batch_shape = x.shape[:-1]
        x = x.reshape(1, -1, x.shape[-1]).expand(self.num_heads, -1, -1)
        return self.net(x).reshape(self.num_heads, *batch_shape)

    @torch.no_grad()
    def evaluate(self, obs: torch.Tensor, action: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """`forward` without autograd, for large forward-only passes (CUP's candidate scoring).

        Computes in `dtype` with weights cast once per call and ReLUs in place: bf16 runs the matmuls
        on AMX units where the CPU has them (~7x fp32 here) with none of autocast's per-op casts.
        fp32 gives exactly `forward`'s values. Returns float32 (num_heads, *batch).
        """
        x = torch.cat([obs, action], dim=-1).to(dtype)
        batch_shape = x.shape[:-1]
        x = x.reshape(1, -1, x.shape[-1]).expand(self.num_heads, -1, -1)
        for layer in self.net:
            if isinstance(layer, EnsembleLinear):
                x = torch.baddbmm(layer.bias.to(dtype), x, layer.weight.to(dtype))
            else:
                x = x.relu_()
        return x.float().reshape(self.num_heads, *batch_shape)


def actor_policy(actor: nn.Module, device: str | torch.device = "cpu") -> Callable[[np.ndarray], np.ndarray]:
    """Deterministic action tanh(mean) of a TanhGaussianActor, numpy in and out."""

    @torch.no_grad()
    def act(obs: np.ndarray) -> np.ndarray:
        return actor.act(torch.as_tensor(obs, dtype=torch.float32, device=device), deterministic=True).cpu().numpy()

    return act
