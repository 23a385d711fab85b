"""PTF, the Policy Transfer Framework (Yang, Hao, Meng et al., IJCAI 2020), on the SAC learner: an option
network (Q_Omega, termination beta) picks which source the target policy imitates; the actor loss gains
f(t) * KL(pi_o || pi) with a decaying f. The exported policy is the plain target actor.

The learner is `GroupPTF`, for R seeds stacked on `GroupSAC` (cuprl.learners.grouped, the group trainer;
`--seed N` is the group of one): the option network too has the run axis first, every run keeps its own
option generator and active options, and every loss is one per run. The pure functions below take an
optional leading run axis.

Equations, defaults and every deviation from the paper and the authors' code (deviation numbers below
refer to it): docs/baselines.md, "PTF".
"""

from __future__ import annotations

import copy
import math
from typing import Any

import torch
from torch import nn

from cuprl.config import PTFConfig, SACConfig, TrainConfig
from cuprl.envs.pool import derive_seed
from cuprl.errors import CuprlError
from cuprl.learners.cup import gaussian_kl
from cuprl.learners.grouped import GroupSAC, source_distributions
from cuprl.policies.stacked import StackedLinear, _stack
from cuprl.sources.base import SourcePolicy

PTF_TAG = 7  # derive_seed tag of the option generator (the loop uses 1-4)
PTF_INIT_TAG = 12
"""derive_seed tag of a stacked run's option-network initialisation (its SAC networks: grouped.INIT_TAG)"""


# ----- the paper's pieces ------------------------------------------------------------------------
def intra_option_target(
    reward: torch.Tensor,
    terminated: torch.Tensor,
    q_next_target: torch.Tensor,
    beta_next: torch.Tensor,
    gamma: float,
    q_next_online: torch.Tensor | None = None,
) -> torch.Tensor:
    """y(s, a, s', o) = r + gamma * (1 - terminated) * [(1 - beta(s',o)) Qbar(s',o) + beta(s',o) * best(s')]
    for every option o at once, (B, K).

    best(s') = max_o' Qbar(s', o'), or with `q_next_online` Qbar(s', argmax_o' Q(s', o')) (the authors'
    double-Q form). reward, terminated: (B,); q_next_target, beta_next, q_next_online: (B, K); stacked runs
    put a run axis first on all of them.
    """
    if q_next_online is None:
        best = q_next_target.max(dim=-1).values
    else:
        best = q_next_target.gather(-1, q_next_online.argmax(dim=-1, keepdim=True)).squeeze(-1)
    u = (1.0 - beta_next) * q_next_target + beta_next * best.unsqueeze(-1)
    return reward.unsqueeze(-1) + gamma * (1.0 - terminated).unsqueeze(-1) * u


def option_q_loss(q: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """L_Omega: squared error summed over the options consistent with the action (mask), mean over the batch.
    q, target, mask ([runs,] B, K): one loss per run (a scalar without the run axis)."""
    return (mask * (target.detach() - q).pow(2)).sum(-1).mean(dim=-1)


def adaptive_xi(q_next: torch.Tensor) -> torch.Tensor:
    """The authors' default termination margin: 0.8 * (best - second best option value), (B,); 0 for K = 1."""
    if q_next.shape[-1] < 2:
        return torch.zeros(q_next.shape[:-1], device=q_next.device, dtype=q_next.dtype)
    top = q_next.topk(2, dim=-1).values
    return 0.8 * (top[..., 0] - top[..., 1])


def termination_loss(
    beta_active: torch.Tensor, q_active: torch.Tensor, q_best: torch.Tensor, xi: torch.Tensor | float,
    not_done: torch.Tensor,
) -> torch.Tensor:
    """E[beta(s', o) * (Q(s', o) - max_o' Q(s', o') + xi)], the advantage detached: terminating grows
    where the active option is worse than the best by more than xi, and shrinks otherwise. Inputs ([runs,] B):
    one loss per run (a scalar without the run axis)."""
    advantage = (q_active - q_best + xi).detach()
    return (beta_active * advantage * not_done).mean(dim=-1)


def consistent_options(
    action: torch.Tensor, source_mean: torch.Tensor, source_log_std: torch.Tensor, active: torch.Tensor
) -> torch.Tensor:
    """(B, K) mask of the options intra-option learning updates for (s, a): the active one, and every
    source whose mean +- one std contains the action in every dimension (in pre-tanh terms:
    tanh(m - s) <= a <= tanh(m + s)). action (B, A) in [-1, 1]; source_* (B, K, A); active (B,) long; stacked
    runs put a run axis first on all of them."""
    std = source_log_std.exp()
    lo, hi = torch.tanh(source_mean - std), torch.tanh(source_mean + std)
    a = action.unsqueeze(-2)
    inside = ((a >= lo) & (a <= hi)).all(dim=-1)
    one_hot = nn.functional.one_hot(active, source_mean.shape[-2]).bool()
    return (inside | one_hot).float()


def option_epsilon(env_step: int, cfg: PTFConfig) -> float:
    """Exploration probability of the option choice: eps_start until option_start, then linear to eps_end."""
    if cfg.eps_anneal_steps <= 0:
        frac = 1.0 if env_step >= cfg.option_start else 0.0
    else:
        frac = min(max((env_step - cfg.option_start) / cfg.eps_anneal_steps, 0.0), 1.0)
    return cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)


