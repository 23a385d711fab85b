"""Soft Actor-Critic: the loss pieces as pure functions, and a learner that owns networks and optimisers.

Paper Eq. (3) (SAC's losses), with the usual practice the paper and its code follow: twin critics,
the min of the two target heads in the Bellman target, learned temperature. Truncation is not
termination: `terminated` is 1 only for true terminal states, so time-limit ends bootstrap.

`SACLearner` implements every hook of `cuprl.learners.contract.OffPolicyLearner` with plain SAC's
behaviour; CUP and the off-policy baselines subclass it and override what they change.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
from torch import nn

from cuprl.config import SACConfig, TrainConfig
from cuprl.policies.networks import QEnsemble, TanhGaussianActor, actor_policy
from cuprl.precision import auto_precision

if TYPE_CHECKING:
    import numpy as np

    from cuprl.sources.base import SourcePolicy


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


# ----- learner ----------------------------------------------------------------------------------
class SACLearner:
    """Networks, optimisers and one `update(batch)`; holds no environment or buffer."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: SACConfig, device: str | torch.device = "cpu"):
        self.cfg, self.device = cfg, torch.device(device)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.actor = TanhGaussianActor(obs_dim, act_dim, cfg.hidden, cfg.log_std_min, cfg.log_std_max).to(self.device)
        self.critic = QEnsemble(obs_dim, act_dim, cfg.hidden).to(self.device)
        self.critic_target = QEnsemble(obs_dim, act_dim, cfg.hidden).to(self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        # parameter lists walked by every update (module traversals cost ~3% of a small network's update)
        self._critic_params = list(self.critic.parameters())
        self._critic_target_params = list(self.critic_target.parameters())
        self.log_alpha = torch.tensor(math.log(cfg.init_temperature), device=self.device, requires_grad=True)
        self.target_entropy = float(-act_dim if cfg.target_entropy is None else cfg.target_entropy)
        # foreach: one multi-tensor Adam step instead of a Python loop over parameters (CPU's default);
        # bit-identical results (checked on metrics.csv), faster for small networks.
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr, foreach=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr, foreach=True)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.alpha_lr, foreach=True)
        # `auto` (a learner built directly; the trainer resolves it first and records it): cuprl.precision
        self.precision = cfg.precision
        if self.precision == "auto":
            self.precision, _ = auto_precision("update", self.device, obs_dim + act_dim, cfg.hidden, cfg.batch_size)
        self.num_updates = 0
        self.env_step = 0  # env transitions so far; the trainer sets it (schedules such as CUP's kl_start read it)

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.detach().exp()

    def autocast(self):
        if self.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    # -- the hooks of cuprl.learners.contract.OffPolicyLearner (plain SAC: nothing) --------------
    @property
    def uses_sources(self) -> bool:
        """True for learners that reuse source policies (CUP, MULTIPOLAR, PTF): those keep a non-empty
        `self.sources`, and the trainer stores their `source_outputs` with every transition."""
        return bool(getattr(self, "sources", None))

    def extra_fields(self) -> dict[str, tuple[int, ...]]:
        """Per-transition replay fields beyond the core ones, name -> shape (from `source_outputs` and
        `observe_step`). SAC: none."""
        return {}

    def source_outputs(self, obs: torch.Tensor) -> dict[str, torch.Tensor]:
        """Fields computed from the observation an action is taken from, stored with the transition."""
        return {}

    def observe_step(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        next_obs: torch.Tensor,
        new_obs: torch.Tensor,
        done: torch.Tensor,
        policy_acted: bool,
    ) -> dict[str, torch.Tensor]:
        """After each env step, before the transition is stored: extra fields to store with it; may
        update per-env collection state (PTF's active option). SAC: nothing."""
        return {}

    def behaviour_action(
        self, obs: torch.Tensor, extras: dict[str, torch.Tensor], rng: np.random.Generator
    ) -> torch.Tensor:
        """The action executed in the env after the warm-up. SAC: a sample of the policy, `act(obs)`."""
        return self.act(obs)

    def eval_policy(self) -> Callable[[np.ndarray], np.ndarray]:
        """The policy function the trainer evaluates. SAC: the actor's deterministic action."""
        return actor_policy(self.actor, self.device)

    def policy_card(self) -> dict:
        """Entries added to the exported policy's card (a learner whose policy is not a plain
        tanh-Gaussian actor says so here, with what it needs at act time)."""
        return {}

    def sample_policy(self, batch: dict[str, torch.Tensor], key: str):
        """(action, log_prob, mean, log_std) of the policy at batch[key] ("obs" or "next_obs").
        A learner whose policy needs more than the observation (MULTIPOLAR: source actions) overrides it."""
        return self.actor.sample(batch[key])

    # -- inside `update`: the pieces a subclass overrides ------------------------------------------
    def actor_regularizer(
        self, batch: dict[str, torch.Tensor], mean: torch.Tensor, log_std: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Extra actor-loss term given the actor's (mean, log_std) on batch["obs"], and its logged
        values (CUP's guidance KL, PTF's imitation). SAC: none."""
        return torch.zeros((), device=self.device), {}

    def actor_info(
        self, batch: dict[str, torch.Tensor], mean: torch.Tensor, log_std: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """Logged after the actor and temperature steps, given the actor's detached (mean, log_std)
        from before the step (MULTIPOLAR: its weights and residual). SAC: nothing."""
        return {}

    # -- one gradient step -----------------------------------------------------------------------
    def critic_step(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One Adam step on L_critic; touches only the critic."""
        with self.autocast():
            with torch.no_grad():
                next_action, next_log_prob, _, _ = self.sample_policy(batch, "next_obs")
                next_q = self.critic_target(batch["next_obs"], next_action).float()
                target = soft_bellman_target(
                    batch["reward"], batch["terminated"], next_q, next_log_prob.float(), self.alpha, self.cfg.gamma
                )
            q = self.critic(batch["obs"], batch["action"]).float()
            loss_q = critic_loss(q, target)
        self.critic_opt.zero_grad(set_to_none=True)
        loss_q.backward()
        self.critic_opt.step()
        return {"loss/critic": loss_q.detach(), "train/q": q.detach().mean()}

    def actor_step(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One Adam step on L_actor (+ regulariser), then on L_entropy; the critic is left untouched."""
        obs, alpha = batch["obs"], self.alpha
        _set_requires_grad(self._critic_params, False)  # the actor loss must not write critic gradients
        try:
            with self.autocast():
                new_action, log_prob, mean, log_std = self.sample_policy(batch, "obs")
                log_prob = log_prob.float()
                loss_pi = sac_actor_loss(log_prob, self.critic(obs, new_action).float(), alpha)
                reg, info = self.actor_regularizer(batch, mean.float(), log_std.float())
            self.actor_opt.zero_grad(set_to_none=True)
            (loss_pi + reg).backward()
            self.actor_opt.step()
        finally:
            _set_requires_grad(self._critic_params, True)
        loss_alpha = temperature_loss(self.log_alpha, log_prob, self.target_entropy)
        self.alpha_opt.zero_grad(set_to_none=True)
        loss_alpha.backward()
        self.alpha_opt.step()
        return {
            "loss/actor": loss_pi.detach(),
            "loss/alpha": loss_alpha.detach(),
            "train/alpha": alpha,
            "train/entropy": -log_prob.detach().mean(),
            **info,
            **self.actor_info(batch, mean.detach().float(), log_std.detach().float()),
        }

    @torch.no_grad()
    def target_step(self) -> None:
        """Polyak averaging of the target critics: theta_bar <- tau * theta + (1 - tau) * theta_bar."""
        torch._foreach_lerp_(self._critic_target_params, self._critic_params, self.cfg.tau)

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Critic, then actor (+ regulariser) and temperature, then target critics (paper Alg. 1).

        Returns detached scalar tensors (no .item(): no sync inside the update)."""
        info = self.critic_step(batch)
        info.update(self.actor_step(batch))
        self.target_step()
        self.num_updates += 1
        return info

    # -- acting ----------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        return self.actor.act(obs, deterministic)

    # -- persistence -----------------------------------------------------------------------------
    def modules(self) -> dict[str, nn.Module | torch.optim.Optimizer]:
        return {
            "actor": self.actor,
            "critic": self.critic,
            "critic_target": self.critic_target,
            "actor_opt": self.actor_opt,
            "critic_opt": self.critic_opt,
            "alpha_opt": self.alpha_opt,
        }

    def state_dict(self) -> dict:
        state = {k: m.state_dict() for k, m in self.modules().items()}
        state["log_alpha"] = self.log_alpha.detach().clone()
        state["num_updates"] = self.num_updates
        return state

    def load_state_dict(self, state: dict) -> None:
        for k, m in self.modules().items():
            m.load_state_dict(state[k])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.num_updates = int(state["num_updates"])


def _set_requires_grad(params: list[torch.Tensor], flag: bool) -> None:
    for p in params:
        p.requires_grad_(flag)


def build(cfg: TrainConfig, obs_dim: int, act_dim: int, sources: list[SourcePolicy]) -> SACLearner:
    """The registry's factory (cuprl.registry): plain SAC ignores `sources`."""
    return SACLearner(obs_dim, act_dim, cfg.sac, cfg.device)
