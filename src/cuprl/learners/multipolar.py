"""MULTIPOLAR (Barekatain, Yonetani, Hamaya, IJCAI-PRICAI 2020) on the SAC learner: the actor's pre-tanh
mean is a learned per-dimension weighting W of the K source actions plus a residual MLP; the rest is SAC.

Equations, the aggregation modes (`MultipolarConfig.aggregation`) and every deviation from the paper
and the authors' code: docs/baselines.md, "MULTIPOLAR". The exported policy needs its sources at act
time (`load_multipolar_policy`).

The learner is `GroupMultipolar`: the runs of several seeds stacked along a leading run axis
(`cuprl.learners.grouped`, driven by `cuprl.training.group.GroupTrainer`; `--seed N` is the group of one). It
evaluates the pure functions below (`aggregate`) and SAC's losses, and exports each run as a plain
`MultipolarActor`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cuprl.config import MultipolarConfig, SACConfig, TrainConfig
from cuprl.envs.pool import derive_seed
from cuprl.errors import CuprlError
from cuprl.learners.grouped import GroupSAC
from cuprl.policies.export import policy_paths, read_card, read_verified_tensors
from cuprl.policies.networks import mlp, sample_tanh_gaussian
from cuprl.policies.stacked import _run_forward, _stack, stacked_randn
from cuprl.sources.base import SourcePolicy, limit_source_means

KIND = "multipolar"
AGGREGATIONS = ("action", "pretanh", "original")
INIT_TAG = 11
"""derive_seed tag of a stacked run's MULTIPOLAR actor initialisation (its trunk; W starts at ones)"""


# ----- the paper's pieces ------------------------------------------------------------------------
def aggregate(
    source_mean: torch.Tensor, weight: torch.Tensor, mode: str = "action", clip: float = 0.999
) -> torch.Tensor:
    """The aggregation part of the pre-tanh mean, before the residual is added.

    source_mean: (B, K, A) pre-tanh means of the K sources (detached here: sources get no gradient);
    weight: W, (K, A). With a_k = tanh(source_mean_k) and F_agg = (1/K) sum_k W_k * a_k:
      action:   atanh(clip(F_agg))               (deterministic action = F_agg at zero residual)
      pretanh:  (1/K) sum_k W_k * source_mean_k  (aggregation of pre-tanh means)
      original: F_agg                            (the authors' code; tanh is applied again on top)
    """
    src = source_mean.detach()
    if mode == "pretanh":
        return (weight * src).mean(dim=-2)
    agg = (weight * torch.tanh(src)).mean(dim=-2)
    if mode == "original":
        return agg
    if mode == "action":
        return torch.atanh(agg.clamp(-clip, clip))
    raise ValueError(f"unknown aggregation {mode!r}; choose one of {', '.join(AGGREGATIONS)}")


@torch.no_grad()
def source_means(sources: list[SourcePolicy], obs: torch.Tensor) -> torch.Tensor:
    """(B, K, A) pre-tanh means of every source at `obs`, computed without autograd."""
    return torch.stack([s.distribution(obs)[0].to(obs.device, torch.float32) for s in sources], dim=1)


@torch.no_grad()
def stacked_source_means(sources: list[SourcePolicy], obs: torch.Tensor) -> torch.Tensor:
    """(R, N, K, A) `source_means` at every run's observations (R, N, D), queried run by run: a matrix
    product's last bits depend on its row count, so a run's stored source actions must not depend on the
    size of its group (as GroupCUP.source_outputs)."""
    return torch.stack([source_means(sources, run_obs) for run_obs in obs])


def check_options(aggregation: str, action_clip: float, num_sources: int) -> None:
    """The one-line errors of a MULTIPOLAR actor that cannot be built (bad options, no sources)."""
    if aggregation not in AGGREGATIONS:
        raise CuprlError(f"--multipolar.aggregation must be one of {', '.join(AGGREGATIONS)}, got {aggregation!r}")
    if not 0.0 < action_clip < 1.0:
        raise CuprlError(f"--multipolar.action-clip must be in (0, 1), got {action_clip}")
    if not num_sources:
        raise CuprlError("MULTIPOLAR needs at least one source policy (--sources)")