def imitation_weight(env_step: int, c1: float, c3: float) -> float:
    """f(t) = c1 * (0.5 + 0.5 * tanh(3 - c3 * t)): about c1 at first, c1 / 2 at t = 3 / c3, then to 0."""
    return c1 * (0.5 + 0.5 * math.tanh(3.0 - c3 * env_step))


# ----- the learner (R seeds stacked: cuprl.learners.grouped) ------------------------------------------------
class StackedOptionNetwork(nn.Module):
    """R runs' `OptionNetwork`s stacked along a leading run axis: obs (R, B, D) -> (Q (R, B, K), beta (R, B, K)).
    The authors' layout (ReLU6 trunk, two heads) and init (N(0, 0.01) weights, zero biases), run r's slice
    drawn from generators[r] alone, so a run starts from the same option network in any group."""

    def __init__(self, runs: int, obs_dim: int, num_options: int, hidden: tuple[int, ...],
                 generators: list[torch.Generator]):
        super().__init__()
        scratch = [torch.Generator() for _ in range(runs)]  # StackedLinear's uniform init, overwritten below
        self.trunk = _stack((runs,), (obs_dim, *hidden), scratch)
        self.q_head = StackedLinear((runs,), hidden[-1], num_options, scratch)
        self.beta_head = StackedLinear((runs,), hidden[-1], num_options, scratch)
        with torch.no_grad():
            for run, gen in enumerate(generators):
                for layer in (*self.trunk, self.q_head, self.beta_head):
                    layer.weight[run].normal_(0.0, 0.01, generator=gen)
                    layer.bias[run].zero_()

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(Q (R, B, K), beta (R, B, K) in (0, 1)), as `OptionNetwork.forward` per run."""
        h = obs
        for layer in self.trunk:
            h = nn.functional.relu6(layer(h))
        return self.q_head(h), torch.sigmoid(self.beta_head(h))


def _clip_per_run(params: list[torch.Tensor], max_norm: float) -> None:
    """`_clip_per_tensor` on stacked parameters: tf.clip_by_norm on each run's slice of each gradient tensor
    (a norm over the whole stacked tensor would let one run's gradient shrink another's). Each slice's norm
    is computed alone, so its bits do not depend on the group; no host sync (no `if` on a tensor)."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return
    runs = grads[0].shape[0]
    norms = torch._foreach_norm([g[r] for g in grads for r in range(runs)])
    for i, g in enumerate(grads):
        norm = torch.stack(norms[i * runs:(i + 1) * runs])
        scale = torch.where(norm > max_norm, max_norm / norm, torch.ones_like(norm))  # x 1.0 is exact
        g.mul_(scale.view(runs, *(1,) * (g.dim() - 1)))


