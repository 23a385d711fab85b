"""How the zoo's policies are made: Meta-World's scripted experts distilled into neural source policies.

The zoo itself (which policies exist, their cards, the knobs a make records) is cuprl.sources.zoo,
which needs no torch; this module trains, so it is imported only by `cuprl sources make` and the
benchmarks that build zoo entries.

Why distil rather than ship the scripted experts: CUP reuses *neural* policies trained on earlier
tasks; a zoo entry is such a policy (a plain `TanhGaussianActor`, safetensors + card) whose quality is
known, so experiments do not have to spend hours of SAC first to get sources.

How a zoo policy is made (`make_zoo_policy`, CLI `cuprl sources make TASK`):

1. Round 0 rolls out the scripted expert with Gaussian noise on its actions (`expert_noise`) and
   labels every visited state with the expert's *clean* action. The noise shows the student states
   slightly off the expert's path together with the correcting action.
2. Rounds 1..R (DAgger) roll out the current student (half of the episodes deterministic, half
   with `student_noise`) and label every state it visits with the expert's clean action. The data
   of all rounds is aggregated and the student is retrained (warm start) after every round, so it
   learns to recover from its *own* mistakes, which plain behaviour cloning never sees. The
   Meta-World experts are stateless functions of the observation, so any state can be labelled.
   Episodes are cut `post_success_steps` after the first success: the hundreds of steps spent
   hovering at the goal add nothing but time.
3. The mean is trained by MSE between tanh(mean) and the expert action (the expert's actions are
   clipped to [-1, 1] and often saturated; in action space a saturated target needs no infinite
   pre-tanh value). The log-std head is trained, with a small weight and on the detached mean, by
   the Gaussian NLL of the pre-tanh residual r = atanh(a*) - mean with a variance floor:
   0.5 (r^2 + floor^2) / std^2 + log std, whose minimiser is std^2 = E[r^2 | s] + floor^2. So the
   std says how far the student is from the expert where it is unsure, and never collapses below
   `std_floor` (a source with a near-zero std makes CUP's KL(target || source) explode). Where the
   expert is saturated and the student already beyond it (same sign, larger |mean|) the residual is
   zero: tanh makes those actions equal. The exported actor also clamps log_std at log(std_floor).
4. Inputs: while training, the network sees an affine map of the observation (`input_map`): every
   entry standardised with round 0's statistics, plus relative positions (hand - object, object -
   goal, ...) in centimetres. The experts switch phase on 2-4 cm thresholds in those differences
   (peg-insert-side lifts the peg only once |hand_z - peg_z| < 2.5 cm); without these features the
   student blurred such switches and stalled (peg-insert-side: 0.58-0.60 success even with 2.5x the
   epochs; with them 0.96). The
   map is affine, so at export it folds exactly into the first linear layer: the file is an
   ordinary TanhGaussianActor on raw observations.
5. DAgger stops early once the student succeeded in every episode of `stop_after_perfect`
   consecutive rounds (easy tasks then take about a minute); the last training pass is longer.
6. Evaluation: 50 episodes of 500 steps with fresh random goals, deterministic action tanh(mean),
   success = info["success"] true at any step, on env seeds derived from a tag no training env uses.
   The scripted expert is evaluated on the very same episodes and recorded beside it: the ceiling
   to compare with (it is 0.92 on peg-insert-side, 0.98 on shelf-place).

Every env seed is `derive_seed(seed, tag, ...)`; with one torch thread the whole make is repeatable.
The rollouts, the evaluation, the seed tags and the recorded versions are shared with the SAC-like
builder (cuprl.sources.sac_like) and live in cuprl.sources.rollouts; `evaluate_actor` is re-exported here.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cuprl.envs.factory import is_metaworld_task, make_env
from cuprl.envs.pool import derive_seed
from cuprl.errors import CuprlError
from cuprl.policies.export import read_card, save_policy
from cuprl.policies.networks import TanhGaussianActor, mlp
from cuprl.sources.rollouts import (
    EPISODE_STEPS,
    EVAL_TAG,
    TRAIN_TAG,
    build_versions,
    evaluate_actor,
    labelled_rollouts,
)
from cuprl.sources.scripted import scripted_expert
from cuprl.sources.zoo import MADE_BY, ZooConfig, default_config, make_command, zoo_out_path

_ATANH_LIMIT = 1.0 - 1e-3


def check_task(task: str) -> None:
    """One-line error unless `task` is a Meta-World task with a scripted expert."""
    if not is_metaworld_task(task):
        from cuprl.envs.factory import validate_task

        validate_task(task)  # raises with close matches for a typo
        raise CuprlError(f"{task!r} is not a Meta-World task; the zoo distils Meta-World's scripted experts")
    scripted_expert(task)


# Meta-World's observation: hand xyz, gripper, object 1 xyz + quat, object 2 xyz + quat, the same 18
# values one step earlier, goal xyz. Blocks whose differences the experts' thresholds are written in.
_POSITION_BLOCKS = {"hand": slice(0, 3), "obj1": slice(4, 7), "obj2": slice(11, 14), "goal": slice(36, 39)}
_RELATIVE_PAIRS = (("hand", "obj1"), ("hand", "obj2"), ("hand", "goal"), ("obj1", "goal"), ("obj2", "goal"))


def input_map(obs: np.ndarray, rel_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Affine input features f = A @ obs + c, as (A, c), built from the data `obs`.

    The first rows standardise every observation entry with the data's mean and std. With
    rel_scale > 0, 15 more rows give relative positions (hand - object, object - goal, ...) in units
    of rel_scale metres. The experts switch phase on thresholds of 2-4 cm in exactly those
    differences (e.g. peg-insert-side lifts when |hand_z - peg_z| < 2.5 cm), so the student must be
    sharp in them; expressed in centimetres they need no huge weights to resolve. The map is affine,
    so it folds exactly into the first linear layer: the exported network is an ordinary actor.
    """
    obs_dim = obs.shape[1]
    mean = obs.mean(0)
    std = np.maximum(obs.std(0), 1e-2)
    rows, offsets = [np.diag(1.0 / std)], [-mean / std]
    if rel_scale > 0 and obs_dim == 39:
        for a, b in _RELATIVE_PAIRS:
            block = np.zeros((3, obs_dim))
            block[:, _POSITION_BLOCKS[a]] += np.eye(3)
            block[:, _POSITION_BLOCKS[b]] -= np.eye(3)
            rows.append(block / rel_scale)
            offsets.append(np.zeros(3))
    return np.concatenate(rows).astype(np.float32), np.concatenate(offsets).astype(np.float32)


