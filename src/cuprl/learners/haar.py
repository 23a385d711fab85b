"""HAAR (Li, Wang, Hsu, Bagnell, NeurIPS 2019), off-policy: a discrete-SAC high level picks, every k
steps, one of the n sources or the trainable SAC low level (the actor), which learns from the
advantage-based auxiliary reward r_aux = A_h(s_start, o) / k.

Equations and every deviation from the paper and the official code (deviation numbers below refer to
it): docs/baselines.md, "HAAR".
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import nn

from cuprl.config import HAARConfig, SACConfig, TrainConfig
from cuprl.envs.pool import derive_seed
from cuprl.errors import CuprlError
from cuprl.learners.grouped import GroupSAC, source_distributions
from cuprl.learners.sac import critic_loss, soft_bellman_target
from cuprl.policies.stacked import _run_forward, _stack, stacked_randn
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
    """Discrete SAC's E_s sum_o pi(o|s) [-alpha (log pi(o|s) + H_target)], gradient to alpha only.
    log_pi ([runs,] B, O), log_alpha () or (runs, 1, 1): one loss per run (a scalar without the run axis)."""
    log_pi = log_pi.detach()
    return -(log_pi.exp() * log_alpha.exp() * (log_pi + target_entropy)).sum(-1).mean(-1)


def weighted_critic_loss(q: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """SAC's critic loss with per-transition weights (0/1): weighted mean over the batch, summed over heads.
    q ([runs,] heads, B), target and weight ([runs,] B): one loss per run (a scalar without the run axis)."""
    se = (q - target.unsqueeze(-2)).pow(2)
    return ((se * weight.unsqueeze(-2)).sum(dim=-1) / weight.sum(dim=-1, keepdim=True).clamp(min=1.0)).sum(dim=-1)


class HierarchicalPolicy:
    """The evaluated agent: greedy option argmax_o min_heads Q_h(s, o) at episode start and every k steps,
    then the deterministic action of that option (tanh of the source's or the actor's mean). numpy in/out;
    `observe_done` (called by `evaluate` after each step) starts a new window where an episode ended."""

    def __init__(self, learner: _RunHierarchy):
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


# ----- the learner (R seeds stacked: cuprl.learners.grouped) ------------------------------------------------
HIGH_INIT_TAG = 13
"""derive_seed tag of a run's high-level Q initialisation on the stacked path: a generator of its own, as GroupSAC's
INIT_TAG (9) generators draw the actor and critics inside its constructor and are not kept"""


class StackedOptionQ(nn.Module):
    """`OptionQ` for R runs: members (R, heads) of MLPs obs -> options; obs (R, B, D) -> (R, heads, B, O).
    Run r's slice of every layer is initialised from generators[r] alone (`StackedLinear`)."""

    def __init__(self, runs: int, obs_dim: int, num_options: int, hidden: tuple[int, ...],
                 generators: list[torch.Generator], heads: int = 2):
        super().__init__()
        self.runs, self.heads, self.num_options = runs, heads, num_options
        self.layers = _stack((runs, heads), (obs_dim, *hidden, num_options), generators)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        runs, batch, dim = obs.shape
        x = obs.unsqueeze(1).expand(-1, self.heads, -1, -1).reshape(runs * self.heads, batch, dim)
        return _run_forward(self.layers, x).reshape(runs, self.heads, batch, self.num_options)

    @torch.no_grad()
    def run_q(self, run: int) -> Callable[[torch.Tensor], torch.Tensor]:
        """Run `run`'s Q_h as a function obs (B, D) -> (heads, B, O) on a copy of its weights (what its
        evaluation reads: the same bits whatever the group, as only its own slice enters)."""
        weights = [(layer.weight[run].clone(), layer.bias[run].clone()) for layer in self.layers]

        def q(obs: torch.Tensor) -> torch.Tensor:
            h = obs.unsqueeze(0).expand(self.heads, -1, -1)
            for i, (w, b) in enumerate(weights):
                h = torch.baddbmm(b, h, w)
                if i < len(weights) - 1:
                    h = torch.relu(h)
            return h

        return q


