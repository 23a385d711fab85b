"""The learners of every off-policy method: SAC (`GroupSAC`) and CUP (`GroupCUP`) here, the baselines on
`GroupSAC` in their own modules. R runs at once: the networks of R seeds stacked along a leading run axis (one
batched matmul per layer, one optimiser step for all runs), each run with its own noise generator; R = 1 is
`--seed N`.

The runs of a group differ only in their seed. Everything is per run: parameters, Adam moments, the
temperature, the noise stream, and (in the trainer, cuprl.training.group) env copies, replay buffer,
evaluation and checkpoints. The losses are the pure functions of `cuprl.learners.sac` and
`cuprl.learners.cup`, evaluated with the run axis first, one loss per run; their sum is differentiated,
so run r's gradient is exactly that of its own loss (the parameters of different runs are disjoint).
Adam is elementwise, so one Adam over stacked tensors is R Adams.

Run r's state (`run_state(r)`) is its slice of every tensor, the same whatever the group size: a seed
trained in a group of 6 is checkpointed exactly as the one-run group `--seed N` would checkpoint it, and
either can resume the other's run directory. The hooks the group trainer calls: `cuprl.learners.contract`.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from cuprl.config import CUPConfig, SACConfig
from cuprl.envs.pool import derive_seed
from cuprl.learners.cup import TARGET, authors_kl, candidate_scores, gaussian_kl, regularization_weight, select_guidance
from cuprl.learners.sac import critic_loss, sac_actor_loss, soft_bellman_target, temperature_loss
from cuprl.policies.networks import actor_policy, sample_tanh_gaussian
from cuprl.policies.stacked import StackedActor, StackedQ, stacked_randn
from cuprl.precision import auto_precision
from cuprl.sources.base import SourcePolicy

INIT_TAG, NOISE_TAG = 9, 10
"""derive_seed tags of a run's network initialisation and of its policy / scoring noise"""

_MODULES = ("actor", "critic", "critic_target")
_OPTIMIZERS = ("actor_opt", "critic_opt", "alpha_opt")


@torch.no_grad()
def source_distributions(sources: list[SourcePolicy], obs: torch.Tensor) -> dict[str, torch.Tensor]:
    """Every source's pre-tanh mean and log-std at every run's observations obs (R, N, D): "source_mean" and
    "source_log_std", (R, N, n, A) each, what CUP, PTF and HAAR store with every transition. Queried run by run:
    a matrix product's last bits depend on its row count, and a run's stored source outputs must not depend on
    the size of its group (18 small calls instead of 3 at 6 runs: a few percent of an iteration)."""
    means, log_stds = [], []
    for run_obs in obs:
        outs = [s.distribution(run_obs) for s in sources]
        means.append(torch.stack([m for m, _ in outs], dim=1))
        log_stds.append(torch.stack([ls for _, ls in outs], dim=1))
    return {"source_mean": torch.stack(means), "source_log_std": torch.stack(log_stds)}


