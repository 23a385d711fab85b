"""Offscreen videos of a policy (MuJoCo with MUJOCO_GL=egl; software rendering, without shadows, ~25 frames/s)."""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from cuprl.envs.factory import make_env
from cuprl.envs.pool import derive_seed
from cuprl.errors import CuprlError
from cuprl.training.evaluate import EVAL_TAG


def record_episode(
    policy: Callable[[np.ndarray], np.ndarray],
    task: str,
    seed: int,
    path: str | Path,
    *,
    every: int = 4,
    size: int = 256,
    fps: int = 20,
    shadows: bool = False,
) -> dict:
    """Render one evaluation episode (every `every`-th frame) to MP4 or GIF; returns its stats.

    Shadows are off unless `shadows`: with software rendering (no GPU) they cost three quarters of
    each frame (Meta-World at 256 px: 0.18 CPU-s a frame with them, 0.04 without).
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    import imageio.v2 as imageio

    path = Path(path)
    if path.suffix not in (".mp4", ".gif"):
        raise CuprlError(f"--video must end in .mp4 or .gif, got {path.name}")
    try:
        env = make_env(task, derive_seed(seed, EVAL_TAG, 0), render_mode="rgb_array", render_size=size)
        if not shadows:
            _no_shadows(env)
        obs, _ = env.reset()
        frames = [env.render()]
    except Exception as e:  # no GL context: EGL/OSMesa missing
        raise CuprlError(f"offscreen rendering is not available here ({type(e).__name__}: {e}); set MUJOCO_GL=egl") \
            from None
    ret, success, t = 0.0, 0.0, 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        while True:
            action = policy(np.asarray(obs, dtype=np.float32)[None])[0]
            obs, r, term, trunc, info = env.step(action.astype(np.float32))
            ret, success, t = ret + float(r), max(success, float(info.get("success", 0.0))), t + 1
            if t % every == 0:
                frames.append(env.render())
            if term or trunc:
                break
    env.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = [np.asarray(f)[::-1] if _upside_down(task) else np.asarray(f) for f in frames]
    if path.suffix == ".mp4":
        imageio.mimsave(path, frames, fps=fps, macro_block_size=1)
    else:
        imageio.mimsave(path, frames, duration=1000 / fps, loop=0)
    return {"path": str(path), "return": ret, "success": success, "frames": len(frames)}


def _no_shadows(env) -> None:
    """Stop a MuJoCo env's lights from casting shadows (a visual-only model field; dynamics unchanged)."""
    model = getattr(env.unwrapped, "model", None)
    if model is not None and hasattr(model, "light_castshadow"):
        model.light_castshadow[:] = 0


def _upside_down(task: str) -> bool:
    """MuJoCo's offscreen buffer is bottom-up for Meta-World's corner cameras."""
    from cuprl.envs.factory import is_metaworld_task

    return is_metaworld_task(task)
