"""`cuprl eval RUN_DIR`: evaluate a run's exported policy; optionally record a video."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval",
        help="evaluate a run's exported policy (deterministic actions), optionally record a video",
        description="Evaluate RUN_DIR's policy.safetensors on the run's task with fresh goals: success rate "
        "(info['success'] at any step) and mean return over N episodes.",
    )
    p.add_argument("run_dir", type=Path, help="a cuprl run directory (with policy.safetensors + policy.json)")
    p.add_argument("--episodes", type=int, default=10, help="evaluation episodes (default 10)")
    p.add_argument("--seed", type=int, default=None, help="evaluation seed (default: the run's seed)")
    p.add_argument("--video", type=Path, default=None, help="also record one episode to FILE.mp4 or FILE.gif")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from cuprl.errors import CuprlError
    from cuprl.policies.export import load_policy, read_card
    from cuprl.training.evaluate import actor_policy, evaluate
    from cuprl.training.rundir import read_config

    if args.episodes <= 0:
        raise CuprlError(f"--episodes must be positive, got {args.episodes}")
    saved = read_config(args.run_dir)["config"]
    if args.video:  # before the evaluation, not after it
        check_video_target(args.video)
        check_rendering(saved["task"])
    if read_card(args.run_dir)["kind"] == "multipolar":
        # MULTIPOLAR acts through its sources: rebuilt from the specs its card lists
        from cuprl.learners.multipolar import load_multipolar_policy

        actor, card = load_multipolar_policy(args.run_dir)
    else:
        actor, card = load_policy(args.run_dir)
    seed = saved["seed"] if args.seed is None else args.seed
    policy = actor_policy(actor)
    result = evaluate(policy, saved["task"], seed, args.episodes, fixed_goals=saved.get("fixed_goals", False))
    print(f"{saved['task']}: success {result.success_rate:.2f}, return {result.mean_return:.1f} "
          f"over {args.episodes} episodes ({card.get('name', args.run_dir.name)})")
    if args.video:
        from cuprl.analysis.video import record_episode

        v = record_episode(policy, saved["task"], seed, args.video)
        print(f"video: {v['path']} ({v['frames']} frames, success {v['success']:.0f}, return {v['return']:.1f})")
    return 0


def check_video_target(path: Path) -> None:
    """A .mp4/.gif path whose folder exists (or can be made) and is writable."""

    from cuprl.errors import CuprlError

    if path.suffix not in (".mp4", ".gif"):
        raise CuprlError(f"--video must end in .mp4 or .gif, got {path.name}")
    if path.is_dir():
        raise CuprlError(f"--video {path} is a directory; give a file name ending in .mp4 or .gif")
    from cuprl.training.rundir import check_writable_folder

    check_writable_folder(path.parent, f"--video {path}")


def check_rendering(task: str) -> None:
    """Render one frame of `task` offscreen, or say what is missing for this kind of env."""
    import os

    from cuprl.envs.factory import is_metaworld_task, make_env
    from cuprl.errors import CuprlError

    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        env = make_env(task, 0, render_mode="rgb_array", render_size=64)
        env.reset(seed=0)
        frame = env.render()
        env.close()
    except CuprlError:
        raise
    except Exception as e:
        text = f"{type(e).__name__}: {e}".splitlines()[0]
        if "pygame" in text.lower():
            raise CuprlError(f"--video: rendering {task} needs pygame ({text}); "
                             "pip install \"gymnasium[classic-control]\"") from None
        if is_metaworld_task(task) or "mujoco" in text.lower() or "gl" in text.lower():
            raise CuprlError(
                f"--video: offscreen MuJoCo rendering is not available here ({text}); MUJOCO_GL="
                f"{os.environ.get('MUJOCO_GL')}: egl needs libEGL (apt-get install libegl1), osmesa needs "
                "libOSMesa (apt-get install libosmesa6); see docs/install.md") from None
        raise CuprlError(f"--video: {task} cannot render frames ({text})") from None
    if frame is None:
        raise CuprlError(f"--video: {task} returns no frames in rgb_array mode")