class _Student(nn.Module):
    """An MLP on fixed affine input features (folded into the first layer at export)."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        feat_a: np.ndarray,
        feat_c: np.ndarray,
        std_floor: float,
        hidden: tuple[int, ...] = (256, 256),
    ):
        super().__init__()
        self.obs_dim, self.act_dim, self.hidden, self.std_floor = obs_dim, act_dim, tuple(hidden), std_floor
        self.register_buffer("feat_a", torch.as_tensor(feat_a))
        self.register_buffer("feat_c", torch.as_tensor(feat_c))
        self.net = mlp(feat_a.shape[0], self.hidden, 2 * act_dim)
        with torch.no_grad():
            # Relative-position features are O(10) in size: default-initialised weights on them would
            # saturate tanh from the start (vanishing gradients). Start at zero and let Adam grow them.
            self.net[0].weight[:, obs_dim:] = 0.0

    def raw(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pre-tanh mean and the *unclamped* log-std (the clamp would cut the std loss's gradient)."""
        return self.net(obs @ self.feat_a.T + self.feat_c).chunk(2, dim=-1)

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        mean, _ = self.raw(torch.as_tensor(obs, dtype=torch.float32))
        return torch.tanh(mean).numpy().astype(np.float64)

    def export_actor(self) -> TanhGaussianActor:
        """A plain TanhGaussianActor computing the same function on raw observations."""
        actor = TanhGaussianActor(self.obs_dim, self.act_dim, self.hidden, log_std_min=math.log(self.std_floor))
        state = {k: v.clone() for k, v in self.net.state_dict().items()}
        w, b = state["0.weight"].double(), state["0.bias"].double()
        a, c = self.feat_a.double(), self.feat_c.double()
        state["0.weight"], state["0.bias"] = (w @ a).float(), (b + w @ c).float()
        actor.net.load_state_dict(state)
        return actor.eval()


