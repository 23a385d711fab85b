"""`cuprl rank-sources`: which of my source policies help this target task? A report in minutes."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from cuprl.cli.common import hint, parse
from cuprl.errors import CuprlError
from cuprl.validation import check_positive_int, check_seed

# the library's defaults, repeated here so that `--help` pays for no torch (tests/test_rank_sources.py
# checks that they are the same)
DEFAULT_SOURCES = "zoo:reach-v3,zoo:push-v3,zoo:pick-place-v3"
DEFAULT_EPISODES = 10
DEFAULT_STEPS = 12_000
MAX_EPISODES = 1000
MAX_STEPS = 200_000


@dataclass(frozen=True)
class RankArgs:
    """Rank source policies for a target task before a long run: each source acting alone (success, return,
    distance from the early target policy's actions) beside what CUP's critic makes of it in a short CUP run
    (selection share, expected advantage). Writes OUT/ranking.csv, ranking.json and rank_sources.png, prints
    the ranked table and a one-line recommendation, and warns when the two rankings disagree. About 3 min on
    2 idle CPU cores with the defaults on Meta-World (docs/rank_sources.md)."""

    target: Annotated[str, hint(metavar="TASK")]
    """target task: a Meta-World v3 name or a Gymnasium id"""
    out: Annotated[Path, hint(metavar="DIR")]
    """report folder (the short CUP run goes to DIR/cup_run; a rerun reuses or extends it)"""
    sources: Annotated[str | None, hint(DEFAULT_SOURCES + "; with --run-dir, the run's", "SPECS")] = None
    """comma-separated source specs: zoo:TASK, scripted:TASK[:STD], random[:SEED], or a path"""
    episodes: int = DEFAULT_EPISODES
    """fresh-goal episodes per source, for each of deterministic and sampled actions"""
    steps: Annotated[int | None, hint(str(DEFAULT_STEPS), "N")] = None
    """env steps of the short CUP run (the cpu preset's); 0 skips it"""
    run_dir: Annotated[Path | None, hint(metavar="DIR")] = None
    """an existing CUP run to read the critic's view from, instead of a short run"""
    seed: int = 0
    """seed of the short run and of the acting-alone episodes"""

    def validate(self) -> None:
        check_positive_int("episodes", self.episodes)
        if self.episodes > MAX_EPISODES:
            raise CuprlError(f"--episodes {self.episodes} is more than rank-sources rolls out (at most "
                             f"{MAX_EPISODES} per source; default {DEFAULT_EPISODES})")
        if self.steps is not None:
            check_positive_int("steps", self.steps, minimum=0)
            if self.run_dir is not None:
                raise CuprlError("give --steps (a short CUP run) or --run-dir (an existing one), not both")
            if self.steps > MAX_STEPS:
                raise CuprlError(f"--steps {self.steps} is longer than rank-sources' short CUP run (at most "
                                 f"{MAX_STEPS}; default {DEFAULT_STEPS}); train a longer run with cuprl train and "
                                 "rank from it with --run-dir")
        if self.out.exists() and not self.out.is_dir():
            raise CuprlError(f"--out {self.out} is a file; --out names the report folder (made if missing)")
        check_seed("seed", self.seed)
        if self.sources is not None and not self.source_list():
            raise CuprlError("--sources needs at least one source spec (e.g. zoo:reach-v3,zoo:push-v3; "
                             "cuprl sources list shows the shipped ones)")

    def source_list(self) -> list[str]:
        return [s.strip() for s in (self.sources or "").split(",") if s.strip()]


def main(argv: Sequence[str]) -> int:
    for i, arg in enumerate(argv):  # tyro reads `--out ''` as the current folder: refused before it parses
        value = argv[i + 1] if arg == "--out" and i + 1 < len(argv) else arg.partition("=")[2] \
            if arg.startswith("--out=") else None
        if value is not None and not value.strip():
            raise CuprlError(f"--out must name a folder for the report, got {value!r}")
    args = parse(RankArgs, argv, "cuprl rank-sources")
    from cuprl.cli.train_cmd import Terminated, _sigterm_raises_terminated

    try:
        with _sigterm_raises_terminated():
            return run(args)
    except Terminated:  # the acting-alone child was stopped on the way out (rank_sources' `finally`)
        short_run = args.run_dir is None and args.steps != 0
        again = (f"continues the short CUP run in {args.out / 'cup_run'} from its checkpoint" if short_run
                 else "starts it again")
        print(f"cuprl: stopped by SIGTERM; rerunning the same command {again}", file=sys.stderr, flush=True)
        return 143


def run(args: RankArgs) -> int:
    import torch

    from cuprl.analysis.rank_sources import format_table, rank_sources, read_cup_run

    specs = args.source_list()
    if not specs and args.run_dir is not None:
        saved = read_cup_run(args.run_dir)
        specs = [s for item in saved["config"].get("sources", []) for s in item.split(",") if s.strip()]
        if not specs:
            raise CuprlError(f"--run-dir {args.run_dir} records no source specs (trained from Python objects); "
                             "pass --sources")
    specs = specs or DEFAULT_SOURCES.split(",")
    torch.set_num_threads(1)  # the cpu preset's: two threads contend on 2 cores (docs/design.md)

    def log(message: str) -> None:
        print(message, file=sys.stderr, flush=True)

    steps = DEFAULT_STEPS if args.steps is None else args.steps
    ranking = rank_sources(args.target, specs, args.out, episodes=args.episodes, steps=steps, seed=args.seed,
                           run_dir=args.run_dir, log=log)
    print(f"\n{args.target}: sources ranked by acting alone\n")
    print(format_table(ranking))
    for note in ranking.notes:
        print(f"note: {note}")
    if ranking.disagreement:
        print(f"WARNING: {ranking.disagreement}")
    print(f"recommendation: {ranking.recommendation}")
    print(f"-> {args.out / 'ranking.csv'}, {args.out / 'rank_sources.png'} ({ranking.settings['wall_s']:.0f} s)")
    return 0
