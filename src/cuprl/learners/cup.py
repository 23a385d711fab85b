"""CUP: Critic-Guided Policy Reuse (Zhang, Li, Zhang, NeurIPS 2022), on top of the SAC learner.

At every sampled state the candidates are the n fixed sources and the current target policy. Each
is scored by the target critic (Eq. 7); the best one per state is the guidance policy; the actor
loss gains beta_s * KL(pi_target || pi_guidance) with beta_s from Eq. (12). No network is added.

Deviations from the paper / the authors' code (each a CUPConfig field; see docs/design.md):
- `kl_form="exact"` (default): KL between the two pre-tanh Gaussians summed over action dims, which
  equals the KL between the tanh-squashed distributions. The authors' code has a bug (log-std used
  as log-variance, tanh means with pre-tanh stds, mean over dims and candidates); `"authors"`
  reproduces our reading of it, for comparing with their curves.
- `kl_start` counts env transitions (paper table 500k; the authors' code starts at 150k).
- `guided_exploration` > 0 acts with the guidance policy's sample during collection (QMP/IOB idea,
  not in the paper; off by default): `CUPLearner.behaviour_action`.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import numpy as np
import torch

from cuprl.config import CUPConfig, SACConfig, TrainConfig
from cuprl.learners.sac import SACLearner
from cuprl.policies.networks import LOG_SQRT_2PI, sample_tanh_gaussian, tanh_log_det
from cuprl.precision import auto_precision
from cuprl.sources.base import SourcePolicy

TARGET = "target"


# ----- the paper's pieces ------------------------------------------------------------------------
def candidate_scores(
    q_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    obs: torch.Tensor,
    means: torch.Tensor,
    log_stds: torch.Tensor,
    alpha: torch.Tensor,
    num_samples: int,
    reduce: str = "max",
    log_prob: str = "tanh",
    generator: torch.Generator | None = None,
    noise: torch.Tensor | None = None,
) -> torch.Tensor:
    """Eq. (7) ("approximatepi"), the quantity under the argmax: for every state and candidate c,

        score(s, c) = E_{a ~ pi_c(.|s)} [ Qhat(s, a) - alpha * log pi_c(a|s) ],

    estimated with `num_samples` actions per candidate (appendix: 3). Qhat is the target critic
    `q_fn(obs, action) -> (heads, *batch)` with its heads combined by `reduce` (appendix: max,
    "bolder exploration").
    `log_prob`: "tanh" scores every sample with the exact tanh-Gaussian log pi (the paper);
    "gaussian" is the authors' code: the pre-tanh Gaussian density without the tanh log-det term,
    except for the target's (last column's) first sample, which their code scores exactly.
    obs (B, D); means, log_stds (B, C, A) pre-tanh. Returns (B, C). One batched critic call.
    Leading dims before B (stacked runs: obs (R, B, D), means (R, B, C, A), alpha (R, 1, 1)) ride along:
    `q_fn` then gets (k, R, B, C, .) and returns (heads, k, R, B, C). `noise`: the standard-normal draws
    (k, *means.shape), else drawn from `generator`.
    """
    eps = noise if noise is not None else torch.randn(
        (num_samples, *means.shape), device=means.device, dtype=means.dtype, generator=generator)
    u = means + log_stds.exp() * eps  # (k, B, C, A)
    lp = (-0.5 * eps.pow(2) - log_stds - LOG_SQRT_2PI).sum(-1)  # (k, B, C) pre-tanh Gaussian log-density
    if log_prob == "tanh":
        lp = lp - tanh_log_det(u).sum(-1)
    elif log_prob == "gaussian":
        lp[0, ..., -1] = lp[0, ..., -1] - tanh_log_det(u[0, ..., -1, :]).sum(-1)
    else:
        raise ValueError(f"log_prob must be 'tanh' or 'gaussian', got {log_prob!r}")
    obs_rep = obs.unsqueeze(-2).unsqueeze(0).expand(*u.shape[:-1], obs.shape[-1])  # (k, ..., B, C, D)
    q_heads = q_fn(obs_rep, torch.tanh(u)).float()  # (heads, k, B, C)
    q = {"max": q_heads.max(0).values, "min": q_heads.min(0).values, "mean": q_heads.mean(0)}[reduce]
    return (q - alpha * lp.float()).mean(0)


def select_guidance(scores: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Guidance = per-state argmax of Eq. (7) over candidates; the target policy is the last column.

    Returns (index (B,), EA (B,)) with EA = score(guidance) - score(target), the approximated soft
    expected advantage of Eq. (12), >= 0 because the target is itself a candidate. Ties go to the
    target (no pull when no source is strictly better).
    """
    target_score = scores[:, -1]
    best_score, best = scores.max(dim=1)
    best = torch.where(best_score > target_score, best, torch.full_like(best, scores.shape[1] - 1))
    ea = (best_score - target_score).clamp_min(0.0)
    return best, ea


