"""The networks of R independent runs stacked along a leading run axis: one batched matmul per layer.

A SAC update at 2x256 and batch 256 is mostly per-operation overhead (dispatch, autograd, optimiser),
not arithmetic (benchmarks/results/profile_update.md). Stacking the parameters of R runs that differ
only in their seed turns R small matrix products into one `baddbmm` and pays the overhead once.

Every parameter has the run axis first: `weight` (R, [heads,] in, out), `bias` (R, [heads,] 1, out). A
run's slice of every tensor is its whole state, so a run directory written by a group holds exactly what
the same seed trained alone would hold (`cuprl.learners.grouped`). Each run initialises its own slice from
its own generator, so run i of a group starts from the same weights as that seed alone.

Shapes: obs (R, B, D) -> mean, log_std (R, B, A); Q (R, heads, *batch). The plain single-run modules
(`TanhGaussianActor`, `QEnsemble`) remain the exported policy format (`run_actor`).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from cuprl.policies.networks import TanhGaussianActor, sample_tanh_gaussian

CHUNK_BYTES = 8 << 20
"""the widest hidden activation `StackedQ.evaluate` computes at once (runs are chunked to stay within it)"""


class StackedLinear(nn.Module):
    """`members` = (R,) or (R, heads) independent linear layers: (prod(members), B, in) -> (.., B, out)."""

    def __init__(self, members: tuple[int, ...], in_dim: int, out_dim: int, generators: list[torch.Generator]):
        super().__init__()
        self.members = tuple(members)
        self.weight = nn.Parameter(torch.empty(*self.members, in_dim, out_dim))
        self.bias = nn.Parameter(torch.empty(*self.members, 1, out_dim))
        bound = 1.0 / math.sqrt(in_dim)  # nn.Linear's default init
        with torch.no_grad():
            for run, gen in enumerate(generators):  # each run from its own generator: a group's run i = seed i alone
                self.weight[run].uniform_(-bound, bound, generator=gen)
                self.bias[run].uniform_(-bound, bound, generator=gen)

    def flat(self, dtype: torch.dtype | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        w, b = self.weight.flatten(0, len(self.members) - 1), self.bias.flatten(0, len(self.members) - 1)
        return (w, b) if dtype is None else (w.to(dtype), b.to(dtype))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w, b = self.flat()
        return torch.baddbmm(b, x, w)


def _stack(members: tuple[int, ...], dims: tuple[int, ...], generators: list[torch.Generator]) -> nn.ModuleList:
    return nn.ModuleList(StackedLinear(members, a, b, generators) for a, b in zip(dims[:-1], dims[1:], strict=True))


def _run_forward(layers: nn.ModuleList, x: torch.Tensor) -> torch.Tensor:
    for i, layer in enumerate(layers):
        x = layer(x)
        if i < len(layers) - 1:
            x = torch.relu(x)
    return x


def stacked_randn(shape: tuple[int, ...], generators: list[torch.Generator], device: torch.device) -> torch.Tensor:
    """Standard normal noise (R, *shape), run r's slice drawn from generators[r] (a run's own stream)."""
    return torch.stack([torch.randn(shape, generator=g, device=device) for g in generators])


class StackedActor(nn.Module):
    """R tanh-Gaussian actors (`TanhGaussianActor`'s architecture), obs (R, B, D) -> (R, B, A) twice."""

    def __init__(self, runs: int, obs_dim: int, act_dim: int, hidden: tuple[int, ...],
                 log_std_min: float, log_std_max: float, generators: list[torch.Generator]):
        super().__init__()
        self.runs, self.obs_dim, self.act_dim, self.hidden = runs, obs_dim, act_dim, tuple(hidden)
        self.log_std_min, self.log_std_max = log_std_min, log_std_max
        self.layers = _stack((runs,), (obs_dim, *self.hidden, 2 * act_dim), generators)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = _run_forward(self.layers, obs).chunk(2, dim=-1)
        return mean, log_std.clamp(self.log_std_min, self.log_std_max)

    def sample(self, obs: torch.Tensor, generators: list[torch.Generator]):
        """(action, log_prob, mean, log_std), reparameterised; run r's noise from generators[r]."""
        mean, log_std = self(obs)
        eps = stacked_randn(tuple(mean.shape[1:]), generators, mean.device)
        action, log_prob = sample_tanh_gaussian(mean, log_std, noise=eps)
        return action, log_prob, mean, log_std

    @torch.no_grad()
    def run_actor(self, run: int) -> TanhGaussianActor:
        """Run `run`'s actor as a plain `TanhGaussianActor` (a copy: the exported and evaluated policy)."""
        with torch.random.fork_rng(devices=[]):  # its throw-away init must not draw from the global generator:
            # the stacked path never uses it, so a run's saved RNG state is the same alone and in a group
            actor = TanhGaussianActor(self.obs_dim, self.act_dim, self.hidden, self.log_std_min, self.log_std_max)
        linears = [m for m in actor.net if isinstance(m, nn.Linear)]
        for linear, layer in zip(linears, self.layers, strict=True):
            linear.weight.copy_(layer.weight[run].T)
            linear.bias.copy_(layer.bias[run, 0])
        return actor.to(self.layers[0].weight.device)


class StackedQ(nn.Module):
    """R runs x `heads` Q(s, a) networks (SAC's twin critics per run) as one stacked network."""

    def __init__(self, runs: int, obs_dim: int, act_dim: int, hidden: tuple[int, ...],
                 generators: list[torch.Generator], heads: int = 2):
        super().__init__()
        self.runs, self.heads = runs, heads
        self.layers = _stack((runs, heads), (obs_dim + act_dim, *hidden, 1), generators)

    def _inputs(self, obs: torch.Tensor, action: torch.Tensor, dtype: torch.dtype | None = None):
        x = torch.cat([obs, action], dim=-1)
        batch_shape = x.shape[1:-1]
        x = x.reshape(self.runs, 1, -1, x.shape[-1]).expand(-1, self.heads, -1, -1)
        x = x.reshape(self.runs * self.heads, -1, x.shape[-1])
        return (x if dtype is None else x.to(dtype)), batch_shape

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q values (R, heads, *batch) for obs (R, *batch, obs_dim)."""
        x, batch_shape = self._inputs(obs, action)
        return _run_forward(self.layers, x).reshape(self.runs, self.heads, *batch_shape)

    @torch.no_grad()
    def evaluate(self, obs: torch.Tensor, action: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """`forward` without autograd in `dtype` (CUP's forward-only scoring pass; `QEnsemble.evaluate`'s
        rules: weights cast once per call, ReLUs in place, float32 out). fp32 gives `forward`'s values.

        The runs go through in chunks whose widest activation stays within `CHUNK_BYTES`: at Meta-World's
        scoring shape a run's hidden activations are 6 MiB, and six runs at once (38 MiB) spill out of a
        32 MiB L3, which made the pass memory-bound (22 instead of 78 GFLOP/s for its first layer on an AMD
        EPYC, benchmarks/results/roofline/). Each run's slice is computed by the same kernel either way, so
        chunking changes no bit (as a group's run equals the seed alone)."""
        x, batch_shape = self._inputs(obs, action, dtype)
        weights = [layer.flat(dtype) for layer in self.layers]
        widest = x.shape[1] * max(w.shape[-1] for w, _ in weights) * x.element_size() * self.heads
        per_chunk = self.heads * max(1, min(self.runs, CHUNK_BYTES // max(1, widest)))
        outs = []
        for start in range(0, x.shape[0], per_chunk):
            h = x[start:start + per_chunk]
            for i, (w, b) in enumerate(weights):
                h = torch.baddbmm(b[start:start + per_chunk], h, w[start:start + per_chunk])
                if i < len(weights) - 1:
                    h = h.relu_()
            outs.append(h)
        out = outs[0] if len(outs) == 1 else torch.cat(outs)
        return out.float().reshape(self.runs, self.heads, *batch_shape)
