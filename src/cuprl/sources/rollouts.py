"""Episodes for building and checking zoo policies, shared by both zoo builders.

`cuprl.zoo_build` (the DAgger clones, `zoo:TASK`) and `cuprl.sources.sac_like` (their SAC-like
reshapes, `zoo-sac:TASK`) both roll policies out on fresh-goal 500-step Meta-World episodes, label
visited states with the scripted expert (or with nothing), evaluate success, and record package
versions in a card. Those pieces live here, in one place:

- `labelled_rollouts`: episodes in lockstep waves over a list of envs, every visited state labelled
  with an expert's clean action; `NullExpert` stands in where no labels are needed.
- `evaluate_actor`: the zoo's evaluation (50 deterministic fresh-goal episodes on env seeds of the
  evaluation tag), also used for the scripted expert itself.
- The `derive_seed` tags of every zoo env stream, so that no two streams share a seed.
- `build_versions`: the package versions a zoo card records.

Importing this module loads torch and Meta-World (through the envs); the zoo catalogue
(`cuprl.sources.zoo`) does not need it.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata

import numpy as np
import torch

from cuprl.envs.factory import make_env
from cuprl.envs.pool import derive_seed
from cuprl.policies.networks import TanhGaussianActor
from cuprl.sources.scripted import scripted_actions, scripted_expert

EPISODE_STEPS = 500
"""Meta-World's episode length; every zoo rollout runs at most this many steps"""

# derive_seed tags of the zoo's env streams: each stream seeds its envs with derive_seed(seed, TAG, ...),
# so distinct tags never share an env seed.
TRAIN_TAG = 1
"""the DAgger clone's training envs (cuprl.zoo_build)"""
EVAL_TAG = 2
"""the zoo's evaluation envs (`evaluate_actor`), for clones and SAC-like policies alike"""
SAC_STATES_TAG = 3
"""the envs whose states a SAC-like policy is fitted on (cuprl.sources.sac_like)"""
SAC_DAGGER_TAG = 4
"""the envs of a SAC-like policy's DAgger rounds (cuprl.sources.sac_like)"""


@dataclass
class Rollouts:
    """What `labelled_rollouts` returns."""

    obs: np.ndarray
    """(N, obs_dim) float32: every visited state, in visiting order"""
    labels: np.ndarray
    """(N, act_dim) float32: the expert's clean action at each state (zeros under `NullExpert`)"""
    successes: list[float]
    """per episode: 1.0 if info["success"] was true at any step"""
    returns: list[float]
    """per episode: the sum of rewards"""
    noiseless_successes: list[float]
    """`successes` of the episodes run with zero action noise only"""


class NullExpert:
    """An expert that labels every state with zeros: for rollouts that need no labels (evaluation)."""

    def __init__(self, act_dim: int):
        self.act_dim = act_dim

    def get_action(self, obs: np.ndarray) -> np.ndarray:
        return np.zeros(self.act_dim, dtype=np.float32)


def labelled_rollouts(
    envs: list,
    expert,
    policy: Callable[[np.ndarray], np.ndarray] | None,
    episodes: int,
    noise: Callable[[int], float],
    rng: np.random.Generator,
    stop_after_success: int | None,
) -> Rollouts:
    """Run `episodes` episodes on `envs` in lockstep waves; label every visited state with `expert`.

    A wave runs one episode on each of the first min(len(envs), episodes left) envs, from a reset.
    `expert` has Meta-World's scripted-policy interface (`get_action(obs)`); `policy` maps a batch of
    observations to actions, None meaning the expert acts itself. `noise(episode_index)` is the std of
    the Gaussian (drawn from `rng`) added to episode `episode_index`'s executed actions, which are
    then clipped to [-1, 1]. An episode ends at termination, truncation or `EPISODE_STEPS`, or, when
    `stop_after_success` is not None, that many steps after its first success.
    """
    all_obs, all_labels, successes, returns, clean = [], [], [], [], []
    done_episodes = 0
    while done_episodes < episodes:
        wave = min(len(envs), episodes - done_episodes)
        stds = np.array([noise(done_episodes + i) for i in range(wave)])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            obs = np.stack([np.asarray(envs[i].reset()[0], dtype=np.float64) for i in range(wave)])
        active = np.ones(wave, dtype=bool)
        success_at = np.full(wave, -1)
        ret = np.zeros(wave)
        for t in range(EPISODE_STEPS):
            idx = np.flatnonzero(active)
            if idx.size == 0:
                break
            labels = scripted_actions(expert, obs[idx]).astype(np.float64)
            all_obs.append(obs[idx].astype(np.float32))
            all_labels.append(labels.astype(np.float32))
            actions = labels if policy is None else policy(obs[idx])
            actions = actions + stds[idx, None] * rng.standard_normal(actions.shape)
            actions = np.clip(actions, -1.0, 1.0)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                for j, i in enumerate(idx):
                    o, r, term, trunc, info = envs[i].step(actions[j].astype(np.float32))
                    obs[i] = o
                    ret[i] += float(r)
                    if success_at[i] < 0 and float(info.get("success", 0.0)) > 0:
                        success_at[i] = t
                    finished = term or trunc or t == EPISODE_STEPS - 1
                    if stop_after_success is not None and success_at[i] >= 0:
                        finished = finished or t - success_at[i] >= stop_after_success
                    if finished:
                        active[i] = False
        for i in range(wave):
            s = float(success_at[i] >= 0)
            successes.append(s)
            returns.append(float(ret[i]))
            if stds[i] == 0:
                clean.append(s)
        done_episodes += wave
    return Rollouts(np.concatenate(all_obs), np.concatenate(all_labels), successes, returns, clean)


def evaluate_actor(
    actor: TanhGaussianActor | None, task: str, seed: int, episodes: int = 50, num_envs: int = 10
) -> dict[str, float]:
    """Success rate (success at any step) and mean return of tanh(mean) over fresh-goal 500-step episodes.

    `actor` None evaluates the scripted expert itself on the same episodes: the ceiling a distilled
    student can be expected to reach. Env copy i is seeded with derive_seed(seed, EVAL_TAG, i), a
    stream no training env draws from.
    """
    envs = [make_env(task, derive_seed(seed, EVAL_TAG, i)) for i in range(min(num_envs, episodes))]
    if actor is None:
        expert, policy = scripted_expert(task), None
    else:
        expert = NullExpert(actor.act_dim)

        @torch.no_grad()
        def policy(obs: np.ndarray) -> np.ndarray:
            out = actor.act(torch.as_tensor(obs, dtype=torch.float32), deterministic=True)
            return out.numpy().astype(np.float64)

    r = labelled_rollouts(envs, expert, policy, episodes, lambda _: 0.0, np.random.default_rng(0), None)
    for env in envs:
        env.close()
    return {
        "episodes": episodes,
        "success_rate": float(np.mean(r.successes)),
        "mean_return": float(np.mean(r.returns)),
    }


def build_versions() -> dict[str, str]:
    """The package versions a zoo card records: cuprl, torch, numpy, metaworld ("unknown" if absent)."""
    import cuprl

    out = {"cuprl": cuprl.__version__, "torch": torch.__version__, "numpy": np.__version__}
    try:
        out["metaworld"] = metadata.version("metaworld")
    except metadata.PackageNotFoundError:
        out["metaworld"] = "unknown"
    return out