class MultipolarActor(nn.Module):
    """pi(a|s) = tanh(N(aggregate(sources(s), W) + residual(s), exp(log_std(s))^2)).

    The sources are held as a plain list (not sub-modules: they are not trained and not saved).
    Methods take the sources' pre-tanh means when the caller already has them (the replay buffer
    stores them) and query the sources otherwise (acting, evaluation).
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        sources: list[SourcePolicy],
        hidden: tuple[int, ...] = (256, 256),
        aggregation: str = "action",
        action_clip: float = 0.999,
        log_std_min: float = -20.0,
        log_std_max: float = 2.0,
    ):
        super().__init__()
        check_options(aggregation, action_clip, len(sources))
        self.obs_dim, self.act_dim, self.hidden = obs_dim, act_dim, tuple(hidden)
        self.log_std_min, self.log_std_max = log_std_min, log_std_max
        self.aggregation, self.action_clip = aggregation, action_clip
        self.sources = list(sources)
        self.W = nn.Parameter(torch.ones(len(self.sources), act_dim))
        self.net = mlp(obs_dim, self.hidden, 2 * act_dim)  # residual F_aux and log-std, one trunk

    @property
    def num_sources(self) -> int:
        return len(self.sources)

    def forward(
        self, obs: torch.Tensor, source_mean: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Pre-tanh mean and log-std, each (B, A). `source_mean` (B, K, A) or None to query the sources."""
        if source_mean is None:
            source_mean = source_means(self.sources, obs)
        residual, log_std = self.net(obs).chunk(2, dim=-1)
        mean = aggregate(source_mean, self.W, self.aggregation, self.action_clip) + residual
        return mean, log_std.clamp(self.log_std_min, self.log_std_max)

    def sample(self, obs: torch.Tensor, source_mean: torch.Tensor | None = None, generator=None):
        """(action, log_prob, mean, log_std) with a reparameterised action in (-1, 1)."""
        mean, log_std = self(obs, source_mean)
        action, log_prob = sample_tanh_gaussian(mean, log_std, generator)
        return action, log_prob, mean, log_std

    @torch.no_grad()
    def act(
        self,
        obs: torch.Tensor,
        deterministic: bool,
        generator: torch.Generator | None = None,
        source_mean: torch.Tensor | None = None,
    ) -> torch.Tensor:
        mean, log_std = self(obs, source_mean)
        if deterministic:
            return torch.tanh(mean)
        return sample_tanh_gaussian(mean, log_std, generator)[0]


