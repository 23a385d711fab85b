"""`cuprl analyze-ea RUN_DIR`: each source's expected advantage along one evaluation episode."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from tyro.conf import Positional

from cuprl.cli.common import hint, parse
from cuprl.validation import check_positive_int, check_seed


@dataclass(frozen=True)
class AnalyzeArgs:
    """Run one deterministic evaluation episode of a CUP run's latest checkpoint and record, per step,
    score(source) - score(target) of Eq. (7) for every source (the paper's Fig. "eval"): a CSV and a PNG."""

    run_dir: Annotated[Positional[Path], hint(metavar="RUN_DIR")]
    """a CUP run directory"""
    out: Annotated[Path | None, hint("RUN_DIR/analysis", "DIR")] = None
    """output folder"""
    seed: Annotated[int | None, hint("the run's evaluation seed", "INT")] = None
    """episode seed"""
    samples: int = 32
    """actions sampled per candidate to estimate its expected soft Q"""

    def validate(self) -> None:
        if self.seed is not None:
            check_seed("seed", self.seed)
        check_positive_int("samples", self.samples)


def main(argv: Sequence[str]) -> int:
    return run(parse(AnalyzeArgs, argv, "cuprl analyze-ea"))


def run(args: AnalyzeArgs) -> int:
    from cuprl.analysis.expected_advantage import ea_along_episode, write_ea

    rows = ea_along_episode(args.run_dir, args.seed, args.samples)
    csv_path, png_path = write_ea(rows, args.out or args.run_dir / "analysis", title=args.run_dir.name)
    print(f"{len(rows)} steps -> {csv_path}, {png_path}")
    return 0