class GroupHAAR(GroupSAC):
    """HAAR for stacked runs: the SAC low level of GroupSAC plus each run's discrete-SAC high level (Q_h with a
    Polyak target, its own temperature), option windows per run and env copy.

    Per run: its option generator (`derive_seed(seed, HAAR_TAG)`, as the one-run learner before issue #31),
    the high-level Q's init generator (`HIGH_INIT_TAG`), the noise generator of GroupSAC, which also draws
    the executed source samples (the one-run learner drew those from the global generator). The sources are
    shared."""

    observes_steps = True
    module_names = (*GroupSAC.module_names, "high_q", "high_q_target")
    optimizer_names = (*GroupSAC.optimizer_names, "high_opt", "high_alpha_opt")
    run_tensor_names = (*GroupSAC.run_tensor_names, "high_log_alpha")
    generator_names = {**GroupSAC.generator_names, "haar_rng": "option_generators"}

    def __init__(self, seeds: list[int], obs_dim: int, act_dim: int, sac_cfg: SACConfig, haar_cfg: HAARConfig,
                 sources: list[SourcePolicy], device: str | torch.device = "cpu"):
        super().__init__(seeds, obs_dim, act_dim, sac_cfg, device)
        if not sources:
            raise CuprlError("HAAR needs at least one source policy (--sources)")
        _validate(haar_cfg)
        self.haar, self.sources = haar_cfg, list(sources)
        self.low_option = len(self.sources)  # option n: the trainable low-level policy (the SAC actor)
        self.num_options = len(self.sources) + 1
        self.option_names = [s.name for s in self.sources] + ["low-level"]
        hidden = tuple(haar_cfg.high_hidden or sac_cfg.hidden)
        init = [torch.Generator().manual_seed(derive_seed(s, HIGH_INIT_TAG)) for s in self.seeds]
        self.high_q = StackedOptionQ(self.runs, obs_dim, self.num_options, hidden, init).to(self.device)
        self.high_q_target = copy.deepcopy(self.high_q).requires_grad_(False)
        self._high_params = list(self.high_q.parameters())
        self._high_target_params = list(self.high_q_target.parameters())
        self.high_opt = torch.optim.Adam(self._high_params, lr=haar_cfg.high_lr, foreach=True)
        self.high_log_alpha = torch.full((self.runs, 1), math.log(haar_cfg.high_init_temperature),
                                         device=self.device, requires_grad=True)
        self.high_alpha_opt = torch.optim.Adam([self.high_log_alpha], lr=haar_cfg.high_alpha_lr, foreach=True)
        self.high_target_entropy = haar_cfg.high_target_entropy_ratio * math.log(self.num_options)
        # per run and env copy, (R, N, ...): active option, steps left in its window, the window's start obs
        self.options: torch.Tensor | None = None
        self.countdown: torch.Tensor | None = None
        self.window_obs: torch.Tensor | None = None
        # on the CPU, as the one-run learner's were: run r's option draws are those of the seed trained alone
        self.option_generators = [torch.Generator().manual_seed(derive_seed(s, HAAR_TAG)) for s in self.seeds]

    @property
    def high_alpha(self) -> torch.Tensor:
        """(R, 1, 1): each run's high-level temperature, broadcast over its (B, O) values."""
        return self.high_log_alpha.detach().exp()[:, :, None]

    def index_fields(self) -> dict[str, int]:
        return {"option": self.num_options, "window_end": 2}

    def _options(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The stored options as indices (R, B)."""
        return batch["option"].long()

    # -- collection ------------------------------------------------------------------------------------
    def extra_fields(self) -> dict[str, tuple[int, ...]]:
        k, a = len(self.sources), self.act_dim
        return {"source_mean": (k, a), "source_log_std": (k, a), "option": (), "window_end": (),
                "window_obs": (self.obs_dim,)}

    def source_outputs(self, obs: torch.Tensor) -> dict[str, torch.Tensor]:
        return source_distributions(self.sources, obs)  # run by run, as CUP's

    @torch.no_grad()
    def choose_options(self, obs: torch.Tensor, draw: torch.Tensor | None = None) -> torch.Tensor:
        """(R, N) draws from pi_h(.|s) = softmax(min_heads Q_h(s, .) / alpha_h) by inverse CDF, one uniform per
        env copy from run r's option generator, for the runs in `draw` (R,) bool only (default all): a run
        draws exactly when the seed alone would (one draw per env copy, only when one of its windows ends), so its
        stream never depends on the other runs. Rows of runs not drawing hold option 0 (to be discarded)."""
        probs = option_log_policy(self.high_q(obs).min(dim=1).values, self.high_alpha).exp()
        n = obs.shape[1]
        draw = torch.ones(self.runs, dtype=torch.bool) if draw is None else draw.cpu()
        u = torch.stack([torch.rand(n, generator=g) if d else torch.zeros(n)
                         for g, d in zip(self.option_generators, draw.tolist(), strict=True)]).to(probs.device)
        return (probs.cumsum(-1) < u.unsqueeze(-1)).sum(-1).clamp(max=self.num_options - 1)

    def _ensure_windows(self, obs: torch.Tensor) -> None:
        if self.options is None or self.options.shape != obs.shape[:2]:
            self.options = self.choose_options(obs)
            self.countdown = torch.full(obs.shape[:2], self.haar.option_every, dtype=torch.long,
                                        device=self.options.device)
            self.window_obs = obs.detach().clone()

    @torch.no_grad()
    def behaviour_action(self, obs: torch.Tensor, extras: dict[str, torch.Tensor],
                         rngs: list[np.random.Generator]) -> torch.Tensor:
        """(R, N, A): a sample of the active source where a source option runs, else the actor's. Both
        samples are drawn for every copy (the actor's first), from run r's noise generator: a run's stream
        does not depend on which options are active."""
        action = self.act(obs)
        self._ensure_windows(obs)
        mean, log_std = extras["source_mean"], extras["source_log_std"]  # (R, N, n, A)
        idx = self.options.clamp(max=self.low_option - 1)[..., None, None].expand(-1, -1, 1, self.act_dim)
        m, ls = mean.gather(2, idx).squeeze(2), log_std.gather(2, idx).squeeze(2)
        eps = stacked_randn(tuple(m.shape[1:]), self.generators, self.device)
        src_action = torch.tanh(m + ls.exp() * eps)
        return torch.where((self.options < self.low_option).unsqueeze(-1), src_action, action)

    @torch.no_grad()
    def observe_step(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor, new_obs: torch.Tensor,
                     done: torch.Tensor, policy_acted: bool) -> dict[str, torch.Tensor]:
        """For every run at once (R, N, ...): store (active option, window ends after this
        step, window-start obs); start new windows (a fresh option drawn at new_obs) where k steps have run or
        the episode ended. Warm-up steps are stored as the low level's (docs/baselines.md, HAAR deviation 5)."""
        self._ensure_windows(obs)
        active = self.options if policy_acted else torch.full_like(self.options, self.low_option)
        start = self.window_obs
        countdown = self.countdown - 1
        end = (countdown <= 0) | done.to(countdown.device).bool()
        need = end.any(dim=1)  # (R,): the runs that draw fresh options now
        if need.any():
            fresh = self.choose_options(new_obs.to(start.dtype), need)
            self.options = torch.where(end, fresh, self.options)
            countdown = torch.where(end, torch.full_like(countdown, self.haar.option_every), countdown)
            self.window_obs = torch.where(end.unsqueeze(-1), new_obs.to(start.dtype), start)
        self.countdown = countdown
        return {"option": active.float(), "window_end": end.float(), "window_obs": start}

    # -- one update ---------------------------------------------------------------------------------------
    def critic_step(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """SAC's critic step on the low-level reward, weighted by batch["low_weight"] (R, B): a weighted mean
        per run (`weighted_critic_loss`), the group's loss their sum."""
        weight = batch["low_weight"]
        with self.autocast():
            with torch.no_grad():
                next_action, next_log_prob, _, _ = self.sample_policy(batch, "next_obs")
                next_q = self.critic_target(batch["next_obs"], next_action).float()
                target = soft_bellman_target(
                    batch["reward"], batch["terminated"], next_q, next_log_prob.float(), self.alpha, self.cfg.gamma
                )
            q = self.critic(batch["obs"], batch["action"]).float()  # (R, heads, B)
            loss_q = weighted_critic_loss(q, target, weight)
        self.critic_opt.zero_grad(set_to_none=True)
        loss_q.sum().backward()
        self.critic_opt.step()
        q_mean = (q.detach().mean(1) * weight).sum(-1) / weight.sum(-1).clamp(min=1.0)
        return {"loss/critic": loss_q.detach(), "train/q": q_mean}

    def low_level_batch(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The batch with reward r_aux (+ w * r) and the low-level weights, (R, B); r_aux from each run's
        target high level at the window-start states."""
        option = self._options(batch)
        with torch.no_grad():
            q_start = self.high_q_target(batch["window_obs"]).min(dim=1).values
            r_aux = auxiliary_reward(q_start, option, self.high_alpha, self.haar.option_every)
        if self.haar.low_level_data == "own":
            weight = (option == self.low_option).float()
        else:
            weight = torch.ones_like(r_aux)
        reward = r_aux + self.haar.env_reward_weight * batch["reward"]
        return {**batch, "reward": reward, "low_weight": weight, "r_aux": r_aux}

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """For every run: the low level's SAC update on the auxiliary reward, then the
        high level's step. Detached (R,) tensors, entry r = run r's value."""
        low = self.low_level_batch(batch)
        info = super().update(low)  # critic (weighted), actor + temperature, target critics
        weight = low["low_weight"]
        info["haar/r_aux"] = low["r_aux"].mean(-1)
        info["haar/r_aux_low"] = (low["r_aux"] * weight).sum(-1) / weight.sum(-1).clamp(min=1.0)
        info["haar/low_data_fraction"] = weight.mean(-1)
        info.update(self.high_step(batch))
        return info

    def high_step(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One Adam step on every run's high-level Q loss (the squared error to `high_level_target`, averaged
        over the batch, summed over heads: sac.critic_loss's form), one on its temperature, then Polyak."""
        option = self._options(batch)  # (R, B)
        alpha = self.high_alpha
        with torch.no_grad():
            q_next = self.high_q_target(batch["next_obs"]).min(dim=1).values  # (R, B, O)
            q_next_option = q_next.gather(-1, option.unsqueeze(-1)).squeeze(-1)
            target = high_level_target(batch["reward"], batch["terminated"], batch["window_end"], q_next_option,
                                       soft_value(q_next, alpha), self.cfg.gamma)
        q_all = self.high_q(batch["obs"])  # (R, heads, B, O)
        index = option[:, None, :, None].expand(-1, q_all.shape[1], -1, 1)
        q = q_all.gather(-1, index).squeeze(-1)  # (R, heads, B)
        loss_q = critic_loss(q, target)
        self.high_opt.zero_grad(set_to_none=True)
        loss_q.sum().backward()
        self.high_opt.step()
        log_pi = option_log_policy(q_all.detach().min(dim=1).values, alpha)  # (R, B, O)
        loss_alpha = high_temperature_loss(self.high_log_alpha[:, :, None], log_pi, self.high_target_entropy)
        if self.haar.high_learn_temperature:
            self.high_alpha_opt.zero_grad(set_to_none=True)
            loss_alpha.sum().backward()
            self.high_alpha_opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(self._high_target_params, self._high_params, self.cfg.tau)
            k = self.num_options
            stored = nn.functional.one_hot(option, k).float().mean(1)  # (R, O)
            greedy = nn.functional.one_hot(log_pi.argmax(-1), k).float().mean(1)
            entropy = -(log_pi.exp() * log_pi).sum(-1).mean(-1)
        info = {f"haar/option/{name}": stored[:, i] for i, name in enumerate(self.option_names)}
        info.update({f"haar/greedy/{name}": greedy[:, i] for i, name in enumerate(self.option_names)})
        info.update({"loss/high_q": loss_q.detach(), "loss/high_alpha": loss_alpha.detach(),
                     "haar/high_alpha": alpha[:, 0, 0], "haar/high_entropy": entropy,
                     "haar/high_q": q.detach().mean(dim=(1, 2))})
        return info

    # -- evaluation and export --------------------------------------------------------------------------
    def eval_policy(self, run: int) -> HierarchicalPolicy:
        """The hierarchy over run `run`: greedy options from its high-level Q, deterministic actions of the
        sources or of its actor (copies of its slices, as the exported actor)."""
        return HierarchicalPolicy(_RunHierarchy(self, run))

    def policy_card(self) -> dict:
        return _policy_card(self.haar, self.option_names)

    # -- per-run state ------------------------------------------------------------------------------------
    def collection_state(self, run: int) -> dict[str, Any]:
        """Run `run`'s option windows, (N, ...) each (empty before its first step) (the one-run learner's keys)."""
        empty = torch.empty(0)
        if self.options is None:
            return {"haar_options": empty.long(), "haar_countdown": empty.long(), "haar_window_obs": empty}
        return {"haar_options": self.options[run].cpu().clone(), "haar_countdown": self.countdown[run].cpu().clone(),
                "haar_window_obs": self.window_obs[run].cpu().clone()}

    def load_collection_states(self, states: list[dict[str, Any]]) -> None:
        started = {bool(s["haar_options"].numel()) for s in states}
        if len(started) > 1:
            raise ValueError("some runs were saved with option windows and some without")
        if started == {True}:
            self.options = torch.stack([s["haar_options"] for s in states]).to(self.device).long()
            self.countdown = torch.stack([s["haar_countdown"] for s in states]).to(self.device).long()
            self.window_obs = torch.stack([s["haar_window_obs"] for s in states]).to(self.device).float()
        else:
            self.options = self.countdown = self.window_obs = None


class _RunHierarchy:
    """What `HierarchicalPolicy` reads of a learner, for run `run` of a GroupHAAR: its high-level Q (heads,
    B, O), its actor (the exported copy), the shared sources and settings."""

    def __init__(self, learner: GroupHAAR, run: int):
        self.high_q = learner.high_q.run_q(run)
        self.actor = learner.export_actor(run)
        self.sources, self.haar, self.device = learner.sources, learner.haar, learner.device


def build(cfg: TrainConfig, seeds: list[int], obs_dim: int, act_dim: int,
                  sources: list[SourcePolicy]) -> GroupHAAR:
    """The registry's stacked factory (cuprl.registry's `stacked`): the runs of `seeds` in one GroupHAAR."""
    return GroupHAAR(seeds, obs_dim, act_dim, cfg.sac, cfg.haar, sources, cfg.device)


def _policy_card(cfg: HAARConfig, option_names: list[str]) -> dict:
    """The exported policy card's HAAR entry (the same on both paths)."""
    return {"haar": {
        "exported": "the trainable low-level policy alone; the card's eval numbers are the hierarchy's "
                    "(high-level option choice over the sources and this policy)",
        "option_every": cfg.option_every,
        "option_names": option_names,
    }}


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
    "GroupHAAR",
    "HierarchicalPolicy",
    "StackedOptionQ",
    "auxiliary_reward",
    "build",
    "high_level_target",
    "high_temperature_loss",
    "option_log_policy",
    "soft_value",
    "weighted_critic_loss",
]
