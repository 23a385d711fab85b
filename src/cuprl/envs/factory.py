"""Build one environment by name: a Meta-World v3 task (`push-wall-v3`) or any Gymnasium id.

Meta-World 3.1 traps handled here (see docs/design.md):
- MT1 pre-draws 50 goals from its seed and never draws fresh ones. The paper resets goal and object
  positions uniformly at every episode, so by default we build the goal-observable class directly
  and unfreeze its random vector (`fixed_goals=True` gives MT1's 50-goal behaviour instead).
- `reset(seed=...)` is ignored by Meta-World; only the constructor seed counts, so every copy of an
  env is constructed with its own seed.
"""

from __future__ import annotations

import difflib
import warnings
from dataclasses import dataclass
from functools import lru_cache

import gymnasium as gym
import numpy as np

from cuprl.errors import CuprlError


def _register_toy_envs() -> None:
    """The PointGoal test tasks of cuprl.envs.toy, by entry-point string: gymnasium imports that module
    (and torch, which its scripted source needs) only when one of them is made, not with this one."""
    for env_id, sparse in (("cuprl/PointGoal-v0", False), ("cuprl/PointGoalSparse-v0", True)):
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="cuprl.envs.toy:PointGoalEnv", max_episode_steps=50,
                         kwargs={"sparse": sparse})


_register_toy_envs()

_GOAL_OBSERVABLE_SUFFIX = "-goal-observable"


@lru_cache(maxsize=1)
def list_metaworld_tasks() -> tuple[str, ...]:
    """All Meta-World v3 task names, e.g. ('assembly-v3', ..., 'window-open-v3')."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

    return tuple(sorted(k[: -len(_GOAL_OBSERVABLE_SUFFIX)] for k in ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE))


def is_metaworld_task(task: str) -> bool:
    return task in list_metaworld_tasks()


@dataclass(frozen=True)
class EnvSpec:
    """What a policy needs to know about an environment (recorded in run dirs and policy cards)."""

    task: str
    observation_dim: int
    action_dim: int
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    max_episode_steps: int | None

    @staticmethod
    def of(task: str, env: gym.Env) -> EnvSpec:
        obs_space, act_space = env.observation_space, env.action_space
        return EnvSpec(
            task=task,
            observation_dim=int(np.prod(obs_space.shape)),
            action_dim=int(np.prod(act_space.shape)),
            action_low=tuple(float(x) for x in np.asarray(act_space.low).ravel()),
            action_high=tuple(float(x) for x in np.asarray(act_space.high).ravel()),
            max_episode_steps=_max_episode_steps(env),
        )


def _max_episode_steps(env: gym.Env) -> int | None:
    if env.spec is not None and env.spec.max_episode_steps is not None:
        return int(env.spec.max_episode_steps)
    return getattr(env.unwrapped, "max_path_length", None)


def validate_task(task: str) -> None:
    """Raise a one-line CuprlError naming close matches when `task` is neither Meta-World nor Gymnasium."""
    if is_metaworld_task(task) or task in gym.registry:
        return
    candidates = list(list_metaworld_tasks()) + list(gym.registry.keys())
    close = difflib.get_close_matches(task, candidates, n=4, cutoff=0.5)
    hint = f"did you mean {', '.join(close)}? " if close else ""
    raise CuprlError(f"unknown task {task!r}: not a Meta-World v3 task or Gymnasium id; {hint}"
                     "(`cuprl tasks` lists the Meta-World names)")


def _set_camera(env: gym.Env, size: int, camera: str) -> None:
    """Frame size and camera of a Meta-World env (its goal-observable constructor takes neither)."""
    import mujoco

    renderer = env.unwrapped.mujoco_renderer
    renderer.width = renderer.height = size
    camera_id = mujoco.mj_name2id(env.unwrapped.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if camera_id >= 0:
        renderer.camera_id = camera_id


def make_env(
    task: str, seed: int, *, fixed_goals: bool = False, render_mode: str | None = None, render_size: int = 480
) -> gym.Env:
    """Make one environment for `task`, seeded with `seed`.

    Meta-World tasks draw goal and object positions afresh at every reset (the paper's protocol),
    from a generator seeded by `seed`: the same seed gives bit-identical episode sequences.
    Episodes end by truncation at 500 steps; `info["success"]` is Meta-World's success flag.
    Other tasks are `gymnasium.make(task)`, reset once here with `seed` (and the action space seeded)
    so a caller that resets without a seed still gets the seed's episodes; `EnvPool` reseeds them
    identically at its first reset.
    """
    validate_task(task)
    if not is_metaworld_task(task):
        env = gym.make(task, render_mode=render_mode)
        if not isinstance(env.action_space, gym.spaces.Box):
            raise CuprlError(f"task {task!r} has action space {env.action_space}; cuprl needs a Box (continuous)")
        # Why: Gymnasium envs draw from an OS-entropy generator until their first seeded reset, so the
        # zoo builders' and analyses' unseeded resets gave different states on every run.
        env.reset(seed=seed)
        env.action_space.seed(seed)
        return env
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if fixed_goals:
            import metaworld  # noqa: F401  (registers the Meta-World/ ids)

            return gym.make("Meta-World/MT1", env_name=task, seed=seed, render_mode=render_mode)
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[task + _GOAL_OBSERVABLE_SUFFIX](seed=seed, render_mode=render_mode)
        if render_mode is not None:
            _set_camera(env, render_size, "corner2")
    env._freeze_rand_vec = False  # draw a new goal/object layout at every reset ...
    env.seeded_rand_vec = True  # ... from env.np_random, which the constructor seed fixed
    return env
