"""HAAR (Li, Wang, Hsu, Bagnell, NeurIPS 2019), off-policy: a discrete-SAC high level picks, every k
steps, one of the n sources or the trainable SAC low level (the actor), which learns from the
advantage-based auxiliary reward r_aux = A_h(s_start, o) / k.

Equations and every deviation from the paper and the official code (deviation numbers below refer to
it): docs/baselines.md, "HAAR".
"""

from __future__ import annotations

import copy
import math

import numpy as np
import torch
from torch import nn

from cuprl.config import HAARConfig, SACConfig, TrainConfig
from cuprl.envs.pool import derive_seed
from cuprl.errors import CuprlError
from cuprl.learners.sac import SACLearner, soft_bellman_target
from cuprl.policies.networks import mlp
from cuprl.sources.base import SourcePolicy

HAAR_TAG = 8  # derive_seed tag of the option generator (the loop uses 1-4, PTF 7)


# ----- the equations -----------------------------------------------------------------------------------
def option_log_policy(q: torch.Tensor, alpha: torch.Tensor | float) -> torch.Tensor:
    """log pi(o|s) of the Boltzmann policy softmax(q / alpha) over the last dim."""
    return torch.log_softmax(q / alpha, dim=-1)


def soft_value(q: torch.Tensor, alpha: torch.Tensor | float) -> torch.Tensor:
    """V(s) = sum_o pi(o|s) (Q(s,o) - alpha log pi(o|s)), pi = softmax(Q / alpha); q (..., O) -> (...)."""
    log_pi = option_log_policy(q, alpha)
    return (log_pi.exp() * (q - alpha * log_pi)).sum(-1)