def regularization_weight(ea: torch.Tensor, value: torch.Tensor, beta1: float, beta2: float) -> torch.Tensor:
    """Eq. (12): beta_s = beta1 * min(EA(s), beta2 * |V(s)|), detached (a weight, not a loss path)."""
    return (beta1 * torch.minimum(ea, beta2 * value.abs())).detach()


def gaussian_kl(
    mean_p: torch.Tensor, log_std_p: torch.Tensor, mean_q: torch.Tensor, log_std_q: torch.Tensor
) -> torch.Tensor:
    """KL(N_p || N_q) for diagonal Gaussians, summed over the last dim (the KL term of Eq. 11).

    For pre-tanh Gaussians this is exactly KL(pi_target || pi_guidance) of the tanh-squashed
    policies: tanh is one bijection applied to both, and KL is invariant under it.
    """
    var_ratio = (2.0 * (log_std_p - log_std_q)).exp()
    mahalanobis = ((mean_p - mean_q) / log_std_q.exp()).pow(2)
    return 0.5 * (var_ratio + mahalanobis - 1.0).sum(-1) - (log_std_p - log_std_q).sum(-1)


def authors_kl(
    mean_p: torch.Tensor, log_std_p: torch.Tensor, mean_q: torch.Tensor, log_std_q: torch.Tensor, num_candidates: int
) -> torch.Tensor:
    """The authors' code's KL, as we read it (kept to compare with their curves; not a true KL).

    A log-variance formula fed with log-stds, tanh-squashed means with pre-tanh spreads, averaged
    over action dims and over the candidate columns (a one-hot mask times C columns, then mean).
    """
    mp, mq = torch.tanh(mean_p), torch.tanh(mean_q)
    per_dim = 0.5 * (log_std_q - log_std_p + (log_std_p.exp() + (mp - mq).pow(2)) / log_std_q.exp() - 1.0)
    return per_dim.mean(-1) / num_candidates