class GroupPTF(GroupSAC):
    """PTF for stacked runs: the option network, its target copy, both option optimisers,
    the option generator and the active options of the env copies are per run; the sources are shared.

    Run r's random draws come from its own generators only: SAC's noise (`generators`, grouped.NOISE_TAG)
    and the option choice (`option_rngs`, seeded derive_seed(seed, PTF_TAG) as the one-run learner's, CPU,
    drawn in the one-run learner's order); its option network is initialised from derive_seed(seed, PTF_INIT_TAG)."""

    observes_steps = True
    module_names = (*GroupSAC.module_names, "option_net", "option_target")
    optimizer_names = (*GroupSAC.optimizer_names, "option_q_opt", "option_beta_opt")  # names in optimizer_lrs
    generator_names = {**GroupSAC.generator_names, "ptf_rng": "option_rngs"}

    def __init__(self, seeds: list[int], obs_dim: int, act_dim: int, sac_cfg: SACConfig, ptf_cfg: PTFConfig,
                 sources: list[SourcePolicy], device: str | torch.device = "cpu"):
        super().__init__(seeds, obs_dim, act_dim, sac_cfg, device)
        if not sources:
            raise CuprlError("PTF needs at least one source policy (--sources)")
        _validate(ptf_cfg)
        self.ptf, self.sources = ptf_cfg, list(sources)
        self.option_names = [s.name for s in self.sources]
        init = [torch.Generator().manual_seed(derive_seed(s, PTF_INIT_TAG)) for s in self.seeds]
        self.option_net = StackedOptionNetwork(self.runs, obs_dim, len(self.sources), tuple(ptf_cfg.option_hidden),
                                               init).to(self.device)
        self.option_target = copy.deepcopy(self.option_net).requires_grad_(False)
        self._option_params = list(self.option_net.parameters())
        self.option_q_opt = torch.optim.Adam(self._option_params, lr=ptf_cfg.option_lr, foreach=True)
        self.option_beta_opt = torch.optim.Adam(self._option_params, lr=ptf_cfg.termination_lr, foreach=True)
        self.option_updates = 0
        self.options: torch.Tensor | None = None  # (R, N): the active option of each run's env copies (lazily)
        self.option_rngs = [torch.Generator().manual_seed(derive_seed(s, PTF_TAG)) for s in self.seeds]

    # -- collection --------------------------------------------------------------------------------
    def extra_fields(self) -> dict[str, tuple[int, ...]]:
        k, a = len(self.sources), self.act_dim
        return {"source_mean": (k, a), "source_log_std": (k, a), "option": ()}

    def source_outputs(self, obs: torch.Tensor) -> dict[str, torch.Tensor]:
        return source_distributions(self.sources, obs)  # run by run, as CUP's

    def epsilon(self) -> float:
        return option_epsilon(self.env_step, self.ptf)

    def _draw(self, fn) -> torch.Tensor:
        """(R, ...) from `fn(generator)` of every run's option generator, on the learner's device."""
        return torch.stack([fn(g) for g in self.option_rngs]).to(self.device)

    @torch.no_grad()
    def choose_options(self, obs: torch.Tensor) -> torch.Tensor:
        """Epsilon-greedy over Q_Omega(s, .) per run, (R, N) for obs (R, N, D): each run draws from its own
        generator one uniform and one option index per env copy (both draws always, so each generator advances the
        same way whatever the values and whatever the other runs do)."""
        n, k = obs.shape[1], len(self.sources)
        q, _ = self.option_net(obs)
        explore = self._draw(lambda g: torch.rand(n, generator=g)) < self.epsilon()
        random = self._draw(lambda g: torch.randint(k, (n,), generator=g))
        return torch.where(explore, random, q.argmax(dim=-1))

    @torch.no_grad()
    def observe_step(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor, new_obs: torch.Tensor,
                     done: torch.Tensor, policy_acted: bool) -> dict[str, torch.Tensor]:
        """For every run at once (all (R, N, ...)): store the active option, terminate
        it at s' with probability beta(s', o) (or at an episode's end) and choose anew epsilon-greedily there."""
        if self.options is None or self.options.shape[1] != obs.shape[1]:
            self.options = self.choose_options(obs)  # the first episodes' initial options
        active = self.options
        _, beta = self.option_net(next_obs)
        beta_active = beta.gather(-1, active.unsqueeze(-1)).squeeze(-1)
        terminate = self._draw(lambda g: torch.rand(obs.shape[1], generator=g)) < beta_active
        fresh = self.choose_options(new_obs)  # new_obs is the reset obs where done, else s'
        self.options = torch.where(done.to(self.device).bool() | terminate, fresh, active)
        return {"option": active.float()}

    # -- the imitation term in the actor loss ------------------------------------------------------
    def index_fields(self) -> dict[str, int]:
        return {"option": len(self.sources)}

    def stored_options(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The batch's stored active options as indices, (R, B)."""
        return batch["option"].long()

    def imitated_option(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        if self.ptf.imitation_option == "greedy":
            with torch.no_grad():
                return self.option_net(batch["obs"])[0].argmax(dim=-1)
        return self.stored_options(batch)

    def actor_regularizer(self, batch, mean, log_std) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """f(t) * KL(pi_o || pi) per run, (R,), o the imitated option."""
        option = self.imitated_option(batch)
        index = option[..., None, None].expand(*option.shape, 1, self.act_dim)
        src_mean = batch["source_mean"].gather(-2, index).squeeze(-2)
        src_log_std = batch["source_log_std"].gather(-2, index).squeeze(-2)
        kl = gaussian_kl(src_mean, src_log_std, mean, log_std)  # (R, B): KL(pi_o || pi)
        weight = imitation_weight(self.env_step, self.ptf.c1, self.ptf.c3)
        info = {"ptf/kl": kl.detach().mean(dim=-1),
                "ptf/imitation_weight": torch.full((self.runs,), weight, device=self.device)}
        return weight * kl.mean(dim=-1), info

    # -- the option network ------------------------------------------------------------------------
    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        info = super().update(batch)
        info.update(self.option_step(batch))
        return info

    def option_step(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """For every run: termination step, then intra-option Q step, on the first
        option_batch_size rows of each run's batch, from option_start; every logged value (R,)."""
        k = len(self.sources)
        stored = nn.functional.one_hot(self.stored_options(batch), k).float().mean(dim=1)
        info = {f"ptf/option/{name}": stored[:, i] for i, name in enumerate(self.option_names)}
        info["ptf/epsilon"] = torch.full((self.runs,), self.epsilon(), device=self.device)
        zero = torch.zeros(self.runs, device=self.device)
        if self.env_step < self.ptf.option_start:  # the same keys every update, so interval means stay fair
            info.update({f"ptf/greedy/{name}": zero for name in self.option_names})
            info.update({"loss/option_q": zero, "loss/termination": zero, "ptf/beta": zero, "ptf/consistent": zero,
                         "ptf/option_active": zero})
            return info
        n = min(self.ptf.option_batch_size, batch["obs"].shape[1])
        b = {key: v[:, :n] for key, v in batch.items()}
        option = self.stored_options(b)
        not_done = 1.0 - b["terminated"]
        if self.option_updates % self.ptf.target_update_every == 0:  # the runs update in lockstep
            self.option_target.load_state_dict(self.option_net.state_dict())

        def at_option(t: torch.Tensor) -> torch.Tensor:  # (R, n, K) -> (R, n): the stored option's entry
            return t.gather(-1, option.unsqueeze(-1)).squeeze(-1)

        # termination: beta(s', o) * (Q(s', o) - max_o' Q(s', o') + xi), advantage detached
        q_next, beta_next = self.option_net(b["next_obs"])
        q_next = q_next.detach()
        beta_active = at_option(beta_next)
        xi = adaptive_xi(q_next) if self.ptf.xi is None else self.ptf.xi
        loss_beta = termination_loss(beta_active, at_option(q_next), q_next.max(dim=-1).values, xi, not_done)
        self.option_beta_opt.zero_grad(set_to_none=True)
        loss_beta.sum().backward()  # the runs' parameters are disjoint: run r's gradient is its own loss's
        _clip_per_run(self._option_params, self.ptf.grad_clip)
        self.option_beta_opt.step()

        # intra-option Q-learning on every option consistent with the executed action
        with torch.no_grad():
            q_next_online, beta_next = self.option_net(b["next_obs"])
            q_next_target, _ = self.option_target(b["next_obs"])
            target = intra_option_target(
                b["reward"], b["terminated"], q_next_target, beta_next, self.cfg.gamma,
                q_next_online if self.ptf.double_q else None,
            )
            mask = consistent_options(b["action"], b["source_mean"], b["source_log_std"], option)
        q, _ = self.option_net(b["obs"])
        loss_q = option_q_loss(q, target, mask)
        self.option_q_opt.zero_grad(set_to_none=True)
        loss_q.sum().backward()
        _clip_per_run(self._option_params, self.ptf.grad_clip)
        self.option_q_opt.step()
        self.option_updates += 1

        with torch.no_grad():
            greedy = nn.functional.one_hot(q.argmax(dim=-1), k).float().mean(dim=1)
        info.update({f"ptf/greedy/{name}": greedy[:, i] for i, name in enumerate(self.option_names)})
        info.update({
            "loss/option_q": loss_q.detach(),
            "loss/termination": loss_beta.detach(),
            "ptf/beta": beta_active.detach().mean(dim=-1),
            "ptf/consistent": mask.sum(-1).mean(dim=-1),
            "ptf/option_active": torch.ones(self.runs, device=self.device),
        })
        return info

    # -- per-run state -----------------------------------------------------------------------------
    def collection_state(self, run: int) -> dict[str, Any]:
        """Run `run`'s active options, (N,) (empty before its first step), under the one-run learner's key."""
        options = self.options[run].detach().cpu().clone() if self.options is not None \
            else torch.empty(0, dtype=torch.long)
        return {"ptf_options": options}

    def load_collection_states(self, states: list[dict[str, Any]]) -> None:
        options = [s["ptf_options"] for s in states]
        if all(o.numel() == 0 for o in options):
            self.options = None
        elif any(o.numel() == 0 for o in options):
            raise ValueError("some runs were saved before their first env step and some after")
        else:
            self.options = torch.stack(options).to(self.device).long()

    def run_state(self, run: int) -> dict[str, Any]:
        state = super().run_state(run)
        state["option_updates"] = self.option_updates
        return state

    def load_run_states(self, states: list[dict[str, Any]]) -> None:
        counts = {int(s["option_updates"]) for s in states}
        if len(counts) > 1:
            raise ValueError(f"the runs were saved at different option-update counts {sorted(counts)}")
        super().load_run_states(states)
        self.option_updates = counts.pop()


def build(cfg: TrainConfig, seeds: list[int], obs_dim: int, act_dim: int,
                  sources: list[SourcePolicy]) -> GroupPTF:
    """The registry's stacked factory (cuprl.registry): `build` for the runs of `seeds`."""
    return GroupPTF(seeds, obs_dim, act_dim, cfg.sac, cfg.ptf, sources, cfg.device)


def _validate(cfg: PTFConfig) -> None:
    """One-line errors for PTF settings no run can use."""
    checks = [
        (cfg.option_batch_size > 0, f"--ptf.option-batch-size must be positive, got {cfg.option_batch_size}"),
        (cfg.target_update_every > 0, f"--ptf.target-update-every must be positive, got {cfg.target_update_every}"),
        (0.0 <= cfg.eps_start <= 1.0 and 0.0 <= cfg.eps_end <= 1.0, "--ptf.eps-start/--ptf.eps-end must be in [0, 1]"),
        (cfg.eps_anneal_steps >= 0 and cfg.option_start >= 0, "--ptf.eps-anneal-steps/--ptf.option-start must be >= 0"),
        (cfg.c1 >= 0.0 and cfg.c3 >= 0.0, "--ptf.c1 and --ptf.c3 must be >= 0"),
        (cfg.grad_clip > 0.0, f"--ptf.grad-clip must be positive, got {cfg.grad_clip}"),
        (len(cfg.option_hidden) > 0 and all(h > 0 for h in cfg.option_hidden), "--ptf.option-hidden needs widths > 0"),
    ]
    for ok, msg in checks:
        if not ok:
            raise CuprlError(msg)


__all__ = [
    "GroupPTF",
    "StackedOptionNetwork",
    "adaptive_xi",
    "build",
    "consistent_options",
    "imitation_weight",
    "intra_option_target",
    "option_epsilon",
    "option_q_loss",
    "termination_loss",
]
