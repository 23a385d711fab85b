"""Soft Actor-Critic: the loss pieces as pure functions (the learner is `cuprl.learners.grouped.GroupSAC`).

Paper Eq. (3) (SAC's losses), with the usual practice the paper and its code follow: twin critics,
the min of the two target heads in the Bellman target, learned temperature. Truncation is not
termination: `terminated` is 1 only for true terminal states, so time-limit ends bootstrap.

Every function takes an optional leading run axis (stacked runs): one loss per run.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:

    pass


# ----- loss pieces (Eq. 3) ----------------------------------------------------------------------
def soft_bellman_target(
    reward: torch.Tensor,
    terminated: torch.Tensor,
    next_q: torch.Tensor,
    next_log_prob: torch.Tensor,
    alpha: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """y = r + gamma * (1 - terminated) * (min_i Qbar_i(s', a') - alpha * log pi(a'|s')),  a' ~ pi(.|s').

    `next_q` is ([runs,] heads, B); the min over heads is SAC's clipped double-Q target. With a leading
    run axis (stacked runs, cuprl.learners.grouped) every other input has it too, alpha as (runs, 1).
    """
    soft_v = next_q.min(dim=-2).values - alpha * next_log_prob
    return reward + gamma * (1.0 - terminated) * soft_v


def critic_loss(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """L_critic of Eq. (3): squared Bellman error, averaged over the batch, summed over the Q heads.
    q ([runs,] heads, B), target ([runs,] B): one loss per run (a scalar without the run axis)."""
    return (q - target.unsqueeze(-2)).pow(2).mean(dim=-1).sum(dim=-1)


def sac_actor_loss(log_prob: torch.Tensor, q: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """L_actor of Eq. (3): E_s E_{a~pi}[alpha * log pi(a|s) - Q(s, a)], with Q the min over heads
    (q ([runs,] heads, B); one loss per run)."""
    return (alpha * log_prob - q.min(dim=-2).values).mean(dim=-1)


def temperature_loss(log_alpha: torch.Tensor, log_prob: torch.Tensor, target_entropy: float) -> torch.Tensor:
    """L_entropy of Eq. (3): E[-alpha * log pi(a|s) - alpha * H_target], gradient to alpha only
    (log_prob ([runs,] B), log_alpha () or (runs, 1); one loss per run)."""
    return -(log_alpha.exp() * (log_prob.detach() + target_entropy)).mean(dim=-1)
