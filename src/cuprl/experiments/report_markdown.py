"""The report's text: report.md (tables, embedded figures, notices) and summary.json (the same numbers).

Paths are written relative to the report folder where they lie below it, so a copied or committed
report stays readable.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cuprl.experiments.report_runs import Groups, RunRecord
from cuprl.experiments.report_stats import ReportNumbers
from cuprl.experiments.verdict import ALPHA, MIN_SEEDS


@dataclass
class ReportFigures:
    """The figures a report embeds; `poi` is None without a reference method."""

    success: Path
    returns: Path
    iqm: Path
    poi: Path | None = None
    selection: list[tuple[str, str, Path]] = field(default_factory=list)
    ea: list[tuple[str, str, Path]] = field(default_factory=list)


def shown(path: Path, out: Path) -> str:
    """A run's path as the report shows it: relative to the report folder (`../runs/...` where it is not below
    it), so a committed report names no folder of the machine that made it and its links still work."""
    try:
        return Path(os.path.relpath(Path(path).resolve(), Path(out).resolve())).as_posix()
    except ValueError:  # another drive (Windows): nothing relative exists
        return str(path)


def interval_cell(lo: float, hi: float, digits: int = 2) -> str:
    """[lo, hi] for an unsigned statistic's interval; a point is not shown as an interval."""
    if lo == hi:
        return f"- (a point: {fmt(lo, digits)})"
    return f"[{fmt(lo, digits)}, {fmt(hi, digits)}]"


def ci_cell(ci: Sequence[float]) -> str:
    """An interval as a table cell; a point (every resample alike, or one run) is not shown as an interval."""
    lo, hi = ci
    if math.isnan(lo) or math.isnan(hi):
        return "-"
    return f"{lo:+.2f} (a point)" if lo == hi else f"[{lo:+.2f}, {hi:+.2f}]"


def pairs_cell(pairs: Sequence[int]) -> str:
    """'7 : 2 (0 tied)' -> the pairs of runs each arm wins, ties only where there are some."""
    wins, losses, ties = pairs
    return f"{wins} : {losses}" + (f" ({ties} tied)" if ties else "")