# ----- the learner (R seeds stacked: cuprl.learners.grouped) ------------------------------------------------
class StackedMultipolarActor(nn.Module):
    """R `MultipolarActor`s stacked along a leading run axis: W (R, K, A) and the residual / log-std trunk
    as stacked layers. obs (R, B, D) and the sources' pre-tanh means (R, B, K, A) -> mean, log_std (R, B, A).

    The sources are not held here: every caller passes their stored (or freshly queried) means, and
    `run_actor` gets them to build the exported, self-contained `MultipolarActor`."""

    def __init__(self, runs: int, obs_dim: int, act_dim: int, num_sources: int, hidden: tuple[int, ...],
                 aggregation: str, action_clip: float, log_std_min: float, log_std_max: float,
                 generators: list[torch.Generator]):
        super().__init__()
        self.runs, self.obs_dim, self.act_dim, self.hidden = runs, obs_dim, act_dim, tuple(hidden)
        self.aggregation, self.action_clip = aggregation, action_clip
        self.log_std_min, self.log_std_max = log_std_min, log_std_max
        # W first, as in MultipolarActor: the actor optimiser's parameter order (its state's indices) matches
        self.W = nn.Parameter(torch.ones(runs, num_sources, act_dim))
        self.layers = _stack((runs,), (obs_dim, *self.hidden, 2 * act_dim), generators)

    def aggregate(self, source_mean: torch.Tensor) -> torch.Tensor:
        """`aggregate` with each run's own W: (R, 1, K, A) broadcasts over the run's batch (R, B, K, A)."""
        return aggregate(source_mean, self.W.unsqueeze(1), self.aggregation, self.action_clip)

    def forward(self, obs: torch.Tensor, source_mean: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pre-tanh mean = aggregate(sources, W) + residual(s) and the clamped log-std, each (R, B, A)."""
        residual, log_std = _run_forward(self.layers, obs).chunk(2, dim=-1)
        mean = self.aggregate(source_mean) + residual
        return mean, log_std.clamp(self.log_std_min, self.log_std_max)

    def sample(self, obs: torch.Tensor, source_mean: torch.Tensor, generators: list[torch.Generator]):
        """(action, log_prob, mean, log_std), reparameterised; run r's noise from generators[r]."""
        mean, log_std = self(obs, source_mean)
        eps = stacked_randn(tuple(mean.shape[1:]), generators, mean.device)
        action, log_prob = sample_tanh_gaussian(mean, log_std, noise=eps)
        return action, log_prob, mean, log_std

    @torch.no_grad()
    def run_actor(self, run: int, sources: list[SourcePolicy]) -> MultipolarActor:
        """Run `run`'s actor as a plain `MultipolarActor` acting through `sources` (a copy: the exported and
        evaluated policy, loadable with `load_multipolar_policy`)."""
        with torch.random.fork_rng(devices=[]):  # its throw-away trunk init must not draw from the global
            # generator: the stacked path never uses it, so a run's saved RNG state is the same alone and in a group
            actor = MultipolarActor(self.obs_dim, self.act_dim, sources, self.hidden, self.aggregation,
                                    self.action_clip, self.log_std_min, self.log_std_max)
        actor.W.copy_(self.W[run])
        linears = [m for m in actor.net if isinstance(m, nn.Linear)]
        for linear, layer in zip(linears, self.layers, strict=True):
            linear.weight.copy_(layer.weight[run].T)
            linear.bias.copy_(layer.bias[run, 0])
        return actor.to(self.W.device)


class GroupMultipolar(GroupSAC):
    """MULTIPOLAR for stacked runs: SAC's critics, temperature and targets (GroupSAC), with a
    `StackedMultipolarActor`; the sources are shared by every run and queried run by run.

    Run r's trunk is initialised from its own generator (derive_seed(seed, INIT_TAG)); its critics are
    GroupSAC's (derive_seed(seed, grouped.INIT_TAG), after GroupSAC's own actor, which this one replaces);
    every policy sample (acting, critic target, actor loss) draws from run r's noise generator."""

    observes_steps = True  # the sources' means at s' are stored with every transition

    def __init__(self, seeds: list[int], obs_dim: int, act_dim: int, sac_cfg: SACConfig, mp_cfg: MultipolarConfig,
                 sources: list[SourcePolicy], device: str | torch.device = "cpu",
                 source_specs: list[str] | tuple[str, ...] = ()):
        check_options(mp_cfg.aggregation, mp_cfg.action_clip, len(sources))
        super().__init__(seeds, obs_dim, act_dim, sac_cfg, device)
        self.mp, self.sources = mp_cfg, list(sources)
        init = [torch.Generator().manual_seed(derive_seed(s, INIT_TAG)) for s in self.seeds]
        self.actor = StackedMultipolarActor(
            self.runs, obs_dim, act_dim, len(self.sources), sac_cfg.hidden, mp_cfg.aggregation, mp_cfg.action_clip,
            sac_cfg.log_std_min, sac_cfg.log_std_max, init,
        ).to(self.device)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=sac_cfg.actor_lr, foreach=True)  # W and trunk
        # Specs let `cuprl eval` rebuild the sources; they are only known when the sources came from them.
        self.source_specs = list(source_specs) if len(source_specs) == len(self.sources) else None

    # -- collection ------------------------------------------------------------------------------
    def extra_fields(self) -> dict[str, tuple[int, ...]]:
        shape = (len(self.sources), self.act_dim)
        return {"source_mean": shape, "next_source_mean": shape}

    def source_outputs(self, obs: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"source_mean": stacked_source_means(self.sources, obs)}

    def observe_step(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor, new_obs: torch.Tensor,
                     done: torch.Tensor, policy_acted: bool) -> dict[str, torch.Tensor]:
        """The sources' actions at s' too (R, N, K, A): the critic's target samples the policy there."""
        return {"next_source_mean": stacked_source_means(self.sources, next_obs)}

    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool = False,
            source_mean: torch.Tensor | None = None) -> torch.Tensor:
        """(R, N, A) actions at obs (R, N, D); `source_mean` (R, N, K, A) when the caller has it (None: queried)."""
        if source_mean is None:
            source_mean = stacked_source_means(self.sources, obs)
        return self.policy_action(*self.actor(obs, source_mean), deterministic)

    def behaviour_action(self, obs: torch.Tensor, extras: dict[str, torch.Tensor],
                         rngs: list[np.random.Generator]) -> torch.Tensor:
        """The policy's sample, from this step's `source_outputs` (the sources are not queried twice)."""
        return self.act(obs, source_mean=extras["source_mean"])

    def export_actor(self, run: int) -> MultipolarActor:
        """Run `run`'s policy as it is exported: a plain `MultipolarActor` with the learner's sources."""
        return self.actor.run_actor(run, self.sources)

    def policy_card(self) -> dict:
        return {
            "kind": KIND,
            "aggregation": self.mp.aggregation,
            "action_clip": self.mp.action_clip,
            "source_names": [s.name for s in self.sources],
            "source_specs": self.source_specs,
            "source_mean_limit": getattr(self.sources[0], "mean_limit", None),
            "note": "acts through its source policies: load with cuprl.learners.multipolar.load_multipolar_policy",
        }

    # -- inside `update` ---------------------------------------------------------------------------
    def sample_policy(self, batch: dict[str, torch.Tensor], key: str):
        """SAC's policy sample with the batch's stored source actions (at s' for the critic's target)."""
        sources = batch["next_source_mean" if key == "next_obs" else "source_mean"]
        return self.actor.sample(batch[key], sources, self.generators)

    @torch.no_grad()
    def actor_info(self, batch, mean, log_std) -> dict[str, torch.Tensor]:
        """Per run (R,): W per source (mean over action dims) and |pre-step mean - aggregate with the updated W|
        (means over each run's own batch only)."""
        base = self.actor.aggregate(batch["source_mean"])
        w = self.actor.W.detach().mean(dim=2)  # (R, K)
        info = {"multipolar/residual_abs": (mean - base).abs().mean(dim=(1, 2))}
        info.update({f"multipolar/w/{s.name}": w[:, i] for i, s in enumerate(self.sources)})
        return info