def _fit(
    student: _Student,
    opt: torch.optim.Optimizer,
    obs: np.ndarray,
    labels: np.ndarray,
    epochs: int,
    config: ZooConfig,
    gen: torch.Generator,
) -> tuple[float, float]:
    """`epochs` passes of minibatch Adam with cosine-decayed lr; returns the last epoch's mean losses."""
    x = torch.from_numpy(obs)
    a = torch.from_numpy(labels)
    u_target = torch.atanh(a.clamp(-_ATANH_LIMIT, _ATANH_LIMIT))
    saturated = a.abs() >= _ATANH_LIMIT
    floor2 = config.std_floor**2
    n = x.shape[0]
    steps_per_epoch = max(1, n // config.batch_size)
    total = epochs * steps_per_epoch
    step = 0
    mse_sum = nll_sum = 0.0
    student.train()
    for _ in range(epochs):
        perm = torch.randperm(n, generator=gen)
        mse_sum = nll_sum = 0.0
        for b in range(steps_per_epoch):
            for g in opt.param_groups:
                g["lr"] = config.lr * (0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * step / total)))
            ib = perm[b * config.batch_size : (b + 1) * config.batch_size]
            mean, log_std = student.raw(x[ib])
            mse = (torch.tanh(mean) - a[ib]).pow(2).sum(-1).mean()
            m = mean.detach()
            resid = u_target[ib] - m
            beyond = saturated[ib] & (torch.sign(m) == torch.sign(u_target[ib])) & (m.abs() >= u_target[ib].abs())
            resid = torch.where(beyond, torch.zeros_like(resid), resid)
            nll = (0.5 * (resid.pow(2) + floor2) * torch.exp(-2.0 * log_std) + log_std).sum(-1).mean()
            loss = mse + 0.01 * nll
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            mse_sum += mse.item()
            nll_sum += nll.item()
            step += 1
    student.eval()
    return mse_sum / steps_per_epoch, nll_sum / steps_per_epoch


