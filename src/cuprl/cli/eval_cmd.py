"""`cuprl eval RUN_DIR`: evaluate a run's exported policy; optionally record a video."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from tyro.conf import Positional

from cuprl.cli.common import hint, parse
from cuprl.validation import check_positive_int, check_seed


@dataclass(frozen=True)
class EvalArgs:
    """Evaluate RUN_DIR's exported policy (policy.safetensors) on the run's task with fresh goals and
    deterministic actions: success rate (info['success'] at any step) and mean return over the episodes;
    optionally record one more episode as a video."""

    run_dir: Annotated[Positional[Path], hint(metavar="RUN_DIR")]
    """a cuprl run directory (with policy.safetensors + policy.json)"""
    episodes: int = 10
    """evaluation episodes"""
    seed: Annotated[int | None, hint("the run's seed", "INT")] = None
    """evaluation seed"""
    video: Annotated[Path | None, hint("no video", "FILE")] = None
    """also record one episode to FILE.mp4 or FILE.gif"""

    def validate(self) -> None:
        check_positive_int("episodes", self.episodes)
        if self.seed is not None:
            check_seed("seed", self.seed)
        if self.video is not None:
            check_video_name(self.video)


def main(argv: Sequence[str]) -> int:
    return run(parse(EvalArgs, argv, "cuprl eval"))


def run(args: EvalArgs) -> int:
    from cuprl.policies.export import load_policy, read_card
    from cuprl.training.evaluate import actor_policy, evaluate
    from cuprl.training.rundir import read_config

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


def check_video_name(path: Path) -> None:
    """A .mp4/.gif file name, not a directory (no other file-system access: that is check_video_target's)."""
    from cuprl.errors import CuprlError

    if path.suffix not in (".mp4", ".gif"):
        raise CuprlError(f"--video must end in .mp4 or .gif, got {path.name}")
    if path.is_dir():
        raise CuprlError(f"--video {path} is a directory; give a file name ending in .mp4 or .gif")


def check_video_target(path: Path) -> None:
    """A .mp4/.gif path whose folder exists (or can be made) and is writable."""
    check_video_name(path)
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
