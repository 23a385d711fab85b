"""`cuprl demo`: the main job, a real CUP-vs-SAC transfer run on Meta-World with zoo sources, several seeds."""

from __future__ import annotations

import argparse

from cuprl.experiments.demo import DEFAULT_SOURCES, DEFAULT_TARGET, DemoConfig


def register(sub: argparse._SubParsersAction) -> None:
    d = DemoConfig()
    p = sub.add_parser(
        "demo",
        help="train CUP and SAC (3 seeds each) on Meta-World with shipped sources; report and verdict",
        description="Trains CUP (with the zoo's source policies) and SAC, several seeds each, one process per core, "
        "then writes a report folder: success curves with 95%% bootstrap bands across seeds, CUP's selection "
        "fractions, expected advantages along an episode, the area under the success curve with its interval, "
        "P(CUP > SAC), a one-sentence verdict, and a video of a final CUP policy. About 15-20 min on 2 CPU cores "
        "with the defaults. An existing --out folder is continued (finished runs kept, interrupted ones resumed). "
        "CUP's and SAC's settings are the cpu preset's (cuprl train --help).",
    )
    p.add_argument("--target", default=DEFAULT_TARGET, help=f"target task (default {DEFAULT_TARGET})")
    p.add_argument("--sources", default=",".join(DEFAULT_SOURCES),
                   help=f"comma-separated source specs (default {','.join(DEFAULT_SOURCES)})")
    p.add_argument("--steps", type=int, default=d.steps, help=f"env steps per run (default {d.steps})")
    p.add_argument("--seeds", type=int, default=d.seeds, help=f"seeds per method (default {d.seeds})")
    p.add_argument("--seed-start", type=int, default=d.seed_start,
                   help="first seed (default 0; --seed-start 3 runs seeds 3-5, a second group to check the verdict)")
    p.add_argument("--preset", choices=("cpu", "paper"), default="cpu", help="hyper-parameter preset (default cpu)")
    p.add_argument("--device", default="cpu", help="torch device of every run (default cpu)")
    p.add_argument("--eval-every", type=int, default=d.eval_every,
                   help=f"env steps between evaluations (default {d.eval_every})")
    p.add_argument("--eval-episodes", type=int, default=d.eval_episodes,
                   help=f"episodes per evaluation (default {d.eval_episodes})")
    p.add_argument("--workers", type=int, default=d.workers, help="parallel runs (default: CPU cores)")
    p.add_argument("--out", default="demo", help="report folder (default ./demo)")
    p.add_argument("--guided-exploration", type=float, default=None,
                   help="probability of acting with the guidance policy's sample (beyond the paper; default: the "
                   "preset's)")
    p.add_argument("--init-temperature", type=float, default=None,
                   help="SAC's initial temperature for both arms (default: the preset's)")
    p.add_argument("--no-video", action="store_true", help="skip the video of the final CUP policy")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from cuprl.errors import CuprlError
    from cuprl.experiments.demo import run_demo

    for name in ("steps", "seeds", "eval_every", "eval_episodes", "workers"):
        if getattr(args, name) <= 0:
            raise CuprlError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if args.seed_start < 0:
        raise CuprlError(f"--seed-start must be >= 0, got {args.seed_start}")
    cup = {} if args.guided_exploration is None else {"guided_exploration": args.guided_exploration}
    sac = {} if args.init_temperature is None else {"init_temperature": args.init_temperature}
    demo = DemoConfig(
        target=args.target, sources=tuple(s.strip() for s in args.sources.split(",") if s.strip()),
        steps=args.steps, seeds=args.seeds, seed_start=args.seed_start, preset=args.preset, device=args.device,
        out=args.out, eval_every=args.eval_every, eval_episodes=args.eval_episodes, workers=args.workers,
        video=not args.no_video, cup_overrides=cup, sac_overrides=sac,
    )
    run_demo(demo)
    return 0
