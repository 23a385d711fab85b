"""MAMBA (Cheng, Kolobov, Agarwal, NeurIPS 2020): the sources' value functions V_k, the max-baseline
advantage and the learner's PPO-clip loss; the on-policy loop is `cuprl.training.onpolicy`.
Equations and every deviation: docs/baselines.md, "MAMBA" (deviation numbers below refer to it).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn

from cuprl.config import MAMBAConfig, TrainConfig
from cuprl.policies.networks import TanhGaussianActor, mlp, tanh_gaussian_log_prob
from cuprl.sources.base import SourcePolicy


# ----- the equations -------------------------------------------------------------------------------
def max_baseline(values: torch.Tensor) -> torch.Tensor:
    """Eq. (1): f(s) = max_k V_k(s) for values of shape (K, B); returns (B,)."""
    return values.max(dim=0).values


def max_baseline_advantage(
    rewards: torch.Tensor,
    f: torch.Tensor,
    f_next: torch.Tensor,
    terminated: torch.Tensor,
    done: torch.Tensor,
    gamma: float,
    lam: float,
) -> torch.Tensor:
    """Eqs. (2)-(3) over a flat batch of segments in time order, each tensor (T,).

    f = f(s_t), f_next = f(s_{t+1}) of the true successor; terminated[t]: s_{t+1} is terminal
    (f_next counts as 0); done[t]: the segment ends after step t (episode end, switch or batch cut),
    so the sum in (3) stops there (a done step that is not terminated still bootstraps f_next).
    """
    not_term = 1.0 - terminated.float()
    not_done = 1.0 - done.float()
    delta = rewards + gamma * not_term * f_next - f
    adv = torch.zeros_like(delta)
    running = torch.zeros((), dtype=delta.dtype, device=delta.device)
    for t in range(delta.shape[0] - 1, -1, -1):
        running = delta[t] + gamma * lam * not_done[t] * running
        adv[t] = running
    return adv


def segment_returns(rewards: torch.Tensor, done: torch.Tensor, gamma: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. (5)'s Monte Carlo part: per step, (sum_{i=0}^{L-1} gamma^i r_{t+i}, gamma^L) to its segment's end.

    L counts the steps from t to the segment's last step inclusive; the target is then
    ret + gamma^L * (1 - terminated_end) * V(s_end) (`value_targets`).
    """
    ret = torch.zeros_like(rewards)
    disc = torch.zeros_like(rewards)
    run_ret = torch.zeros((), dtype=rewards.dtype)
    run_disc = torch.ones((), dtype=rewards.dtype)
    for t in range(rewards.shape[0] - 1, -1, -1):
        if done[t]:
            run_ret, run_disc = torch.zeros_like(run_ret), torch.ones_like(run_disc)
        run_ret = rewards[t] + gamma * run_ret
        run_disc = gamma * run_disc
        ret[t], disc[t] = run_ret, run_disc
    return ret, disc


def value_targets(ret: torch.Tensor, boot_disc: torch.Tensor, v_end: torch.Tensor) -> torch.Tensor:
    """Eq. (5): ret + boot_disc * V(s_end); boot_disc is gamma^L, or 0 where the segment terminated."""
    return ret + boot_disc * v_end


