"""`cuprl report`: the paper's figures and statistics from any set of run directories.

Runs are found recursively by their config.json, grouped by task and method label (the sweep's
variant name from experiment.json, else the algorithm), and turned into:
- success-rate and return curves, one panel per task, mean over seeds with a 95% percentile-
  bootstrap band (the paper's "95% bootstrapped confidence intervals");
- aggregate interquartile mean (IQM) of the final success rate with stratified-bootstrap CIs, and
  the probability that the reference method (CUP) improves on each other method (Agarwal et al. 2021);
- CUP's selection fractions over training per task, and each source's expected advantage along an
  evaluation episode for runs that have analysis/ea_along_episode.csv;
- report.md embedding every figure, and summary.json with the numbers.

`build_report` puts together the pieces, each with one job: `report_runs` (loading), `report_stats`
(every number, one numpy path), `report_figures` and `report_markdown` (rendering). Their public
names are re-exported here.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from cuprl.errors import CuprlError
from cuprl.experiments.report_figures import (
    method_colors,
    plot_ea,
    plot_intervals,
    plot_per_method,
    plot_task_curves,
)
from cuprl.experiments.report_markdown import ReportFigures, ordered, render_markdown, summary_json, write_summary
from cuprl.experiments.report_runs import (
    RETURN,
    SUCCESS,
    RunRecord,
    choose_reference,
    curve,
    default_label,
    find_runs,
    group_runs,
    read_ea,
)
from cuprl.experiments.report_stats import (
    ReportNumbers,
    aggregate,
    final_scores,
    report_numbers,
    score_matrix,
    wall_clock,
)

if TYPE_CHECKING:
    from rich.console import Console

__all__ = [
    "RETURN", "SUCCESS", "ReportFigures", "ReportNumbers", "RunRecord", "aggregate", "build_report",
    "choose_reference", "curve", "default_label", "final_scores", "find_runs", "group_runs", "plot_ea",
    "plot_intervals", "plot_task_curves", "read_ea", "score_matrix", "wall_clock",
]


def build_report(dirs: Sequence[str | Path], out: str | Path, reference: str | None = None, reps: int = 2_000,
                 seed: int = 0, console: Console | None = None) -> Path:
    """Write every figure, report.md and summary.json for the runs under `dirs` into `out`.

    The statistics are always `cuprl.experiments.stats` (one path, installed everywhere).
    """
    from rich.console import Console

    console = console or Console(stderr=True, soft_wrap=True)
    out = Path(out)
    runs, notices = find_runs(dirs)
    if not runs:
        raise CuprlError(f"no run with logged evaluations under {', '.join(map(str, dirs))} (looked for config.json)")
    out.mkdir(parents=True, exist_ok=True)
    groups = group_runs(runs)
    ref = choose_reference(runs, reference)
    labels = sorted({r.label for r in runs}, key=lambda m: (m != ref, m))
    numbers = report_numbers(groups, ref, {r.label: r.algo for r in runs}, reps=reps, seed=seed)
    agg = numbers.aggregate

    colors = method_colors(labels)
    figures = ReportFigures(
        success=plot_task_curves(numbers.success_bands, SUCCESS, out / "success_rate.png", colors),
        returns=plot_task_curves(numbers.return_bands, RETURN, out / "return.png", colors),
        iqm=plot_intervals(ordered(agg["iqm"], labels), "iqm", out / "aggregate_iqm.png",
                           "IQM of final success rate (95% stratified-bootstrap CI)", "IQM success rate", colors),
    )
    if agg["poi"]:
        figures.poi = plot_intervals(ordered(agg["poi"], labels), "poi", out / "probability_of_improvement.png",
                                     f"P({ref} > method), final success (95% CI)", "probability of improvement",
                                     colors, vline=0.5)
    elif ref is None:
        notices.append("no CUP run among these runs: no probability of improvement (choose one with --reference)")
    figures.selection, figures.ea = plot_per_method(groups, out)

    report = out / "report.md"
    report.write_text(render_markdown(dirs, out, runs, groups, labels, ref, numbers, figures, notices))
    summary = summary_json(out, runs, groups, labels, ref, numbers, notices)
    write_summary(out / "summary.json", summary)
    console.print(f"report: {report} ({len(summary['figures'])} figures, {len(runs)} runs)", highlight=False)
    return report
