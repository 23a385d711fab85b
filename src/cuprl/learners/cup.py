"""CUP: Critic-Guided Policy Reuse (Zhang, Li, Zhang, NeurIPS 2022): the paper's pieces as pure functions
(the learner, on top of SAC's, is `cuprl.learners.grouped.GroupCUP`).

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
  not in the paper; off by default): `GroupCUP.behaviour_action`.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from cuprl.policies.networks import LOG_SQRT_2PI, tanh_log_det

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
