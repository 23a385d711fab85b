"""The one interface every source policy implements, and adapters for the common kinds.

A source maps a batch of observations to the pre-tanh Gaussian (mean, log_std) of its action
distribution over actions in [-1, 1]^A (actions rescaled from the env's Box bounds). CUP samples
from it, scores it with the critic and measures KL(target || source) against it.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np
import torch

from cuprl.errors import CuprlError
from cuprl.policies.networks import TanhGaussianActor


class SourcePolicy(ABC):
    """A fixed policy from an earlier task. Subclass and implement `distribution`."""

    name: str
    observation_dim: int
    action_dim: int

    @abstractmethod
    def distribution(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pre-tanh (mean, log_std), each (B, action_dim), for float32 observations (B, observation_dim)."""

    def check_compatible(self, observation_dim: int, action_dim: int) -> None:
        """One-line error when this source cannot act in the target env."""
        if self.observation_dim != observation_dim:
            raise CuprlError(
                f"source {self.name!r}: observation dim {self.observation_dim} does not match the "
                f"target env's {observation_dim}"
            )
        if self.action_dim != action_dim:
            raise CuprlError(
                f"source {self.name!r}: action dim {self.action_dim} does not match the target env's {action_dim}"
            )


def source_output_problem(source: SourcePolicy, obs: torch.Tensor, check_finite: bool = True) -> str | None:
    """What is wrong with `source.distribution(obs)`, in words, or None: it must return two tensors of
    shape (B, action_dim), and (with `check_finite`) finite ones. Never raises for the source's sake."""
    try:
        out = source.distribution(obs)
    except Exception as e:  # a user's source may raise anything; the caller words the error
        return f"raised {type(e).__name__}: {e}"
    if not (isinstance(out, (tuple, list)) and len(out) == 2 and all(isinstance(t, torch.Tensor) for t in out)):
        return f"returned {type(out).__name__}, not a pair of tensors (mean, log_std)"
    want = (obs.shape[0], source.action_dim)
    for label, t in zip(("mean", "log_std"), out, strict=True):
        if tuple(t.shape) != want:
            return f"returned a {label} of shape {tuple(t.shape)} for {want[0]} observations, expected {want}"
    if check_finite:
        bad = ~(torch.isfinite(out[0]) & torch.isfinite(out[1])).all(dim=1)
        if bool(bad.any()):
            return f"returned non-finite (mean, log_std) on {int(bad.sum())} of {want[0]} states"
    return None


def check_source_outputs(source: SourcePolicy, observation_dim: int, device: str | torch.device = "cpu") -> None:
    """One-line CuprlError if `source` does not map a batch of observations to two (B, action_dim)
    tensors. Probed on zero observations (shapes only: a controller may be undefined at the origin),
    with every RNG left as it was, so checking a source does not change the run."""
    np_state = np.random.get_state()
    with torch.random.fork_rng(devices=[]):
        problem = source_output_problem(source, torch.zeros(2, observation_dim, device=device), check_finite=False)
    np.random.set_state(np_state)
    if problem:
        raise CuprlError(f"source {source.name!r}: distribution(obs) {problem} "
                         f"(a source maps (B, observation_dim) observations to pre-tanh (mean, log_std), "
                         f"each (B, action_dim))")


class MeanLimitedSource(SourcePolicy):
    """A source whose pre-tanh means are clamped to +-`mean_limit` (not in the paper; docs/design.md).

    cuprl's behaviour clones output pre-tanh means past where their actions saturate (largest |mean| on their
    own task's states 5.1-344.7, benchmarks/results/zoo_sac.md; not measured for SAC-trained sources). Past +-3
    the action moves by < 0.5% (tanh(3) = 0.995), but log pi (CUP's Eq. 7 score) and any KL toward the source
    (CUP, PTF) grow without bound. Every learner that reuses sources gets the same limited sources from
    `make_learner`, so no method is handicapped by the raw means.
    """

    def __init__(self, source: SourcePolicy, mean_limit: float):
        self.source, self.mean_limit = source, float(mean_limit)
        self.name, self.observation_dim, self.action_dim = source.name, source.observation_dim, source.action_dim

    def distribution(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.source.distribution(obs)
        return mean.clamp(-self.mean_limit, self.mean_limit), log_std


def limit_source_means(sources: list[SourcePolicy], mean_limit: float | None) -> list[SourcePolicy]:
    """`sources` with their pre-tanh means clamped to +-mean_limit (None: unchanged)."""
    if mean_limit is None:
        return list(sources)
    return [s if isinstance(s, MeanLimitedSource) and s.mean_limit == mean_limit else MeanLimitedSource(s, mean_limit)
            for s in sources]


class ActorSource(SourcePolicy):
    """A cuprl tanh-Gaussian actor (an exported policy, a run directory's policy, or a zoo entry)."""

    def __init__(self, actor: TanhGaussianActor, name: str):
        self.actor = actor.eval()
        for p in self.actor.parameters():
            p.requires_grad_(False)
        self.name, self.observation_dim, self.action_dim = name, actor.obs_dim, actor.act_dim

    @torch.no_grad()
    def distribution(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        device = next(self.actor.parameters()).device
        mean, log_std = self.actor(obs.to(device, torch.float32))
        return mean.to(obs.device), log_std.to(obs.device)


class RandomSource(ActorSource):
    """The paper's "random source policy": an untrained tanh-Gaussian MLP with randomly drawn weights.

    The paper does not define it further; we take a freshly initialised network (PyTorch's default
    init, seeded), so its actions depend on the state but carry no knowledge of any task, with the
    initial log-std the network outputs (about 0, i.e. a wide distribution).
    """

    def __init__(self, observation_dim: int, action_dim: int, seed: int = 0, hidden: tuple[int, ...] = (256, 256)):
        gen_state = torch.random.get_rng_state()
        torch.manual_seed(seed)
        try:
            actor = TanhGaussianActor(observation_dim, action_dim, hidden)
        finally:
            torch.random.set_rng_state(gen_state)  # building a source must not shift the run's RNG
        super().__init__(actor, name=f"random{seed}")


class SB3Source(SourcePolicy):
    """A Stable-Baselines3 SAC model (already loaded by the caller) as a source.

    SB3's SAC actor is itself a tanh-squashed Gaussian, so its pre-tanh (mean, log_std) are exact.
    cuprl never loads SB3 `.zip` files itself: they contain pickled objects.
    """

    def __init__(self, model, name: str = "sb3"):
        self.model, self.name = model, name
        self.observation_dim = int(model.observation_space.shape[0])
        self.action_dim = int(model.action_space.shape[0])

    @torch.no_grad()
    def distribution(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std, _ = self.model.policy.actor.get_action_dist_params(obs.to(self.model.device))
        return mean.to(obs.device, torch.float32), log_std.to(obs.device, torch.float32)