def high_level_target(
    reward: torch.Tensor,
    terminated: torch.Tensor,
    window_end: torch.Tensor,
    q_next_option: torch.Tensor,
    v_next: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """y = r + gamma (1 - terminated) [(1 - window_end) Qbar(s', o) + window_end Vbar(s')], all (B,).

    The one-step form of the k-step SMDP target: the option continues inside its window, a new one is
    chosen (value Vbar) at the window's end. Truncation is not termination: it bootstraps."""
    cont = (1.0 - window_end) * q_next_option + window_end * v_next
    return reward + gamma * (1.0 - terminated) * cont


def auxiliary_reward(q_start: torch.Tensor, option: torch.Tensor, alpha: torch.Tensor | float, k: int) -> torch.Tensor:
    """r_aux = A_h(s_start, o) / k with A_h = Q(s_start, o) - sum_o' pi(o'|s_start) Q(s_start, o').

    q_start (B, O): the high-level Q at each transition's window-start state; option (B,) long.
    Positive for an option better than the high-level policy's average there, negative for a worse one."""
    pi = option_log_policy(q_start, alpha).exp()
    baseline = (pi * q_start).sum(-1)
    chosen = q_start.gather(-1, option.long().unsqueeze(-1)).squeeze(-1)
    return (chosen - baseline) / k


def high_temperature_loss(log_alpha: torch.Tensor, log_pi: torch.Tensor, target_entropy: float) -> torch.Tensor:
    """Discrete SAC's E_s sum_o pi(o|s) [-alpha (log pi(o|s) + H_target)], gradient to alpha only."""
    log_pi = log_pi.detach()
    return -(log_pi.exp() * log_alpha.exp() * (log_pi + target_entropy)).sum(-1).mean()


def weighted_critic_loss(q: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """SAC's critic loss with per-transition weights (0/1): weighted mean over the batch, summed over heads."""
    se = (q - target.unsqueeze(0)).pow(2)
    return ((se * weight).sum(dim=1) / weight.sum().clamp(min=1.0)).sum()


class OptionQ(nn.Module):
    """Q_h(s, .) over the options, `num_heads` independent MLP heads; forward gives (heads, B, O)."""

    def __init__(self, obs_dim: int, num_options: int, hidden: tuple[int, ...], num_heads: int = 2):
        super().__init__()
        self.heads = nn.ModuleList(mlp(obs_dim, tuple(hidden), num_options) for _ in range(num_heads))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.stack([h(obs) for h in self.heads])


# ----- the learner -----------------------------------------------------------------------------------
class HAARLearner(SACLearner):
    """SAC low level (the actor) + a discrete-SAC high level choosing among the sources and the actor."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        sac_cfg: SACConfig,
        haar_cfg: HAARConfig,
        sources: list[SourcePolicy],
        device: str | torch.device = "cpu",
        seed: int = 0,
    ):
        super().__init__(obs_dim, act_dim, sac_cfg, device)
        if not sources:
            raise CuprlError("HAAR needs at least one source policy (--sources)")
        _validate(haar_cfg)
        self.haar, self.sources = haar_cfg, list(sources)
        self.low_option = len(self.sources)  # option n: the trainable low-level policy (the SAC actor)
        self.num_options = len(self.sources) + 1
        self.option_names = [s.name for s in self.sources] + ["low-level"]
        hidden = tuple(haar_cfg.high_hidden or sac_cfg.hidden)
        self.high_q = OptionQ(obs_dim, self.num_options, hidden).to(self.device)
        self.high_q_target = copy.deepcopy(self.high_q).requires_grad_(False)
        self.high_opt = torch.optim.Adam(self.high_q.parameters(), lr=haar_cfg.high_lr)
        self.high_log_alpha = torch.tensor(
            math.log(haar_cfg.high_init_temperature), device=self.device, requires_grad=True
        )
        self.high_alpha_opt = torch.optim.Adam([self.high_log_alpha], lr=haar_cfg.high_alpha_lr)
        self.high_target_entropy = haar_cfg.high_target_entropy_ratio * math.log(self.num_options)
        # per env copy: active option, steps left in its window, the window's start observation
        self.options: torch.Tensor | None = None
        self.countdown: torch.Tensor | None = None
        self.window_obs: torch.Tensor | None = None
        self.option_rng = torch.Generator()
        self.option_rng.manual_seed(derive_seed(seed, HAAR_TAG))

    @property
    def high_alpha(self) -> torch.Tensor:
        return self.high_log_alpha.detach().exp()

    # -- collection ------------------------------------------------------------------------------------
    def extra_fields(self) -> dict[str, tuple[int, ...]]:
        k, a = len(self.sources), self.act_dim
        return {"source_mean": (k, a), "source_log_std": (k, a), "option": (), "window_end": (),
                "window_obs": (self.obs_dim,)}

    @torch.no_grad()
    def source_outputs(self, obs: torch.Tensor) -> dict[str, torch.Tensor]:
        outs = [s.distribution(obs) for s in self.sources]
        return {
            "source_mean": torch.stack([m for m, _ in outs], dim=1),
            "source_log_std": torch.stack([ls for _, ls in outs], dim=1),
        }

    @torch.no_grad()
    def choose_options(self, obs: torch.Tensor) -> torch.Tensor:
        """One draw per row from pi_h(.|s) = softmax(min_heads Q_h(s, .) / alpha_h), by inverse CDF with the
        learner's own generator (one uniform per row, whatever the values)."""
        probs = option_log_policy(self.high_q(obs).min(dim=0).values, self.high_alpha).exp()
        u = torch.rand(obs.shape[0], generator=self.option_rng).to(probs.device)
        return (probs.cumsum(-1) < u.unsqueeze(-1)).sum(-1).clamp(max=self.num_options - 1)

    def _ensure_windows(self, obs: torch.Tensor) -> None:
        if self.options is None or self.options.shape[0] != obs.shape[0]:
            self.options = self.choose_options(obs)
            self.countdown = torch.full((obs.shape[0],), self.haar.option_every, dtype=torch.long,
                                        device=self.options.device)
            self.window_obs = obs.detach().clone()

    @torch.no_grad()
    def behaviour_action(self, obs, extras, rng) -> torch.Tensor:
        """The action executed: a sample of the active source where a source option runs, else the actor's."""
        action = self.act(obs)
        self._ensure_windows(obs)
        mean, log_std = extras["source_mean"], extras["source_log_std"]
        rows = torch.arange(obs.shape[0], device=mean.device)
        idx = self.options.clamp(max=self.low_option - 1)
        m, ls = mean[rows, idx], log_std[rows, idx]
        src_action = torch.tanh(m + ls.exp() * torch.randn_like(m))
        return torch.where((self.options < self.low_option).unsqueeze(-1), src_action, action)

    @torch.no_grad()
    def observe_step(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        next_obs: torch.Tensor,
        new_obs: torch.Tensor,
        done: torch.Tensor,
        policy_acted: bool,
    ) -> dict[str, torch.Tensor]:
        """Store (active option, window ends after this step, window-start obs); start new windows (a fresh
        option drawn at new_obs) where k steps have run or the episode ended. Warm-up steps
        (`policy_acted` False) are stored as the low level's (docs/baselines.md, HAAR deviation 5)."""
        self._ensure_windows(obs)
        active = self.options if policy_acted else torch.full_like(self.options, self.low_option)
        start = self.window_obs
        countdown = self.countdown - 1
        end = (countdown <= 0) | done.to(countdown.device).bool()
        if end.any():
            fresh = self.choose_options(new_obs)
            self.options = torch.where(end, fresh, self.options)
            countdown = torch.where(end, torch.full_like(countdown, self.haar.option_every), countdown)
            self.window_obs = torch.where(end.unsqueeze(-1), new_obs.to(start.dtype), start)
        self.countdown = countdown
        return {"option": active.float(), "window_end": end.float(), "window_obs": start}

    # -- one update ---------------------------------------------------------------------------------------
    def critic_step(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """SAC's critic step on the low-level reward, weighted by batch["low_weight"] (own / all)."""
        weight = batch["low_weight"]
        with self.autocast():
            with torch.no_grad():
                next_action, next_log_prob, _, _ = self.sample_policy(batch, "next_obs")
                next_q = self.critic_target(batch["next_obs"], next_action).float()
                target = soft_bellman_target(
                    batch["reward"], batch["terminated"], next_q, next_log_prob.float(), self.alpha, self.cfg.gamma
                )
            q = self.critic(batch["obs"], batch["action"]).float()
            loss_q = weighted_critic_loss(q, target, weight)
        self.critic_opt.zero_grad(set_to_none=True)
        loss_q.backward()
        self.critic_opt.step()
        q_mean = (q.detach().mean(0) * weight).sum() / weight.sum().clamp(min=1.0)
        return {"loss/critic": loss_q.detach(), "train/q": q_mean}

    def low_level_batch(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The batch with reward r_aux (+ w * r) and the low-level weights, r_aux from the target high level."""
        option = batch["option"].long()
        with torch.no_grad():
            q_start = self.high_q_target(batch["window_obs"]).min(dim=0).values
            r_aux = auxiliary_reward(q_start, option, self.high_alpha, self.haar.option_every)
        if self.haar.low_level_data == "own":
            weight = (option == self.low_option).float()
        else:
            weight = torch.ones_like(r_aux)
        reward = r_aux + self.haar.env_reward_weight * batch["reward"]
        return {**batch, "reward": reward, "low_weight": weight, "r_aux": r_aux}

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        low = self.low_level_batch(batch)
        info = super().update(low)  # critic (weighted), actor + temperature, target critics
        weight = low["low_weight"]
        info["haar/r_aux"] = low["r_aux"].mean()
        info["haar/r_aux_low"] = (low["r_aux"] * weight).sum() / weight.sum().clamp(min=1.0)
        info["haar/low_data_fraction"] = weight.mean()
        info.update(self.high_step(batch))
        return info

    def high_step(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One Adam step on the high-level Q loss, one on its temperature, then Polyak on its target."""
        option = batch["option"].long()
        alpha = self.high_alpha
        with torch.no_grad():
            q_next = self.high_q_target(batch["next_obs"]).min(dim=0).values
            q_next_option = q_next.gather(-1, option.unsqueeze(-1)).squeeze(-1)
            target = high_level_target(batch["reward"], batch["terminated"], batch["window_end"], q_next_option,
                                       soft_value(q_next, alpha), self.cfg.gamma)
        q_all = self.high_q(batch["obs"])  # (heads, B, O)
        q = q_all.gather(-1, option.view(1, -1, 1).expand(q_all.shape[0], -1, 1)).squeeze(-1)
        loss_q = (q - target.unsqueeze(0)).pow(2).mean(dim=1).sum()
        self.high_opt.zero_grad(set_to_none=True)
        loss_q.backward()
        self.high_opt.step()
        log_pi = option_log_policy(q_all.detach().min(dim=0).values, alpha)
        loss_alpha = high_temperature_loss(self.high_log_alpha, log_pi, self.high_target_entropy)
        if self.haar.high_learn_temperature:
            self.high_alpha_opt.zero_grad(set_to_none=True)
            loss_alpha.backward()
            self.high_alpha_opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(list(self.high_q_target.parameters()), list(self.high_q.parameters()), self.cfg.tau)
            k = self.num_options
            stored = nn.functional.one_hot(option, k).float().mean(0)
            greedy = nn.functional.one_hot(log_pi.argmax(-1), k).float().mean(0)
            entropy = -(log_pi.exp() * log_pi).sum(-1).mean()
        info = {f"haar/option/{name}": stored[i] for i, name in enumerate(self.option_names)}
        info.update({f"haar/greedy/{name}": greedy[i] for i, name in enumerate(self.option_names)})
        info.update({"loss/high_q": loss_q.detach(), "loss/high_alpha": loss_alpha.detach(),
                     "haar/high_alpha": alpha, "haar/high_entropy": entropy, "haar/high_q": q.detach().mean()})
        return info

    # -- evaluation and export --------------------------------------------------------------------------
    def eval_policy(self) -> HierarchicalPolicy:
        return HierarchicalPolicy(self)

    def policy_card(self) -> dict:
        return {"haar": {
            "exported": "the trainable low-level policy alone; the card's eval numbers are the hierarchy's "
                        "(high-level option choice over the sources and this policy)",
            "option_every": self.haar.option_every,
            "option_names": self.option_names,
        }}

    # -- persistence ------------------------------------------------------------------------------------
    def modules(self) -> dict[str, nn.Module | torch.optim.Optimizer]:
        return {**super().modules(), "high_q": self.high_q, "high_q_target": self.high_q_target,
                "high_opt": self.high_opt, "high_alpha_opt": self.high_alpha_opt}

    def state_dict(self) -> dict:
        state = super().state_dict()
        state["high_log_alpha"] = self.high_log_alpha.detach().clone()
        empty = torch.empty(0)
        state["haar_options"] = self.options.cpu().clone() if self.options is not None else empty.long()
        state["haar_countdown"] = self.countdown.cpu().clone() if self.countdown is not None else empty.long()
        state["haar_window_obs"] = self.window_obs.cpu().clone() if self.window_obs is not None else empty
        state["haar_rng"] = self.option_rng.get_state()
        return state

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        with torch.no_grad():
            self.high_log_alpha.copy_(state["high_log_alpha"])
        if state["haar_options"].numel():
            self.options = state["haar_options"].to(self.device).long()
            self.countdown = state["haar_countdown"].to(self.device).long()
            self.window_obs = state["haar_window_obs"].to(self.device).float()
        else:
            self.options = self.countdown = self.window_obs = None
        self.option_rng.set_state(state["haar_rng"])


class HierarchicalPolicy:
    """The evaluated agent: greedy option argmax_o min_heads Q_h(s, o) at episode start and every k steps,
    then the deterministic action of that option (tanh of the source's or the actor's mean). numpy in/out;
    `observe_done` (called by `evaluate` after each step) starts a new window where an episode ended."""

    def __init__(self, learner: HAARLearner):
        self.learner = learner
        self.options: torch.Tensor | None = None
        self.countdown: torch.Tensor | None = None

    @torch.no_grad()
    def __call__(self, obs: np.ndarray) -> np.ndarray:
        lr = self.learner
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=lr.device)
        n = obs_t.shape[0]
        if self.options is None or self.options.shape[0] != n:
            self.options = torch.zeros(n, dtype=torch.long, device=lr.device)
            self.countdown = torch.zeros(n, dtype=torch.long, device=lr.device)
        need = self.countdown <= 0
        if need.any():
            greedy = lr.high_q(obs_t).min(dim=0).values.argmax(-1)
            self.options = torch.where(need, greedy, self.options)
            self.countdown = torch.where(need, torch.full_like(self.countdown, lr.haar.option_every), self.countdown)
        action = lr.actor.act(obs_t, deterministic=True)
        for i, source in enumerate(lr.sources):
            rows = self.options == i
            if rows.any():
                mean, _ = source.distribution(obs_t[rows])
                action[rows] = torch.tanh(mean.to(action.device, action.dtype))
        self.countdown = self.countdown - 1
        return action.cpu().numpy()

    def observe_done(self, done: np.ndarray) -> None:
        if self.countdown is not None:
            self.countdown[torch.as_tensor(done, device=self.countdown.device).bool()] = 0


def build(cfg: TrainConfig, obs_dim: int, act_dim: int, sources: list[SourcePolicy]) -> HAARLearner:
    """The registry's factory (cuprl.registry)."""
    return HAARLearner(obs_dim, act_dim, cfg.sac, cfg.haar, sources, cfg.device, seed=cfg.seed)


def _validate(cfg: HAARConfig) -> None:
    """One-line errors for HAAR settings no run can use."""
    checks = [
        (cfg.option_every > 0, f"--haar.option-every must be positive, got {cfg.option_every}"),
        (cfg.high_lr > 0 and cfg.high_alpha_lr > 0, "--haar.high-lr and --haar.high-alpha-lr must be positive"),
        (cfg.high_init_temperature > 0, "--haar.high-init-temperature must be positive"),
        (cfg.high_hidden is None or all(h > 0 for h in cfg.high_hidden), "--haar.high-hidden needs widths > 0"),
        (cfg.low_level_data in ("own", "all"), "--haar.low-level-data is own or all"),
    ]
    for ok, msg in checks:
        if not ok:
            raise CuprlError(msg)


__all__ = [
    "HAARLearner",
    "HierarchicalPolicy",
    "OptionQ",
    "auxiliary_reward",
    "high_level_target",
    "high_temperature_loss",
    "option_log_policy",
    "soft_value",
    "weighted_critic_loss",
]
