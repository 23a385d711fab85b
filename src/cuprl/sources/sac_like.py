"""SAC-like zoo policies (`zoo-sac:TASK`): DAgger clones reshaped to SAC's equilibrium log pi; not SAC-trained.

Why: CUP's sources in the paper are SAC policies trained on their own tasks; the checkpoints the
authors ship (NagisaZj/CUP, multi-head SAC, target entropy -|A|) are stochastic, with mean log pi
near SAC's equilibrium +|A| nats (+4 for Meta-World's 4-D actions), and not saturated (read from
their code, not run here). cuprl has no such policies. Its DAgger clones (`zoo:TASK`,
`cuprl.zoo_build`) are narrow (std floor 0.1) and, on the states of their own task (the `fit`
states of benchmarks/results/zoo_sac.md), output pre-tanh means past saturation: largest |mean|
5.1-344.7 over the 11 tasks; their mean exact tanh-Gaussian log pi there is 3.7-24.7 nats, near +4
for six (reach, push, push-wall, hammer, push-back, pick-place-wall: 3.7-5.2) and 12.2-24.7 for the
other five (that table's "clone" columns). CUP's score Q - alpha * log pi (Eq. 7) ranks a
source with a high log pi below the wide target policy. A `zoo-sac:TASK` policy keeps the clone's
behaviour, soft-limits its mean and fits one constant std so that its mean log pi is +|A|: it matches
that one statistic of a converged SAC policy, not how such a policy was trained or what its spread
would be state by state. `zoo:TASK` stays the clone, byte for byte (earlier runs reproduce);
`zoo-sac:TASK` (files in zoo/sac/) is the choice where a source's log pi should sit at SAC's level.

How (`make_sac_like_policy`, script `benchmarks/make_sac_zoo.py`), from the clone of the same task:

1. States: `episodes` fresh-goal 500-step episodes on the task with the clone acting (tanh(mean)),
   episode i with Gaussian action noise `noise[i % len(noise)]`, so states off its path are seen.
   Env seeds derive_seed(seed, SAC_STATES_TAG = 3, i): no zoo training (tag 1) or evaluation (tag 2)
   env uses them (the tags: cuprl.sources.rollouts).
2. Mean: target pre-tanh mean L * tanh(mean_clone / L), a soft limit (L = 2: tanh(2) = 0.964, so a
   saturated action stays near the bound). The new actor, a plain `TanhGaussianActor` of the clone's
   architecture, starts from the clone's weights (the clone's first layer holds its folded
   centimetre-scale relative-position features, which a raw-observation MLP learns badly from
   scratch: see cuprl.zoo_build, point 4) and is fitted by MSE on the pre-tanh mean.
3. Std: one log-std for every action dimension and every state (the log-std rows of the last layer
   set to weight 0, bias c: exact). c is found by bisection so that the mean exact tanh-Gaussian
   log pi (`tanh_gaussian_log_prob` at sampled actions, fixed noise draws) over the step-1 states
   equals `target_log_pi` (+|A| by default), on the decreasing branch of log pi(c).
4. Optional DAgger rounds (`dagger_rounds`, 0 by default; used where the clone's means saturate most):
   the SAC-like policy acts with sampled actions for `episodes` fresh-goal episodes (env seeds
   derive_seed(seed, SAC_DAGGER_TAG = 4, round, i), disjoint from the evaluation's), its states are
   labelled with the clone's soft-limited mean, added to the fit set, and steps 2-3 repeat from the
   current weights. Why: off the clone's path the fitted mean extrapolates past L (peg-insert-side:
   |18.8| on its own rollouts after one fit, benchmarks/results/zoo_sac_rejected/); fitting there
   bounds it.
5. Measured and recorded in the card: mean log pi on the fit states and on the new policy's own
   stochastic evaluation states, max |pre-tanh mean|, the clone's mean log pi on the same states,
   and success over the zoo's 50 fresh-goal evaluation episodes (`cuprl.sources.rollouts.evaluate_actor`,
   the same env seeds) with the deterministic action tanh(mean) and with sampled actions.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cuprl.envs.factory import make_env
from cuprl.envs.pool import derive_seed
from cuprl.policies.export import load_policy, policy_paths, read_card, save_policy, sha256_file
from cuprl.policies.networks import TanhGaussianActor, tanh_gaussian_log_prob
from cuprl.sources.rollouts import (
    EPISODE_STEPS,
    EVAL_TAG,
    SAC_DAGGER_TAG,
    SAC_STATES_TAG,
    NullExpert,
    build_versions,
    evaluate_actor,
    labelled_rollouts,
)

MADE_BY = "SAC-like reshaping of the zoo's DAgger clone: soft-limited mean, constant std fitted to a target log pi"


def soft_limit(mean: torch.Tensor, limit: float) -> torch.Tensor:
    """limit * tanh(mean / limit): identity near 0, |value| < limit everywhere."""
    return limit * torch.tanh(mean / limit)


def collect_states(
    actor: TanhGaussianActor, task: str, seed: int, episodes: int, noise: Sequence[float], num_envs: int = 10
) -> np.ndarray:
    """States of `episodes` fresh-goal 500-step episodes of `actor`'s tanh(mean) plus action noise."""
    envs = [make_env(task, derive_seed(seed, SAC_STATES_TAG, i)) for i in range(min(num_envs, episodes))]

    @torch.no_grad()
    def policy(obs: np.ndarray) -> np.ndarray:
        return actor.act(torch.as_tensor(obs, dtype=torch.float32), deterministic=True).numpy().astype(np.float64)

    rng = np.random.default_rng(derive_seed(seed, SAC_STATES_TAG))
    r = labelled_rollouts(envs, NullExpert(actor.act_dim), policy, episodes, lambda e: noise[e % len(noise)], rng, None)
    for env in envs:
        env.close()
    return r.obs


