"""`cuprl report DIR...`: the paper's figures and statistics from run directories."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "report",
        help="figures and statistics (bootstrap CIs, IQM, probability of improvement) from run directories",
        description="Finds run directories (by config.json) under each DIR and writes REPORT_DIR/report.md with "
        "success-rate and return curves per task (95% bootstrap CIs across seeds), the IQM of final success "
        "with stratified-bootstrap CIs, the probability of improvement of CUP over each other method, CUP's "
        "selection fractions, and sources' expected advantage along an episode where recorded.",
    )
    p.add_argument("dirs", nargs="+", type=Path, help="run directories or folders holding them (e.g. experiments/main)")
    p.add_argument("--out", type=Path, required=True, help="report folder")
    p.add_argument("--reference", default=None,
                   help="method the probability of improvement is computed for (default: cup, else a CUP variant)")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap resamples for the aggregate CIs (default 2000)")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    p.add_argument("--no-rliable", action="store_true", help="use cuprl's numpy bootstrap even if rliable is installed")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from cuprl.errors import CuprlError
    from cuprl.experiments.paper_report import build_report

    if args.reps <= 0:
        raise CuprlError(f"--reps must be positive, got {args.reps}")
    build_report(args.dirs, args.out, reference=args.reference, reps=args.reps, use_rliable=not args.no_rliable,
                 seed=args.seed)
    return 0