def random_batch(learner: GroupSAC, batch: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
    """A random (R, batch, ...) replay batch with every field the learner's update reads (its extra fields
    too), nothing terminated: what timing probes feed an update (the values do not matter, the shapes do)."""
    shapes = {"obs": (learner.obs_dim,), "action": (learner.act_dim,), "reward": (), "next_obs": (learner.obs_dim,),
              "terminated": (), **learner.extra_fields()}
    index = learner.index_fields()
    b = {k: (torch.randint(index[k], (learner.runs, batch, *s), generator=generator).float() if k in index
             else torch.randn(learner.runs, batch, *s, generator=generator)).to(learner.device)
         for k, s in shapes.items()}
    b["terminated"].zero_()
    return b


class GroupSAC:
    """SAC (paper Eq. 3: twin critics, clipped double-Q target, learned temperature) for the runs of `seeds`,
    stacked. Batches are (R, B, ...)."""

    def __init__(self, seeds: list[int], obs_dim: int, act_dim: int, cfg: SACConfig,
                 device: str | torch.device = "cpu"):
        self.seeds, self.runs = list(seeds), len(seeds)
        self.cfg, self.device = cfg, torch.device(device)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        init = [torch.Generator().manual_seed(derive_seed(s, INIT_TAG)) for s in self.seeds]
        self.generators = [torch.Generator(device=self.device).manual_seed(derive_seed(s, NOISE_TAG))
                           for s in self.seeds]
        self.actor = StackedActor(self.runs, obs_dim, act_dim, cfg.hidden, cfg.log_std_min, cfg.log_std_max,
                                  init).to(self.device)
        self.critic = StackedQ(self.runs, obs_dim, act_dim, cfg.hidden, init).to(self.device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self._critic_params = list(self.critic.parameters())
        self._critic_target_params = list(self.critic_target.parameters())
        self.log_alpha = torch.full((self.runs, 1), math.log(cfg.init_temperature), device=self.device,
                                    requires_grad=True)
        self.target_entropy = float(-act_dim if cfg.target_entropy is None else cfg.target_entropy)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr, foreach=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr, foreach=True)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.alpha_lr, foreach=True)
        self.precision = cfg.precision
        if self.precision == "auto":  # built directly (the trainer resolves it first): cuprl.precision
            self.precision, _ = auto_precision("update", self.device, obs_dim + act_dim, cfg.hidden, cfg.batch_size)
        self.num_updates = 0
        self.env_step = 0
        self.sources: list[SourcePolicy] = []

    @property
    def alpha(self) -> torch.Tensor:
        """(R, 1): each run's temperature, broadcast over its batch."""
        return self.log_alpha.detach().exp()

    def autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16")

    # -- collection ------------------------------------------------------------------------------
    @property
    def uses_sources(self) -> bool:
        return bool(self.sources)

    def extra_fields(self) -> dict[str, tuple[int, ...]]:
        return {}

    def index_fields(self) -> dict[str, int]:
        """Extra fields that hold an index (stored as floats), name -> the number of values it takes (PTF's and
        HAAR's active option): a probe's random batch (`random_batch`) draws them in range. SAC: none."""
        return {}

    def source_outputs(self, obs: torch.Tensor) -> dict[str, torch.Tensor]:
        """obs (R, N, D) -> fields (R, N, ...) stored with each run's transitions. SAC: none."""
        return {}

    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        """(R, N, A) actions at obs (R, N, D): samples from each run's own generator, or tanh(mean)."""
        return self.policy_action(*self.actor(obs), deterministic)

    def policy_action(self, mean: torch.Tensor, log_std: torch.Tensor, deterministic: bool) -> torch.Tensor:
        """tanh(mean), or a sample of the tanh-Gaussian with run r's noise from run r's generator, (R, N, A)."""
        if deterministic:
            return torch.tanh(mean)
        eps = stacked_randn(tuple(mean.shape[1:]), self.generators, self.device)
        return sample_tanh_gaussian(mean, log_std, noise=eps)[0]

    def behaviour_action(self, obs: torch.Tensor, extras: dict[str, torch.Tensor],
                         rngs: list[np.random.Generator]) -> torch.Tensor:
        """The executed actions after the warm-up, (R, N, A); `rngs` are the runs' action generators."""
        return self.act(obs)

    observes_steps = False
    """True when `observe_step` stores fields or keeps collection state (the trainer skips it otherwise)"""

    def observe_step(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor, new_obs: torch.Tensor,
                     done: torch.Tensor, policy_acted: bool) -> dict[str, torch.Tensor]:
        """After every run's env step, before the transitions are stored (all (R, N, ...)): fields stored
        with them; may advance collection state (cuprl.learners.contract). SAC: nothing."""
        return {}

    def eval_policy(self, run: int) -> Callable[[np.ndarray], np.ndarray]:
        return actor_policy(self.export_actor(run), self.device)

    def export_actor(self, run: int) -> torch.nn.Module:
        """Run `run`'s policy as the module exported to policy.safetensors (a plain TanhGaussianActor)."""
        return self.actor.run_actor(run)

    def policy_card(self) -> dict:
        return {}

    # -- one gradient step for every run -----------------------------------------------------------
    def sample_policy(self, batch: dict[str, torch.Tensor], key: str):
        return self.actor.sample(batch[key], self.generators)

    def actor_regularizer(self, batch, mean, log_std) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Extra actor-loss term per run, (R,), and its logged values. SAC: none."""
        return torch.zeros(self.runs, device=self.device), {}

    def actor_info(self, batch, mean, log_std) -> dict[str, torch.Tensor]:
        """Logged (R,) values after the actor and temperature steps, given the actor's detached (mean, log_std)
        from before the step (MULTIPOLAR: its weights and residual). SAC: nothing."""
        return {}

    def critic_step(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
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
        loss_q.sum().backward()
        self.critic_opt.step()
        return {"loss/critic": loss_q.detach(), "train/q": q.detach().mean(dim=(-2, -1))}

    def actor_step(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        obs, alpha = batch["obs"], self.alpha
        for p in self._critic_params:  # the actor loss must not write critic gradients
            p.requires_grad_(False)
        try:
            with self.autocast():
                new_action, log_prob, mean, log_std = self.sample_policy(batch, "obs")
                log_prob = log_prob.float()
                loss_pi = sac_actor_loss(log_prob, self.critic(obs, new_action).float(), alpha)
                reg, info = self.actor_regularizer(batch, mean.float(), log_std.float())
            self.actor_opt.zero_grad(set_to_none=True)
            (loss_pi + reg).sum().backward()
            self.actor_opt.step()
        finally:
            for p in self._critic_params:
                p.requires_grad_(True)
        loss_alpha = temperature_loss(self.log_alpha, log_prob, self.target_entropy)
        self.alpha_opt.zero_grad(set_to_none=True)
        loss_alpha.sum().backward()
        self.alpha_opt.step()
        return {"loss/actor": loss_pi.detach(), "loss/alpha": loss_alpha.detach(), "train/alpha": alpha[:, 0],
                "train/entropy": -log_prob.detach().mean(dim=-1), **info,
                **self.actor_info(batch, mean.detach().float(), log_std.detach().float())}

    @torch.no_grad()
    def target_step(self) -> None:
        torch._foreach_lerp_(self._critic_target_params, self._critic_params, self.cfg.tau)

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Critic, then actor (+ regulariser) and temperature, then target critics, for every run.
        Returns detached (R,) tensors, entry r = run r's value."""
        info = self.critic_step(batch)
        info.update(self.actor_step(batch))
        self.target_step()
        self.num_updates += 1
        return info

    # -- per-run state ------------------------------------------------------------------------------
    module_names: tuple[str, ...] = _MODULES
    """the stacked modules a run's state holds its slice of (a method adds its own networks)"""
    optimizer_names: tuple[str, ...] = _OPTIMIZERS
    """the optimisers over stacked parameters (their moments have the run axis)"""
    run_tensor_names: tuple[str, ...] = ("log_alpha",)
    """plain tensors with a leading run axis (temperatures)"""
    generator_names: dict[str, str] = {"noise_generator": "generators"}
    """state key -> the attribute holding one generator per run"""

    def run_state(self, run: int) -> dict[str, Any]:
        """Run `run`'s slice of every tensor (the same whatever the group size), its generators, its
        collection state and the shared counters."""
        state: dict[str, Any] = {k: {n: t[run].clone() for n, t in getattr(self, k).state_dict().items()}
                                 for k in self.module_names}
        for k in self.optimizer_names:
            opt = getattr(self, k).state_dict()
            state[k] = {"param_groups": opt["param_groups"],
                        "state": {i: {n: (t if t.dim() == 0 else t[run]).clone() for n, t in s.items()}
                                  for i, s in opt["state"].items()}}
        for k in self.run_tensor_names:
            state[k] = getattr(self, k).detach()[run].clone()
        for key, attr in self.generator_names.items():
            state[key] = getattr(self, attr)[run].get_state()
        state.update(self.collection_state(run))
        state["num_updates"] = self.num_updates
        state["layout"] = "stacked-v1"
        return state

    def collection_state(self, run: int) -> dict[str, Any]:
        """What run `run` carries between env steps besides its networks (PTF's and HAAR's active options),
        for its checkpoint. SAC and CUP: nothing."""
        return {}

    def load_collection_states(self, states: list[dict[str, Any]]) -> None:
        """Restore every run's `collection_state`, in run order."""

    def load_run_states(self, states: list[dict[str, Any]]) -> None:
        """Every run's `run_state`, in run order (runs saved alone or in any group)."""
        if len(states) != self.runs:
            raise ValueError(f"{len(states)} run states for a group of {self.runs}")
        if any(s.get("layout") != "stacked-v1" for s in states):
            raise ValueError("checkpoint of an older cuprl (single-run layout); resume it with that version")
        updates = {int(s["num_updates"]) for s in states}
        if len(updates) > 1:
            raise ValueError(f"the runs were saved at different update counts {sorted(updates)}")
        for k in self.module_names:
            getattr(self, k).load_state_dict({n: torch.stack([s[k][n] for s in states]) for n in states[0][k]})
        for k in self.optimizer_names:
            first, opt = states[0][k], getattr(self, k)
            # the configured learning rates stay (a resume may change them); the moments come from the runs
            opt.load_state_dict({"param_groups": opt.state_dict()["param_groups"], "state": {
                i: {n: (t if t.dim() == 0 else torch.stack([s[k]["state"][i][n] for s in states]))
                    for n, t in first["state"][i].items()}
                for i in first["state"]}})
        with torch.no_grad():
            for k in self.run_tensor_names:
                getattr(self, k).copy_(torch.stack([s[k] for s in states]))
        for key, attr in self.generator_names.items():
            for g, s in zip(getattr(self, attr), states, strict=True):
                g.set_state(s[key])
        self.load_collection_states(states)
        self.num_updates = updates.pop()