@torch.no_grad()
def mean_log_pi(mean: torch.Tensor, log_std: torch.Tensor, samples: int = 4, seed: int = 0) -> float:
    """Mean over states and `samples` draws of the exact tanh-Gaussian log pi at sampled actions."""
    gen = torch.Generator().manual_seed(seed)
    eps = torch.randn((samples, *mean.shape), generator=gen)
    u = mean + log_std.exp() * eps
    return float(tanh_gaussian_log_prob(u, mean.expand_as(u), log_std.expand_as(u)).mean())


def calibrate_log_std(mean: torch.Tensor, target: float, lo: float = -6.0, hi: float = 2.0) -> tuple[float, float]:
    """The constant log-std c whose mean log pi at pre-tanh means `mean` is `target`: (c, log pi at c).

    log pi(c) falls as the Gaussian widens, then rises again once wide samples pile up near the
    tanh bounds (the log-det term); a grid finds the first crossing from above, bisection refines
    it. If log pi never falls to `target` the minimiser is returned (the caller reports it).
    """
    n = mean.shape[0]
    sub = mean[torch.randperm(n, generator=torch.Generator().manual_seed(0))[: min(n, 20000)]]

    def f(c: float) -> float:
        return mean_log_pi(sub, torch.full_like(sub, c))

    grid = np.arange(lo, hi + 1e-9, 0.25)
    values = [f(c) for c in grid]
    below = [i for i, v in enumerate(values) if v <= target]
    if not below or below[0] == 0:
        i = int(np.argmin(values)) if not below else 0
        return float(grid[i]), float(values[i])
    a, b = grid[below[0] - 1], grid[below[0]]
    for _ in range(40):
        m = 0.5 * (a + b)
        a, b = (m, b) if f(m) > target else (a, m)
    c = 0.5 * (a + b)
    return float(c), mean_log_pi(mean, torch.full_like(mean, c))


def fit_mean(
    actor: TanhGaussianActor, obs: torch.Tensor, target: torch.Tensor, epochs: int, lr: float, seed: int
) -> float:
    """Adam on MSE(pre-tanh mean, target), cosine lr, batch 256; returns the final full-data RMSE."""
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(actor.parameters(), lr=lr)
    n, batch = obs.shape[0], 256
    steps = max(1, n // batch)
    total, step = epochs * steps, 0
    actor.train()
    for _ in range(epochs):
        perm = torch.randperm(n, generator=gen)
        for b in range(steps):
            for g in opt.param_groups:
                g["lr"] = lr * (0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * step / total)))
            ib = perm[b * batch : (b + 1) * batch]
            mean, _ = actor(obs[ib])
            loss = (mean - target[ib]).pow(2).sum(-1).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
    actor.eval()
    with torch.no_grad():
        return float((actor(obs)[0] - target).pow(2).mean().sqrt())


def set_constant_log_std(actor: TanhGaussianActor, log_std: float) -> None:
    """Make the actor's log-std output `log_std` at every state (last layer's log-std rows: 0, c)."""
    last = actor.net[-1]
    with torch.no_grad():
        last.weight[actor.act_dim :] = 0.0
        last.bias[actor.act_dim :] = log_std