# ----- the learner -------------------------------------------------------------------------------
class CUPLearner(SACLearner):
    """SAC whose actor loss gains CUP's guidance term once `env_step >= cfg.kl_start`."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        sac_cfg: SACConfig,
        cup_cfg: CUPConfig,
        sources: list[SourcePolicy],
        device: str | torch.device = "cpu",
    ):
        super().__init__(obs_dim, act_dim, sac_cfg, device)
        if not sources:
            raise ValueError("CUP needs at least one source policy")
        self.cup, self.sources = cup_cfg, list(sources)
        self.candidate_names = [s.name for s in self.sources] + [TARGET]
        self.env_step = 0
        self.score_precision = cup_cfg.score_precision  # `auto` in a learner built directly: cuprl.precision
        if self.score_precision == "auto":
            rows = cup_cfg.num_samples * sac_cfg.batch_size * len(self.candidate_names)
            self.score_precision, _ = auto_precision("score", self.device, obs_dim + act_dim, sac_cfg.hidden, rows)

    # Source outputs enter the buffer with each transition (paper appendix), queried in one batch.
    def extra_fields(self) -> dict[str, tuple[int, ...]]:
        n, a = len(self.sources), self.act_dim
        return {"source_mean": (n, a), "source_log_std": (n, a)}

    @torch.no_grad()
    def source_outputs(self, obs: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every source's pre-tanh (mean, log_std) at `obs`, stacked (B, n, A). (Built by `make_learner`,
        the sources already have TrainConfig.source_mean_limit applied: `MeanLimitedSource`.)"""
        outs = [s.distribution(obs) for s in self.sources]
        mean = torch.stack([m for m, _ in outs], dim=1)
        return {"source_mean": mean, "source_log_std": torch.stack([ls for _, ls in outs], dim=1)}

    def guidance(
        self,
        obs: torch.Tensor,
        source_mean: torch.Tensor,
        source_log_std: torch.Tensor,
        target_mean: torch.Tensor,
        target_log_std: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> dict[str, torch.Tensor]:
        """Score all candidates, pick the guidance per state, and weight it (Eqs. 7 and 12)."""
        means = torch.cat([source_mean, target_mean.detach().unsqueeze(1)], dim=1)
        log_stds = torch.cat([source_log_std, target_log_std.detach().unsqueeze(1)], dim=1)
        dtype = torch.bfloat16 if self.score_precision == "bf16" else torch.float32
        with torch.no_grad():
            scores = candidate_scores(
                partial(self.critic_target.evaluate, dtype=dtype), obs, means, log_stds, self.alpha,
                self.cup.num_samples, self.cup.critic_reduce, self.cup.score_log_prob, generator,
            )
        index, ea = select_guidance(scores)
        weight = regularization_weight(ea, scores[:, -1], self.cup.beta1, self.cup.beta2)
        rows = torch.arange(obs.shape[0], device=obs.device)
        return {
            "index": index,
            "ea": ea,
            "weight": weight,
            "scores": scores,
            "mean": means[rows, index],
            "log_std": log_stds[rows, index],
        }

    def selection_info(self, g: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Logged per update: the share of states guided by each candidate, mean EA and weight."""
        select = torch.nn.functional.one_hot(g["index"], len(self.candidate_names)).float().mean(0)
        info = {f"cup/select/{name}": select[i] for i, name in enumerate(self.candidate_names)}
        info.update({"cup/ea": g["ea"].mean(), "cup/weight": g["weight"].mean()})
        return info

    def actor_regularizer(self, batch, mean, log_std):
        """beta_s * KL(pi_target || pi_guidance), averaged over the batch (Eq. 11), from kl_start on.

        Before kl_start nothing is scored (as in the authors' code): the KL is off, so scoring would
        be thrown away. With `cup.preview_every` = N > 0 every N-th update still scores the batch for
        the selection columns only, with its own noise generator, so training is the same either way.
        """
        zero = torch.zeros((), device=self.device)
        if self.env_step < self.cup.kl_start:
            info = {"cup/active": zero}
            every = self.cup.preview_every
            if every > 0 and self.num_updates % every == 0:
                gen = torch.Generator(device=self.device).manual_seed(self.num_updates)
                g = self.guidance(batch["obs"], batch["source_mean"], batch["source_log_std"], mean, log_std, gen)
                info.update(self.selection_info(g))
            return zero, info
        g = self.guidance(batch["obs"], batch["source_mean"], batch["source_log_std"], mean, log_std)
        if self.cup.kl_form == "exact":
            kl = gaussian_kl(mean, log_std, g["mean"], g["log_std"])
        else:
            kl = authors_kl(mean, log_std, g["mean"], g["log_std"], len(self.candidate_names))
        info = self.selection_info(g)
        info.update({"cup/kl": kl.detach().mean(), "cup/active": torch.ones((), device=self.device)})
        return (g["weight"] * kl).mean(), info

    @torch.no_grad()
    def behaviour_action(
        self, obs: torch.Tensor, extras: dict[str, torch.Tensor], rng: np.random.Generator
    ) -> torch.Tensor:
        """Guided exploration (`cup.guided_exploration` = P > 0, not in the paper): each env copy acts
        with a sample of the guidance policy with probability P (one uniform of `rng` per copy, drawn
        after the policy's sample), else with the policy's sample. One actor forward serves both."""
        mean, log_std = self.actor(obs)
        action, _ = sample_tanh_gaussian(mean, log_std)  # what `act(obs)` draws
        p = self.cup.guided_exploration
        if p <= 0:
            return action
        guided = torch.as_tensor(rng.random(obs.shape[0]) < p, device=self.device)
        if not guided.any():
            return action
        g = self.guidance(obs, extras["source_mean"], extras["source_log_std"], mean, log_std)
        return torch.where(guided[:, None], torch.tanh(g["mean"] + g["log_std"].exp() * torch.randn_like(g["mean"])),
                           action)

def build(cfg: TrainConfig, obs_dim: int, act_dim: int, sources: list[SourcePolicy]) -> CUPLearner:
    """The registry's factory (cuprl.registry)."""
    return CUPLearner(obs_dim, act_dim, cfg.sac, cfg.cup, sources, cfg.device)