def value_loss(v: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. (5) as a regression: 0.5 * mean (V(s) - target)^2, the target held fixed."""
    return 0.5 * (v - target.detach()).pow(2).mean()


def ppo_clip_loss(log_prob: torch.Tensor, old_log_prob: torch.Tensor, adv: torch.Tensor, clip: float) -> torch.Tensor:
    """-E[min(rho A, clip(rho, 1-eps, 1+eps) A)], rho = pi/pi_old (Schulman et al. 2017, Eq. 7).

    At rho = 1 its gradient is -E[grad log pi A]: the policy gradient (4) of MAMBA, negated for descent.
    """
    ratio = (log_prob - old_log_prob.detach()).exp()
    adv = adv.detach()
    return -torch.min(ratio * adv, ratio.clamp(1.0 - clip, 1.0 + clip) * adv).mean()


# ----- the learner ---------------------------------------------------------------------------------
class ValueEnsemble(nn.Module):
    """K independent value MLPs V_k(s), one per source; forward gives (K, B)."""

    def __init__(self, obs_dim: int, num_sources: int, hidden: tuple[int, ...]):
        super().__init__()
        self.nets = nn.ModuleList(mlp(obs_dim, hidden, 1) for _ in range(num_sources))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.stack([net(obs).squeeze(-1) for net in self.nets])

    def one(self, k: int, obs: torch.Tensor) -> torch.Tensor:
        return self.nets[k](obs).squeeze(-1)


class MAMBALearner:
    """The learner's TanhGaussianActor, the sources' V_k and their optimisers (no replay, no target nets)."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        cfg: MAMBAConfig,
        sources: list[SourcePolicy],
        device: str | torch.device = "cpu",
    ):
        if not sources:
            raise ValueError("MAMBA needs at least one source policy")
        self.cfg, self.sources, self.device = cfg, sources, torch.device(device)
        self.actor = TanhGaussianActor(obs_dim, act_dim, cfg.policy_hidden).to(self.device)
        last = self.actor.net[-1]
        with torch.no_grad():  # small initial mean, log-std at the code's init_lstd
            last.weight.mul_(0.01)
            last.bias.zero_()
            last.bias[act_dim:] = cfg.init_log_std
        self.values = ValueEnsemble(obs_dim, len(sources), cfg.value_hidden).to(self.device)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.policy_lr)
        self.value_opts = [torch.optim.Adam(net.parameters(), lr=cfg.value_lr) for net in self.values.nets]
        self.num_updates = 0

    @property
    def num_sources(self) -> int:
        return len(self.sources)

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sample the learner: (action, pre-tanh u, log pi(action))."""
        mean, log_std = self.actor(obs)
        u = mean + log_std.exp() * torch.randn_like(mean)
        return torch.tanh(u), u, tanh_gaussian_log_prob(u, mean, log_std)

    @torch.no_grad()
    def source_act(self, k: int, obs: torch.Tensor) -> torch.Tensor:
        """A sample of source k's tanh-Gaussian (deviation 8)."""
        mean, log_std = self.sources[k].distribution(obs)
        return torch.tanh(mean + log_std.exp() * torch.randn_like(mean))

    @torch.no_grad()
    def baseline(self, obs: torch.Tensor) -> torch.Tensor:
        """f(s) = max_k V_k(s), Eq. (1)."""
        return max_baseline(self.values(obs))

    def update_value(self, k: int, buf: dict[str, torch.Tensor], generator: torch.Generator) -> float | None:
        """`value_updates` minibatch steps of Eq. (5) on source k's roll-out buffer; mean loss (None if empty)."""
        n = buf["obs"].shape[0]
        if n == 0:
            return None
        net, opt, total = self.values.nets[k], self.value_opts[k], 0.0
        for _ in range(self.cfg.value_updates):
            idx = torch.randint(n, (min(self.cfg.value_batch, n),), generator=generator)
            with torch.no_grad():
                v_end = net(buf["final_obs"][idx]).squeeze(-1)
            target = value_targets(buf["ret"][idx], buf["boot"][idx], v_end)
            loss = value_loss(net(buf["obs"][idx]).squeeze(-1), target)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach())
        return total / self.cfg.value_updates

    def update_policy(
        self, obs: torch.Tensor, u: torch.Tensor, old_log_prob: torch.Tensor, adv: torch.Tensor,
        generator: torch.Generator,
    ) -> dict[str, float]:
        """PPO-clip epochs on the learner's steps (deviation 1); returns mean loss, KL estimate, clip fraction."""
        cfg, n = self.cfg, obs.shape[0]
        if cfg.normalize_advantage and n > 1:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        losses, kls, clips = [], [], []
        for _ in range(cfg.ppo_epochs):
            perm = torch.randperm(n, generator=generator)
            for start in range(0, n, cfg.minibatch):
                idx = perm[start : start + cfg.minibatch]
                mean, log_std = self.actor(obs[idx])
                log_prob = tanh_gaussian_log_prob(u[idx], mean, log_std)
                loss = ppo_clip_loss(log_prob, old_log_prob[idx], adv[idx], cfg.clip)
                self.actor_opt.zero_grad(set_to_none=True)
                loss.backward()
                self.actor_opt.step()
                self.num_updates += 1
                with torch.no_grad():
                    log_ratio = log_prob - old_log_prob[idx]
                    kls.append(float(((log_ratio.exp() - 1) - log_ratio).mean()))
                    clips.append(float(((log_ratio.exp() - 1).abs() > cfg.clip).float().mean()))
                losses.append(float(loss.detach()))
        nan = float("nan")
        return {
            "loss/policy": sum(losses) / len(losses) if losses else nan,
            "mamba/approx_kl": sum(kls) / len(kls) if kls else nan,
            "mamba/clip_frac": sum(clips) / len(clips) if clips else nan,
        }

    # ----- checkpoint ----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "actor": self.actor.state_dict(),
            "values": self.values.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "value_opts": [o.state_dict() for o in self.value_opts],
            "num_updates": torch.tensor(self.num_updates),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
        self.values.load_state_dict(state["values"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        if len(state["value_opts"]) != len(self.value_opts):
            raise ValueError(f"checkpoint has {len(state['value_opts'])} sources, this run {len(self.value_opts)}")
        for opt, s in zip(self.value_opts, state["value_opts"], strict=True):
            opt.load_state_dict(s)
        self.num_updates = int(state["num_updates"])


def build(cfg: TrainConfig, obs_dim: int, act_dim: int, sources: list[SourcePolicy]) -> MAMBALearner:
    """The registry's factory (cuprl.registry); the on-policy trainer calls it."""
    return MAMBALearner(obs_dim, act_dim, cfg.mamba, sources, cfg.device)


def nonfinite_losses(info: dict[str, float]) -> list[str]:
    """Names of the `loss/*` entries of `info` that are not finite."""
    return [k for k, v in info.items() if k.startswith("loss/") and not math.isfinite(v)]