def evaluate_stochastic(
    actor: TanhGaussianActor, task: str, seed: int, episodes: int = 50, num_envs: int = 10,
    env_tags: Sequence[int] = (EVAL_TAG,), generator_seed: int | None = None,
) -> tuple[dict[str, float], np.ndarray]:
    """`evaluate_actor`'s episodes (same env seeds) acting with sampled actions; also the states.

    Other `env_tags` give other episodes (env seeds derive_seed(seed, *env_tags, i)); the actions'
    torch generator is seeded with `generator_seed` (default `seed`).
    """
    envs = [make_env(task, derive_seed(seed, *env_tags, i)) for i in range(min(num_envs, episodes))]
    gen = torch.Generator().manual_seed(seed if generator_seed is None else generator_seed)

    @torch.no_grad()
    def policy(obs: np.ndarray) -> np.ndarray:
        out = actor.act(torch.as_tensor(obs, dtype=torch.float32), deterministic=False, generator=gen)
        return out.numpy().astype(np.float64)

    rng = np.random.default_rng(0)
    r = labelled_rollouts(envs, NullExpert(actor.act_dim), policy, episodes, lambda _: 0.0, rng, None)
    for env in envs:
        env.close()
    ev = {"episodes": episodes, "success_rate": float(np.mean(r.successes)), "mean_return": float(np.mean(r.returns))}
    return ev, r.obs