def build(cfg: TrainConfig, seeds: list[int], obs_dim: int, act_dim: int,
                  sources: list[SourcePolicy]) -> GroupMultipolar:
    """The registry's stacked factory (cuprl.registry, `build`'s stacked twin)."""
    return GroupMultipolar(seeds, obs_dim, act_dim, cfg.sac, cfg.multipolar, sources, cfg.device,
                           source_specs=cfg.source_specs())


# ----- loading an exported MULTIPOLAR policy ----------------------------------------------------
def load_multipolar_policy(
    path: str | Path, sources: list[SourcePolicy] | None = None, device: str | torch.device = "cpu"
) -> tuple[MultipolarActor, dict[str, Any]]:
    """Rebuild an exported MULTIPOLAR policy: its weights (hash-checked safetensors) plus its sources.

    `sources=None` rebuilds them from the card's source specs (zoo:, scripted:, random:, paths);
    a run given source objects in Python has none, and must pass the same sources here.
    """
    from cuprl.sources.specs import load_sources

    weights_path, card_path = policy_paths(path)
    card = read_card(card_path)
    if card.get("kind") != KIND:
        raise CuprlError(f"{card_path} is a {card.get('kind')!r} policy, not a MULTIPOLAR one")
    tensors = read_verified_tensors(weights_path, card)
    obs_dim, act_dim = int(card["observation_dim"]), int(card["action_dim"])
    names = list(card.get("source_names") or [])
    if sources is None:
        specs = card.get("source_specs")
        if not specs:
            raise CuprlError(
                f"{card_path}: this MULTIPOLAR policy acts through source policies that were given as Python "
                "objects (the card has no source specs); load it with load_multipolar_policy(path, sources=[...])"
            )
        sources = limit_source_means(load_sources(list(specs), obs_dim, act_dim, str(device)),
                                     card.get("source_mean_limit"))
    if [s.name for s in sources] != names:
        raise CuprlError(f"{card_path}: the policy was trained with sources {names}, got {[s.name for s in sources]}")
    actor = MultipolarActor(
        obs_dim, act_dim, list(sources), tuple(int(h) for h in card["hidden"]), str(card.get("aggregation", "action")),
        float(card.get("action_clip", 0.999)), float(card["log_std_min"]),
        float(card["log_std_max"]),
    )
    expected = actor.state_dict()
    if set(tensors) != set(expected) or any(t.shape != expected[k].shape for k, t in tensors.items()):
        raise CuprlError(f"policy weights {weights_path} do not match the architecture in {card_path.name}")
    if not all(bool(torch.isfinite(t).all()) for t in tensors.values()):
        raise CuprlError(f"policy weights {weights_path} have non-finite values")
    actor.load_state_dict(tensors)
    return actor.eval().to(device), card


__all__ = ["GroupMultipolar", "MultipolarActor", "StackedMultipolarActor", "aggregate",
           "build", "load_multipolar_policy", "source_means", "stacked_source_means"]