def make_zoo_policy(
    task: str,
    out_path: str | Path,
    seed: int = 0,
    config: ZooConfig | None = None,
    *,
    command: str | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Distil `task`'s scripted expert into a TanhGaussianActor, evaluate it, export it; return its card.

    `out_path` is a directory (writes DIR/TASK.safetensors + DIR/TASK.json) or a `.safetensors` name.
    `config` None uses the task's tuned defaults (`default_config`). `command` is recorded in the
    card; None records the `cuprl sources make` line that reproduces this make.
    """
    check_task(task)
    config = config or default_config(task)
    config.validate()
    weights_path = zoo_out_path(task, out_path)
    start = time.perf_counter()
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(derive_seed(seed, TRAIN_TAG))
    expert = scripted_expert(task)
    envs = [make_env(task, derive_seed(seed, TRAIN_TAG, i)) for i in range(config.num_envs)]
    obs_dim = int(np.prod(envs[0].observation_space.shape))
    act_dim = int(np.prod(envs[0].action_space.shape))

    def stamp() -> str:
        return f"[{task} {time.perf_counter() - start:6.1f}s]"

    r0 = labelled_rollouts(
        envs,
        expert,
        None,
        config.expert_episodes,
        lambda _: config.expert_noise,
        rng,
        config.post_success_steps,
    )
    data_obs, data_labels = [r0.obs], [r0.labels]
    log(
        f"{stamp()} round 0: expert + noise {config.expert_noise}: success {np.mean(r0.successes):.2f}, "
        f"{len(r0.obs)} states"
    )
    feat_a, feat_c = input_map(r0.obs, config.rel_scale)
    student = _Student(obs_dim, act_dim, feat_a, feat_c, config.std_floor)
    opt = torch.optim.Adam(student.net.parameters(), lr=config.lr)
    rounds_log: list[dict[str, Any]] = []
    perfect_streak, rnd = 0, 0
    while True:
        last = rnd == config.rounds or (config.stop_after_perfect > 0 and perfect_streak >= config.stop_after_perfect)
        epochs = config.final_epochs if last else config.epochs
        x, y = np.concatenate(data_obs), np.concatenate(data_labels)
        mse, nll = _fit(student, opt, x, y, epochs, config, gen)
        log(f"{stamp()} fit after round {rnd}: {len(x)} states, {epochs} epochs, mse {mse:.4f}, nll {nll:.3f}")
        if last:
            break
        rnd += 1
        r = labelled_rollouts(
            envs,
            expert,
            student.act,
            config.episodes_per_round,
            lambda e: config.student_noise if e % 2 else 0.0,
            rng,
            config.post_success_steps,
        )
        data_obs.append(r.obs)
        data_labels.append(r.labels)
        perfect_streak = perfect_streak + 1 if min(r.successes) > 0 else 0
        rounds_log.append(
            {
                "round": rnd,
                "success": float(np.mean(r.successes)),
                "noiseless_success": float(np.mean(r.noiseless_successes)),
                "states": len(r.obs),
            }
        )
        log(
            f"{stamp()} round {rnd}: student success {np.mean(r.noiseless_successes):.2f} noiseless, "
            f"{np.mean(r.successes):.2f} all, {len(r.obs)} new states"
        )
    for env in envs:
        env.close()
    actor = student.export_actor()
    eval_seed = seed
    ev = evaluate_actor(actor, task, eval_seed, config.eval_episodes, config.num_envs)
    n_eval_envs = min(config.num_envs, config.eval_episodes)
    log(
        f"{stamp()} eval over {ev['episodes']} fresh-goal episodes: success {ev['success_rate']:.2f}, "
        f"return {ev['mean_return']:.1f}"
    )
    ev_expert = evaluate_actor(None, task, eval_seed, config.eval_episodes, config.num_envs)
    log(
        f"{stamp()} the scripted expert on the same episodes: success {ev_expert['success_rate']:.2f}, "
        f"return {ev_expert['mean_return']:.1f}"
    )
    card = {
        "name": f"zoo:{task}",
        "task": task,
        "made_by": MADE_BY,
        "command": command or make_command(task, seed, config),
        "training": {
            "seed": seed,
            **asdict(config),
            "rounds_run": rnd,
            "episodes": config.expert_episodes + rnd * config.episodes_per_round,
            "env_steps": int(sum(len(o) for o in data_obs)),
            "expert_round_success": float(np.mean(r0.successes)),
            "dagger_rounds": rounds_log,
            "loss": "MSE(tanh(mean), expert action) + 0.01 * NLL of pre-tanh residual with std floor",
            "train_env_seeds": f"derive_seed({seed}, {TRAIN_TAG}, i) for i < {config.num_envs}",
            "seconds": round(time.perf_counter() - start, 1),
        },
        "eval": {
            **ev,
            "deterministic": True,
            "expert_success_rate": ev_expert["success_rate"],
            "expert_mean_return": ev_expert["mean_return"],
            "episode_steps": EPISODE_STEPS,
            "success": "info['success'] true at any step",
            "env_seeds": f"derive_seed({eval_seed}, {EVAL_TAG}, i) for i < {n_eval_envs}",
        },
        "versions": build_versions(),
        "make_seconds": round(time.perf_counter() - start, 1),
    }
    weights_path, card_path = save_policy(weights_path, actor, card)
    for path in (weights_path, card_path):
        path.chmod(0o644)  # package data: safetensors' writer leaves 0600, which a shared install cannot read
    return read_card(card_path)
