"""Each source's soft expected advantage over the target policy along one evaluation episode.

The paper's Fig. "eval": EA_c(s_t) = score(s_t, c) - score(s_t, target), with `score` Eq. (7)'s
critic estimate, for every source c at every step of a deterministic evaluation episode of the
trained target policy. Negative: following the source there would not improve on the target.
"""

from __future__ import annotations

import csv
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from cuprl.config import from_dict
from cuprl.envs.factory import make_env
from cuprl.envs.pool import derive_seed
from cuprl.errors import CuprlError
from cuprl.learners import make_learner
from cuprl.learners.cup import candidate_scores
from cuprl.learners.grouped import GroupCUP
from cuprl.sources.base import SourcePolicy
from cuprl.sources.specs import load_sources
from cuprl.training.evaluate import EVAL_TAG
from cuprl.training.rundir import latest_checkpoint, load_checkpoint, read_config


def load_cup_learner(run_dir: Path, sources: list[SourcePolicy] | None = None) -> tuple[GroupCUP, dict]:
    """The CUP learner of a run (a `GroupCUP` of one run, as `cuprl train --seed N` trained it), restored
    from its latest checkpoint, and the run's config dict. Its tensors have the run axis first (R = 1):
    `run_actor`, `run_critic_target` and `run_source_outputs` give the run's pieces without it.

    `sources`: the run's source objects, for a run trained with SourcePolicy objects rather than specs
    (its config.json names no specs to rebuild them from); None loads them from the saved specs."""
    saved = read_config(run_dir)
    cfg = from_dict(saved["config"])
    if cfg.algo != "cup":
        raise CuprlError(f"{run_dir} is a {cfg.algo} run; expected advantages need a CUP run")
    ckpt = latest_checkpoint(run_dir)
    if ckpt is None:
        raise CuprlError(f"{run_dir} has no checkpoint")
    spec = saved["env_spec"]
    if sources is None:
        sources = load_sources(cfg.source_specs(), spec["observation_dim"], spec["action_dim"])
    learner = make_learner(cfg, spec["observation_dim"], spec["action_dim"], sources)  # the group of one
    assert isinstance(learner, GroupCUP)  # cup's stacked factory (cuprl.registry)
    try:
        learner.load_run_states([load_checkpoint(ckpt)["learner"]])
    except ValueError as e:  # a checkpoint of the one-run layout (cuprl before the stacked learners)
        raise CuprlError(f"{ckpt}: {e}") from None
    return learner, saved


def run_actor(learner: GroupCUP) -> torch.nn.Module:
    """The run's policy as the plain actor it exports (obs (B, D) -> pre-tanh mean, log_std (B, A)): the
    module the run's evaluation acts with, so the analysed episode is the one its evaluation plays."""
    return learner.export_actor(0)


def run_critic_target(learner: GroupCUP) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """The run's target critics as `candidate_scores`' q_fn on inputs without the run axis:
    (obs (*batch, D), action (*batch, A)) -> (heads, *batch)."""
    return lambda obs, action: learner.critic_target(obs[None], action[None])[0]


def run_source_outputs(learner: GroupCUP, obs: torch.Tensor) -> dict[str, torch.Tensor]:
    """Every source at `obs` (B, D), as the run stored them with its transitions: (B, n, A) twice."""
    return {k: v[0] for k, v in learner.source_outputs(obs[None]).items()}


EA_TAG = 5  # derive_seed tag of the scoring samples' generator
SCORE_CHUNK = 64  # states per batched scoring call (bounds memory: states x samples x candidates critic inputs)


@torch.no_grad()
def ea_along_episode(run_dir: Path, seed: int | None = None, num_samples: int = 32,
                     sources: list[SourcePolicy] | None = None) -> list[dict[str, float]]:
    """Roll out one deterministic evaluation episode of the run's final policy, then score every state.

    The episode (env seed of the run's first evaluation episode) is played first; the states are then
    scored in batches of SCORE_CHUNK with Eq. (7)'s `candidate_scores` and a generator seeded from
    the seed, so the result does not depend on the caller's global torch RNG. `sources`: as in
    `load_cup_learner`.
    """
    learner, saved = load_cup_learner(Path(run_dir), sources)
    actor, q_fn, alpha = run_actor(learner), run_critic_target(learner), learner.alpha[0, 0]
    cfg = saved["config"]
    seed = cfg["seed"] if seed is None else seed
    env = make_env(cfg["task"], derive_seed(seed, EVAL_TAG, 0), fixed_goals=cfg.get("fixed_goals", False))
    obs, _ = env.reset()
    states, target_dists, outcomes = [], [], []
    success = 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(10_000):
            o = np.asarray(obs, dtype=np.float32)
            states.append(o)
            mean, log_std = actor(torch.as_tensor(o[None]))
            target_dists.append((mean, log_std))  # kept for the scoring: the actor runs once per state
            obs, r, term, trunc, info = env.step(torch.tanh(mean)[0].numpy())
            success = max(success, float(info.get("success", 0.0)))
            outcomes.append((float(r), success))
            if term or trunc:
                break
    env.close()
    gen = torch.Generator().manual_seed(derive_seed(seed, EA_TAG))
    all_obs = torch.as_tensor(np.stack(states))
    all_mean = torch.cat([m for m, _ in target_dists])
    all_log_std = torch.cat([ls for _, ls in target_dists])
    scores = []
    for i in range(0, len(states), SCORE_CHUNK):
        o = all_obs[i : i + SCORE_CHUNK]
        src = run_source_outputs(learner, o)
        mean, log_std = all_mean[i : i + SCORE_CHUNK], all_log_std[i : i + SCORE_CHUNK]
        means = torch.cat([src["source_mean"], mean[:, None]], 1)
        log_stds = torch.cat([src["source_log_std"], log_std[:, None]], 1)
        scores.append(candidate_scores(q_fn, o, means, log_stds, alpha, num_samples,
                                       learner.cup.critic_reduce, learner.cup.score_log_prob, gen))
    score = torch.cat(scores).numpy()
    names = learner.candidate_names[:-1]
    rows: list[dict[str, float]] = []
    for t, (r, success_so_far) in enumerate(outcomes):
        row = {"step": t, "value": float(score[t, -1])}
        row.update({f"ea/{name}": float(score[t, i] - score[t, -1]) for i, name in enumerate(names)})
        row.update({"reward": r, "success_so_far": success_so_far})
        rows.append(row)
    return rows


def write_ea(rows: list[dict[str, float]], out_dir: Path, title: str = "") -> tuple[Path, Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, png_path = out_dir / "ea_along_episode.csv", out_dir / "ea_along_episode.png"
    with csv_path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    steps = [r["step"] for r in rows]
    for key in (k for k in rows[0] if k.startswith("ea/")):
        ax.plot(steps, [r[key] for r in rows], label=key[3:], lw=1.2)
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlabel("environment step in the episode")
    ax.set_ylabel("expected advantage over target")
    ax.set_title(title or "Source expected advantages along an evaluation episode")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png_path, dpi=120)
    plt.close(fig)
    return csv_path, png_path
