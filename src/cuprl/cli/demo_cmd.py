"""`cuprl demo`: the main job, a real CUP-vs-SAC transfer run on Meta-World with zoo sources, several seeds."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated, Literal

from cuprl.cli.common import hint, parse
from cuprl.errors import CuprlError
from cuprl.experiments.demo import DemoConfig
from cuprl.validation import (
    check_device,
    check_positive_int,
    check_range,
    check_rate,
    check_seed,
)

_D = DemoConfig()  # the demo's own defaults: the options below start from them


@dataclass(frozen=True)
class DemoArgs:
    """Train CUP (with the zoo's source policies) and SAC, several seeds each, one process per core, then
    write a report folder: success curves with 95% bootstrap bands across seeds, CUP's selection
    fractions, expected advantages along an episode, the area under the success curve with its interval,
    P(CUP > SAC), a one-sentence verdict, and a video of a final CUP policy. About 19 min on 2 idle CPU
    cores with the defaults. An existing --out folder is continued (finished runs kept, interrupted ones
    resumed). CUP's and SAC's settings are the cpu preset's (cuprl train --help)."""

    target: Annotated[str, hint(metavar="TASK")] = _D.target
    """target task"""
    sources: Annotated[str, hint(metavar="SPECS")] = ",".join(_D.sources)
    """comma-separated source specs"""
    steps: int = _D.steps
    """env steps per run"""
    seeds: int = _D.seeds
    """seeds per method"""
    seed_start: int = _D.seed_start
    """first seed (--seed-start 3 runs seeds 3-5, a second group to check the verdict)"""
    preset: Literal["cpu", "paper"] = "cpu"
    """hyper-parameter preset"""
    device: str = _D.device
    """torch device of every run"""
    eval_every: int = _D.eval_every
    """env steps between evaluations"""
    eval_episodes: int = _D.eval_episodes
    """episodes per evaluation"""
    workers: Annotated[int, hint("the CPU cores, at most 8")] = _D.workers
    """parallel runs"""
    out: Annotated[str, hint(metavar="DIR")] = _D.out
    """report folder"""
    guided_exploration: Annotated[float | None, hint("the preset's", "FLOAT")] = None
    """probability of acting with the guidance policy's sample (beyond the paper)"""
    init_temperature: Annotated[float | None, hint("the preset's", "FLOAT")] = None
    """SAC's initial temperature for both arms"""
    video: bool = True
    """record a video of the final CUP policy (--no-video skips it)"""
    video_size: Annotated[int, hint(metavar="PX")] = _D.video_size
    """video frame width and height in pixels, 16-480 (software rendering costs ~0.04 CPU-s a frame at 256)"""

    def validate(self) -> None:
        for name in ("steps", "seeds", "eval_every", "eval_episodes", "workers"):
            check_positive_int(name, getattr(self, name))
        check_seed("seed_start", self.seed_start)
        video_size_ok = isinstance(self.video_size, int) and 16 <= self.video_size <= 480
        if not video_size_ok:  # Meta-World's offscreen buffer is 640x480 and the frames are square
            raise CuprlError(f"--video-size must be an integer in [16, 480], got {self.video_size}")
        if not [s for s in self.sources.split(",") if s.strip()]:
            raise CuprlError("--sources needs at least one source spec (e.g. zoo:reach-v3,zoo:push-v3; "
                             "cuprl sources list shows the shipped ones)")
        if self.guided_exploration is not None:
            check_range("guided_exploration", self.guided_exploration, 0.0, 1.0)
        if self.init_temperature is not None:
            check_rate("init_temperature", self.init_temperature)
        check_device(self.device)

    def demo_config(self) -> DemoConfig:
        cup = {} if self.guided_exploration is None else {"guided_exploration": self.guided_exploration}
        sac = {} if self.init_temperature is None else {"init_temperature": self.init_temperature}
        return DemoConfig(
            target=self.target, sources=tuple(s.strip() for s in self.sources.split(",") if s.strip()),
            steps=self.steps, seeds=self.seeds, seed_start=self.seed_start, preset=self.preset,
            device=self.device, out=self.out, eval_every=self.eval_every, eval_episodes=self.eval_episodes,
            workers=self.workers, video=self.video, video_size=self.video_size, cup_overrides=cup, sac_overrides=sac,
        )


def main(argv: Sequence[str]) -> int:
    from cuprl.experiments.demo import run_demo

    run_demo(parse(DemoArgs, argv, "cuprl demo").demo_config())
    return 0
