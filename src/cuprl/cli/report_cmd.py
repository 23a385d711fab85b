"""`cuprl report DIR...`: the paper's figures and statistics from run directories."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from tyro.conf import Positional

from cuprl.cli.common import hint, parse
from cuprl.errors import CuprlError
from cuprl.validation import check_positive_int, check_seed


@dataclass(frozen=True)
class ReportArgs:
    """Find run directories (by config.json) under each DIR and write REPORT_DIR/report.md with
    success-rate and return curves per task (95% bootstrap CIs across seeds), the IQM of final success
    with stratified-bootstrap CIs, the probability of improvement of CUP over each other method, CUP's
    selection fractions, and sources' expected advantage along an episode where recorded."""

    dirs: Annotated[Positional[tuple[Path, ...]], hint(metavar="DIR [DIR ...]", note="")]
    """run directories or folders holding them (e.g. experiments/main)"""
    out: Annotated[Path, hint(metavar="REPORT_DIR")]
    """report folder"""
    reference: Annotated[str | None, hint("cup, else a CUP variant", "METHOD")] = None
    """method the probability of improvement is computed for"""
    reps: int = 2000
    """bootstrap resamples for the aggregate CIs"""
    seed: int = 0
    """bootstrap seed"""

    def validate(self) -> None:
        if not self.dirs:
            raise CuprlError("name one or more run directories (DIR ...) to report on")
        check_positive_int("reps", self.reps)
        check_seed("seed", self.seed)


def main(argv: Sequence[str]) -> int:
    return run(parse(ReportArgs, argv, "cuprl report"))


def run(args: ReportArgs) -> int:
    from cuprl.experiments.paper_report import build_report

    build_report(list(args.dirs), args.out, reference=args.reference, reps=args.reps, seed=args.seed)
    return 0