def make_sac_like_policy(
    task: str,
    clone_path: str | Path,
    out_path: str | Path,
    *,
    limit: float = 2.0,
    target_log_pi: float | None = None,
    log_std: float | None = None,
    seed: int = 0,
    episodes: int = 30,
    noise: Sequence[float] = (0.0, 0.1, 0.3),
    epochs: int = 30,
    lr: float = 3e-4,
    eval_episodes: int = 50,
    num_envs: int = 10,
    dagger_rounds: int = 0,
    command: str | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Reshape the clone at `clone_path` into a SAC-like policy for `task`, evaluate, export; return its card.

    `target_log_pi` None means +|A| (SAC's equilibrium at target entropy -|A|); `log_std` given
    skips the calibration and uses that constant. `out_path`: DIR (DIR/TASK.safetensors) or a file name.
    """
    start = time.perf_counter()
    torch.manual_seed(seed)
    clone, clone_card = load_policy(clone_path)
    clone_weights, _ = policy_paths(clone_path)
    act_dim = clone.act_dim
    target_log_pi = float(act_dim) if target_log_pi is None else float(target_log_pi)

    def stamp() -> str:
        return f"[{task} {time.perf_counter() - start:6.1f}s]"

    obs_np = collect_states(clone, task, seed, episodes, noise, num_envs)
    obs = torch.from_numpy(obs_np)
    with torch.no_grad():
        clone_mean, clone_log_std = clone(obs)
    target = soft_limit(clone_mean, limit)
    log(f"{stamp()} {len(obs)} states; clone max |mean| {clone_mean.abs().max():.1f}")

    actor = TanhGaussianActor(clone.obs_dim, act_dim, clone.hidden)  # default log-std bounds [-20, 2]
    actor.net.load_state_dict(clone.net.state_dict())
    rmse = fit_mean(actor, obs, target, epochs, lr, seed)
    with torch.no_grad():
        mean = actor(obs)[0]
        act_err = float((torch.tanh(mean) - torch.tanh(clone_mean)).abs().mean())
    log(f"{stamp()} mean fitted: pre-tanh RMSE {rmse:.3f}, mean |action - clone action| {act_err:.3f}")
    fixed_log_std = log_std
    if log_std is None:
        log_std, _ = calibrate_log_std(mean, target_log_pi)
    set_constant_log_std(actor, log_std)
    for r in range(dagger_rounds):
        _, new_np = evaluate_stochastic(actor, task, seed, episodes, num_envs, env_tags=(SAC_DAGGER_TAG, r),
                                         generator_seed=derive_seed(seed, SAC_DAGGER_TAG, r))
        new_obs = torch.from_numpy(new_np)
        with torch.no_grad():
            new_target = soft_limit(clone(new_obs)[0], limit)
            before = float(actor(new_obs)[0].abs().max())
        obs, target = torch.cat([obs, new_obs]), torch.cat([target, new_target])
        rmse = fit_mean(actor, obs, target, epochs, lr, derive_seed(seed, SAC_DAGGER_TAG, r))
        with torch.no_grad():
            mean = actor(obs)[0]
        log_std = fixed_log_std if fixed_log_std is not None else calibrate_log_std(mean, target_log_pi)[0]
        set_constant_log_std(actor, log_std)
        log(f"{stamp()} DAgger round {r + 1}: +{len(new_obs)} own states (max |mean| there {before:.1f} before "
            f"the refit), pre-tanh RMSE {rmse:.3f}")
    with torch.no_grad():
        mean, ls = actor(obs)
        if dagger_rounds:  # the card's clone numbers on the same (grown) fit set
            clone_mean, clone_log_std = clone(obs)
            act_err = float((torch.tanh(mean) - torch.tanh(clone_mean)).abs().mean())
    lp_fit = mean_log_pi(mean, ls)
    lp_clone = mean_log_pi(clone_mean, clone_log_std)
    log(
        f"{stamp()} log-std {log_std:.3f} (std {math.exp(log_std):.3f}): "
        f"mean log pi {lp_fit:.2f} (clone {lp_clone:.2f})"
    )

    ev_det = evaluate_actor(actor, task, seed, eval_episodes, num_envs)
    ev_sto, own_np = evaluate_stochastic(actor, task, seed, eval_episodes, num_envs)
    own = torch.from_numpy(own_np)
    with torch.no_grad():
        own_mean, own_ls = actor(own)
        own_clone_mean, own_clone_ls = clone(own)
    lp_own = mean_log_pi(own_mean, own_ls)
    log(
        f"{stamp()} success det {ev_det['success_rate']:.2f}, stoch {ev_sto['success_rate']:.2f}; "
        f"mean log pi on own stochastic rollouts {lp_own:.2f}"
    )
    n_eval_envs = min(num_envs, eval_episodes)
    seeds = f"derive_seed({seed}, {EVAL_TAG}, i) for i < {n_eval_envs} (the zoo's evaluation episodes)"
    card = {
        "name": f"zoo-sac:{task}",
        "task": task,
        "made_by": MADE_BY,
        "source_kind": "sac_like",
        "command": command or f"python benchmarks/make_sac_zoo.py --tasks {task}",
        "built_from": {
            "file": f"zoo/{clone_weights.name}",
            "name": clone_card.get("name"),
            "sha256": sha256_file(clone_weights),
        },
        "limit_L": limit,
        "log_std": log_std,
        "std": math.exp(log_std),
        "target_log_pi": target_log_pi,
        "mean_log_pi_own_task": {
            "fit_states": {"value": lp_fit, "states": len(obs)},
            "own_stochastic_eval_states": {"value": lp_own, "states": len(own)},
            "measure": "exact tanh-Gaussian log pi at 4 sampled actions per state, averaged",
        },
        "clone_mean_log_pi_same_states": {
            "fit_states": lp_clone,
            "own_stochastic_eval_states": mean_log_pi(own_clone_mean, own_clone_ls),
        },
        "max_abs_pre_tanh_mean": {
            "fit_states": float(mean.abs().max()),
            "own_stochastic_eval_states": float(own_mean.abs().max()),
            "clone_fit_states": float(clone_mean.abs().max()),
        },
        "training": {
            "seed": seed,
            "episodes": episodes,
            "noise": list(noise),
            "state_env_seeds": f"derive_seed({seed}, {SAC_STATES_TAG}, i) for i < {min(num_envs, episodes)}",
            "epochs": epochs,
            "lr": lr,
            "init": "the clone's weights",
            "loss": "MSE(pre-tanh mean, L * tanh(clone mean / L))",
            "mean_rmse": rmse,
            "mean_abs_action_change": act_err,
            **({"dagger_rounds": dagger_rounds,
                "dagger_env_seeds": f"derive_seed({seed}, {SAC_DAGGER_TAG}, round, i) for i < "
                                    f"{min(num_envs, episodes)}; sampled actions; labels L * tanh(clone mean / L)"}
               if dagger_rounds else {}),
        },
        "eval": {
            "deterministic": {**ev_det, "env_seeds": seeds},
            "stochastic": {**ev_sto, "env_seeds": seeds, "torch_generator_seed": seed},
            "success_rate": ev_det["success_rate"],
            "episode_steps": EPISODE_STEPS,
            "success": "info['success'] true at any step",
        },
        "versions": build_versions(),
        "build_seconds": round(time.perf_counter() - start, 1),
    }
    weights_path = Path(out_path)
    if weights_path.suffix not in (".safetensors", ".json"):
        weights_path = weights_path / f"{task}.safetensors"
    weights_path, card_path = save_policy(weights_path.with_suffix(".safetensors"), actor, card)
    for path in (weights_path, card_path):
        path.chmod(0o644)
    return read_card(card_path)