class GroupCUP(GroupSAC):
    """CUP (Eqs. 7, 11, 12) for stacked runs, on SAC's update; the sources are shared by every run.

    Before kl_start nothing is scored (as in the authors' code): the KL is off, so scoring would be thrown
    away. With `cup.preview_every` = N > 0 every N-th update still scores the batch for the selection columns
    only, with its own noise generator, so training is the same either way."""

    def __init__(self, seeds: list[int], obs_dim: int, act_dim: int, sac_cfg: SACConfig, cup_cfg: CUPConfig,
                 sources: list[SourcePolicy], device: str | torch.device = "cpu"):
        super().__init__(seeds, obs_dim, act_dim, sac_cfg, device)
        if not sources:
            raise ValueError("CUP needs at least one source policy")
        self.cup, self.sources = cup_cfg, list(sources)
        self.candidate_names = [s.name for s in self.sources] + [TARGET]
        self.score_precision = cup_cfg.score_precision
        if self.score_precision == "auto":
            rows = cup_cfg.num_samples * sac_cfg.batch_size * len(self.candidate_names)
            self.score_precision, _ = auto_precision("score", self.device, obs_dim + act_dim, sac_cfg.hidden, rows)

    def extra_fields(self) -> dict[str, tuple[int, ...]]:
        n, a = len(self.sources), self.act_dim
        return {"source_mean": (n, a), "source_log_std": (n, a)}

    def source_outputs(self, obs: torch.Tensor) -> dict[str, torch.Tensor]:
        return source_distributions(self.sources, obs)

    def guidance(self, obs, source_mean, source_log_std, target_mean, target_log_std,
                 noise: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Score every candidate, pick the guidance per state and weight it (Eqs. 7 and 12) for every run:
        obs (R, B, D), source_* (R, B, n, A),
        target_* (R, B, A). `noise` (k, R, B, C, A), else run r's from its own generator."""
        means = torch.cat([source_mean, target_mean.detach().unsqueeze(-2)], dim=-2)
        log_stds = torch.cat([source_log_std, target_log_std.detach().unsqueeze(-2)], dim=-2)
        dtype = torch.bfloat16 if self.score_precision == "bf16" else torch.float32
        if noise is None:
            noise = stacked_randn((self.cup.num_samples, *means.shape[1:]), self.generators, self.device).movedim(0, 1)

        def q_fn(o: torch.Tensor, a: torch.Tensor) -> torch.Tensor:  # (k, R, B, C, .) -> (heads, k, R, B, C)
            return self.critic_target.evaluate(o.movedim(1, 0), a.movedim(1, 0), dtype=dtype).movedim(0, 2)

        scores = candidate_scores(q_fn, obs, means, log_stds, self.alpha[:, :, None], self.cup.num_samples,
                                  self.cup.critic_reduce, self.cup.score_log_prob, noise=noise)  # (R, B, C)
        runs, batch, cands = scores.shape
        index, ea = select_guidance(scores.reshape(runs * batch, cands))
        weight = regularization_weight(ea, scores.reshape(-1, cands)[:, -1], self.cup.beta1, self.cup.beta2)
        rows = torch.arange(runs * batch, device=obs.device)
        pick = lambda t: t.reshape(runs * batch, cands, -1)[rows, index].reshape(runs, batch, -1)  # noqa: E731
        return {"index": index.reshape(runs, batch), "ea": ea.reshape(runs, batch),
                "weight": weight.reshape(runs, batch), "scores": scores,
                "mean": pick(means), "log_std": pick(log_stds)}

    def selection_info(self, g: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        select = torch.nn.functional.one_hot(g["index"], len(self.candidate_names)).float().mean(dim=1)
        info = {f"cup/select/{name}": select[:, i] for i, name in enumerate(self.candidate_names)}
        info.update({"cup/ea": g["ea"].mean(dim=1), "cup/weight": g["weight"].mean(dim=1)})
        return info

    def actor_regularizer(self, batch, mean, log_std):
        """beta_s * KL(pi_target || pi_guidance) per run, averaged over its batch (Eq. 11), from kl_start on."""
        zeros = torch.zeros(self.runs, device=self.device)
        if self.env_step < self.cup.kl_start:
            info = {"cup/active": zeros}
            every = self.cup.preview_every
            if every > 0 and self.num_updates % every == 0:  # its own noise: training is the same for any N
                gen = torch.Generator(device=self.device).manual_seed(self.num_updates)
                shape = (self.cup.num_samples, batch["obs"].shape[1], len(self.candidate_names), self.act_dim)
                # one draw for every run (the same noise whatever the group's size)
                noise = torch.randn(shape, generator=gen, device=self.device).unsqueeze(1).expand(
                    -1, self.runs, -1, -1, -1)
                g = self.guidance(batch["obs"], batch["source_mean"], batch["source_log_std"], mean, log_std, noise)
                info.update(self.selection_info(g))
            return zeros, info
        g = self.guidance(batch["obs"], batch["source_mean"], batch["source_log_std"], mean, log_std)
        if self.cup.kl_form == "exact":
            kl = gaussian_kl(mean, log_std, g["mean"], g["log_std"])
        else:
            kl = authors_kl(mean, log_std, g["mean"], g["log_std"], len(self.candidate_names))
        info = self.selection_info(g)
        info.update({"cup/kl": kl.detach().mean(dim=1), "cup/active": torch.ones(self.runs, device=self.device)})
        return (g["weight"] * kl).mean(dim=1), info

    @torch.no_grad()
    def behaviour_action(self, obs: torch.Tensor, extras: dict[str, torch.Tensor],
                         rngs: list[np.random.Generator]) -> torch.Tensor:
        """Guided exploration (`cup.guided_exploration` = P > 0, not in the paper), per run as
        each env copy acts with a guidance sample with probability P (one uniform of the run's action generator
        per copy), else with the policy's sample."""
        mean, log_std = self.actor(obs)
        eps = stacked_randn(tuple(mean.shape[1:]), self.generators, self.device)
        action, _ = sample_tanh_gaussian(mean, log_std, noise=eps)
        p = self.cup.guided_exploration
        if p <= 0:
            return action
        guided = torch.as_tensor(np.stack([rng.random(obs.shape[1]) < p for rng in rngs]), device=self.device)
        # every run scores even when none of its copies is guided this step: each run's
        # noise stream must not depend on the other runs of its group
        g = self.guidance(obs, extras["source_mean"], extras["source_log_std"], mean, log_std)
        noise = stacked_randn(tuple(g["mean"].shape[1:]), self.generators, self.device)
        return torch.where(guided[..., None], torch.tanh(g["mean"] + g["log_std"].exp() * noise), action)


def build_sac(cfg: Any, seeds: list[int], obs_dim: int, act_dim: int, sources: list[SourcePolicy]) -> GroupSAC:
    """The registry's stacked factory of `sac` (plain SAC ignores `sources`)."""
    return GroupSAC(seeds, obs_dim, act_dim, cfg.sac, cfg.device)


def build_cup(cfg: Any, seeds: list[int], obs_dim: int, act_dim: int, sources: list[SourcePolicy]) -> GroupCUP:
    """The registry's stacked factory of `cup`."""
    return GroupCUP(seeds, obs_dim, act_dim, cfg.sac, cfg.cup, sources, cfg.device)


def build_group(algo: str, seeds: list[int], cfg: Any, obs_dim: int, act_dim: int,
                sources: list[SourcePolicy]) -> GroupSAC:
    """The stacked learner of `algo` for `seeds` (cuprl.registry's factory); `cfg` is the runs' shared
    TrainConfig."""
    from cuprl.registry import method

    m = method(algo)
    if not m.grouped:
        raise ValueError(f"--algo {algo} is on-policy and has no stacked learner; its trainer is {m.trainer}")
    return m.build_learner(cfg, seeds, obs_dim, act_dim, sources)