def fmt(x: float | None, digits: int = 2) -> str:
    """A table cell: `digits` decimals, '-' for a missing or NaN value."""
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def render_markdown(dirs: Sequence[str | Path], out: Path, runs: Sequence[RunRecord], groups: Groups,
                    labels: Sequence[str], reference: str | None, numbers: ReportNumbers, figures: ReportFigures,
                    notices: Sequence[str]) -> str:
    """report.md's text; `labels` in display order (the reference first)."""
    rel = lambda p: p.relative_to(out).as_posix()  # noqa: E731
    agg, cost = numbers.aggregate, numbers.wall_clock
    md = ["# cuprl report", "",
          f"{len(runs)} runs: {len(groups)} task(s) ({', '.join(groups)}), methods {', '.join(labels)}. "
          f"Inputs: {', '.join(f'`{shown(Path(d), out)}`' for d in dirs)}.", ""]
    if notices:
        md += ["Notices:", ""] + [f"- {n}" for n in notices] + [""]
    md += ["## Final success per task", "",
           "Mean over seeds at the last step every run of the task logged, with a 95% percentile-bootstrap CI "
           "across seeds.", "",
           "AUC is the success rate averaged over every evaluation up to that step (mean over seeds): at short "
           "budgets it separates methods whose final success is still 0.", "",
           "| task | method | seeds | at step | success | 95% CI | AUC | return |", "|---|---|---|---|---|---|---|---|"]
    for row in numbers.table:
        ci = ("- (1 seed)" if row["seeds"] < 2 else "- (no spread across seeds)" if row["lo"] == row["hi"]
              else f"[{fmt(row['lo'])}, {fmt(row['hi'])}]")
        md.append(f"| {row['task']} | {row['method']} | {row['seeds']} | {row['at_step']} | {fmt(row['success'])} | "
                  f"{ci} | {fmt(row['auc'])} | {fmt(row['return'], 1)} |")
    if numbers.comparisons:
        md += ["", f"## {reference} against each method, per task", "",
               f"Area under the success curve (AUC, as above) per run; {reference}'s mean minus the other's with a "
               "95% bootstrap interval (seeds resampled per arm) and Welch's t interval; the two-sided exact "
               "permutation p of the difference (Holm-adjusted across the tasks for each method where there are "
               f"several), and the pairs of runs ({reference} run, other run) each arm wins. Ahead / behind only "
               f"when p <= {ALPHA} and the bootstrap interval excludes 0; no verdict below {MIN_SEEDS} seeds per "
               "arm.", "",
               "| task | vs | seeds | AUC | AUC other | difference | bootstrap 95% CI | Welch 95% CI | p | Holm p "
               "| pairs won | verdict |",
               "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        md += [f"| {c['task']} | {c['other']} | {len(c['ref_auc'])} vs {len(c['other_auc'])} | {fmt(c['ref_mean'])} | "
               f"{fmt(c['other_mean'])} | {c['diff']:+.2f} | {ci_cell(c['diff_ci'])} | {ci_cell(c['welch_ci'])} | "
               f"{c['p']:.3f}{'' if c['p_exact'] else ' (MC)'} | "
               f"{'-' if c.get('p_holm') is None else format(c['p_holm'], '.3f')} | "
               f"{pairs_cell(c['pairs'])} | "
               f"{c['verdict']} |" for c in numbers.comparisons]
    md += ["", "## Success rate during training", "", f"![success rate]({rel(figures.success)})", "",
           "## Return during training", "", f"![return]({rel(figures.returns)})", "",
           "## Aggregate over tasks", "",
           f"Interquartile mean of the final success rate over all runs and tasks, 95% stratified-bootstrap CIs "
           f"({agg['reps']} resamples, {agg['backend']}). Methods with fewer tasks are aggregated over their own "
           "tasks.", "",
           "| method | IQM | 95% CI | tasks | runs per task |", "|---|---|---|---|---|"]
    md += [f"| {m} | {fmt(r['iqm'])} | {interval_cell(r['lo'], r['hi'])} | {r['tasks']} | {r['runs_per_task']} |"
           for m, r in ordered(agg["iqm"], labels).items()]
    md += ["", f"![aggregate IQM]({rel(figures.iqm)})", ""]
    if figures.poi is not None:
        md += ["## Probability of improvement", "",
               f"P({reference} > method): the chance that a run of {reference} ends with a higher success rate than "
               "a run of the other method on the same task (ties 1/2), averaged over their common tasks; 0.5 is a "
               "tie.", "",
               "| method | P(improvement) | 95% CI | tasks |", "|---|---|---|---|"]
        md += [f"| {m} | {fmt(r['poi'])} | {interval_cell(r['lo'], r['hi'])} | {r['tasks']} |"
               for m, r in agg["poi"].items()]
        md += ["", f"![probability of improvement]({rel(figures.poi)})", ""]
    md += ["## Wall-clock per env step", "",
           "Seconds per 1000 env steps (a run's `time_s` over its steps at its last row, evaluations and updates "
           "included), mean over runs; the ratio to SAC is taken task by task, then averaged. Runs that shared a "
           "machine with other runs also measure that sharing.", "",
           "| method | s / 1000 steps | vs SAC | runs |", "|---|---|---|---|"]
    md += [f"| {m} | {fmt(cost[m]['s_per_1k_steps'], 1)} | {fmt(cost[m]['vs_sac'])}x | {cost[m]['runs']} |"
           for m in labels if m in cost]
    md += [""]
    md += ["## CUP's guidance selection over training", ""]
    if figures.selection:
        md += ["Fraction of sampled states whose guidance is each candidate (mean over seeds).", ""]
        md += [f"![{task} {label} selection]({rel(p)})\n" for task, label, p in figures.selection]
    else:
        md += ["No run logged cup/select/* fractions.", ""]
    md += ["## Expected advantage along an episode at the end of training", ""]
    if figures.ea:
        md += ["Each source's soft expected advantage over the target policy (Eq. 7 scores) at every step of one "
               "deterministic evaluation episode; below 0 the source would not improve on the target.", ""]
        md += [f"![{task} {label} EA]({rel(p)})\n" for task, label, p in figures.ea]
    else:
        md += ["No run has analysis/ea_along_episode.csv (a sweep writes it when a CUP run finishes; or run "
               "`cuprl analyze-ea RUN_DIR`).", ""]
    md += ["## Runs", ""] + [f"- `{shown(r.path, out)}` ({r.task}, {r.label}, seed {r.seed}, {r.last_step} steps)"
                             for r in runs]
    return "\n".join(md) + "\n"


def ordered(rows: dict[str, dict], labels: Sequence[str]) -> dict[str, dict]:
    """`rows` in the display order of `labels` (methods without a row left out)."""
    return {m: rows[m] for m in labels if m in rows}


def summary_json(out: Path, runs: Sequence[RunRecord], groups: Groups, labels: Sequence[str], reference: str | None,
                 numbers: ReportNumbers, notices: Sequence[str]) -> dict:
    """summary.json's content; its figure list is every PNG below `out` at the time of the call."""
    return {"runs": len(runs), "tasks": list(groups), "methods": list(labels), "reference": reference,
            "table": numbers.table, "comparisons": numbers.comparisons, "aggregate": numbers.aggregate,
            "wall_clock": numbers.wall_clock,
            "figures": sorted(p.relative_to(out).as_posix() for p in out.rglob("*.png")), "notices": list(notices)}


def write_summary(path: Path, summary: dict) -> None:
    path.write_text(json.dumps(summary, indent=2, default=float) + "\n")
