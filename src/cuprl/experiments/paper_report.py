"""`cuprl report`: the paper's figures and statistics from any set of run directories.

Runs are found recursively by their config.json, grouped by task and method label (the sweep's
variant name from experiment.json, else the algorithm), and turned into:
- success-rate and return curves, one panel per task, mean over seeds with a 95% percentile-
  bootstrap band (the paper's "95% bootstrapped confidence intervals");
- aggregate interquartile mean (IQM) of the final success rate with stratified-bootstrap CIs, and
  the probability that the reference method (CUP) improves on each other method (Agarwal et al.
  2021), with rliable when it is importable and cuprl's numpy implementation otherwise;
- CUP's selection fractions over training per task, and each source's expected advantage along an
  evaluation episode for runs that have analysis/ea_along_episode.csv;
- report.md embedding every figure, and summary.json with the numbers.

"Final" success is read at the last step every run of a task has logged, so a report of a sweep
still in progress compares methods at the same point of training.
"""

from __future__ import annotations

import csv
import json
import math
import warnings
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cuprl.errors import CuprlError
from cuprl.experiments import stats
from cuprl.experiments.grid import task_dirname
from cuprl.training.rundir import read_metrics

if TYPE_CHECKING:
    from rich.console import Console

SUCCESS, RETURN = "eval/success_rate", "eval/return"


@dataclass
class RunRecord:
    """One run directory as the report sees it."""

    path: Path
    task: str
    algo: str
    label: str
    experiment: str | None
    seed: int
    rows: list[dict[str, float]]

    def series(self, key: str) -> dict[int, float]:
        return {int(r["step"]): r.get(key, math.nan) for r in self.rows}

    @property
    def last_step(self) -> int:
        return int(self.rows[-1]["step"]) if self.rows else 0


def default_label(cfg: dict) -> str:
    """A run's label when no experiment named it: its algo, and for CUP the guided-exploration rate if any
    (a CUP arm that acts with the guidance is not the paper's CUP and must not be labelled as it)."""
    ge = float(cfg.get("cup", {}).get("guided_exploration", 0.0) or 0.0)
    return f"cup+ge{ge:g}" if cfg["algo"] == "cup" and ge > 0 else cfg["algo"]


def find_runs(dirs: Sequence[str | Path]) -> tuple[list[RunRecord], list[str]]:
    """Every run directory (holding config.json) under `dirs`, and notices about those left out."""
    paths: list[Path] = []
    for d in dirs:
        d = Path(d)
        if not d.exists():
            raise CuprlError(f"{d} does not exist")
        paths += [p.parent for p in ([d / "config.json"] if (d / "config.json").exists() else [])]
        paths += [p.parent for p in sorted(d.rglob("config.json")) if p.parent != d]
    runs, notices = [], []
    for path in dict.fromkeys(p.resolve() for p in paths):
        try:
            saved = json.loads((path / "config.json").read_text())
            cfg = saved["config"]
        except (json.JSONDecodeError, KeyError, OSError) as e:
            notices.append(f"{path}: unreadable config.json ({type(e).__name__}), left out")
            continue
        rows = read_metrics(path)
        if not rows:
            notices.append(f"{path}: no evaluation logged yet, left out")
            continue
        meta = {}
        if (path / "experiment.json").exists():
            try:
                meta = json.loads((path / "experiment.json").read_text())
            except json.JSONDecodeError:
                meta = {}
        runs.append(RunRecord(path, cfg["task"], cfg["algo"], meta.get("variant") or default_label(cfg),
                              meta.get("experiment"), int(cfg.get("seed", 0)), rows))
    # The same (task, label, seed) from two experiments are different runs: tell them apart.
    seen: dict[tuple[str, str, int], set] = defaultdict(set)
    for r in runs:
        seen[(r.task, r.label, r.seed)].add(r.experiment)
    if any(len(v) > 1 for v in seen.values()):
        for r in runs:
            if r.experiment:
                r.label = f"{r.experiment}/{r.label}"
    return runs, notices


def group_runs(runs: Sequence[RunRecord]) -> dict[str, dict[str, list[RunRecord]]]:
    """task -> label -> runs sorted by seed."""
    out: dict[str, dict[str, list[RunRecord]]] = defaultdict(lambda: defaultdict(list))
    for r in runs:
        out[r.task][r.label].append(r)
    return {t: {m: sorted(rs, key=lambda r: r.seed) for m, rs in sorted(by.items())} for t, by in sorted(out.items())}


def curve(records: Sequence[RunRecord], key: str) -> tuple[np.ndarray, np.ndarray]:
    """Steps (union over seeds) and values[seed, step], NaN where a seed has not logged that step."""
    per = [r.series(key) for r in records]
    steps = sorted(set().union(*per))
    return np.array(steps), np.array([[p.get(s, math.nan) for s in steps] for p in per], dtype=float)


def choose_reference(runs: Sequence[RunRecord], reference: str | None) -> str | None:
    labels = sorted({r.label for r in runs})
    if reference:
        if reference not in labels:
            raise CuprlError(f"--reference {reference!r} is not a method of these runs; they have {', '.join(labels)}")
        return reference
    cup = sorted({r.label for r in runs if r.algo == "cup"}, key=lambda m: (m.split("/")[-1] != "cup", m))
    return cup[0] if cup else None


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _colors(labels: Sequence[str]) -> dict[str, tuple]:
    plt = _plt()
    cmap = plt.get_cmap("tab10" if len(labels) <= 10 else "tab20")
    return {m: cmap(i % cmap.N) for i, m in enumerate(labels)}


def plot_task_curves(groups: dict[str, dict[str, list[RunRecord]]], key: str, path: Path, colors: dict,
                     rng: np.random.Generator) -> Path:
    """One panel per task: mean over seeds and its 95% bootstrap band (across seeds) per method."""
    plt = _plt()
    n = len(groups)
    ncols = min(3, n)
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.6 * ncols, 3.3 * nrows + 0.6), squeeze=False)
    handles: dict[str, object] = {}
    for ax, (task, by) in zip(axes.ravel(), groups.items(), strict=False):
        for label, recs in by.items():
            steps, vals = curve(recs, key)
            mean, lo, hi = stats.bootstrap_mean_band(vals, rng=rng)
            (line,) = ax.plot(steps, mean, color=colors[label], lw=1.6, marker="o" if len(steps) <= 30 else None,
                              ms=2.5)
            if vals.shape[0] > 1:
                ax.fill_between(steps, lo, hi, color=colors[label], alpha=0.2, lw=0)
            handles.setdefault(label, line)
        ax.set_title(task, fontsize=10)
        ax.set_xlabel("environment steps", fontsize=8)
        ax.set_ylabel(key.split("/")[-1].replace("_", " "), fontsize=8)
        if key == SUCCESS:
            ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=min(6, len(handles)), fontsize=8,
               frameon=False)
    fig.suptitle(f"{key.split('/')[-1].replace('_', ' ')}: mean over seeds, 95% bootstrap CI", fontsize=10)
    fig.tight_layout(rect=(0, 0.06 + 0.03 * math.ceil(len(handles) / 6), 1, 0.97))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def final_scores(groups: dict[str, dict[str, list[RunRecord]]], key: str = SUCCESS
                 ) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, int]]:
    """label -> task -> per-seed score at the task's last common step; and that step per task."""
    scores: dict[str, dict[str, np.ndarray]] = defaultdict(dict)
    at: dict[str, int] = {}
    for task, by in groups.items():
        step = min(r.last_step for recs in by.values() for r in recs)
        at[task] = step
        for label, recs in by.items():
            vals = []
            for r in recs:
                logged = [s for s in r.series(key) if s <= step]
                vals.append(r.series(key)[max(logged)] if logged else math.nan)
            scores[label][task] = np.array(vals, dtype=float)
    return dict(scores), at


def wall_clock(groups: dict[str, dict[str, list[RunRecord]]]) -> dict[str, dict[str, float]]:
    """Per method: mean wall-clock seconds per 1000 env steps (time_s over steps at each run's last row,
    evaluations included) across its runs, and the ratio to SAC's on the same tasks when SAC ran."""
    per: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for task, by in groups.items():
        for label, recs in by.items():
            for r in recs:
                t, n = r.rows[-1].get("time_s", math.nan), r.last_step
                if n > 0 and math.isfinite(t):
                    per[label][task].append(1000.0 * t / n)
    sac = {task: float(np.mean(v)) for task, v in per.get("sac", {}).items()}
    out = {}
    for label, by_task in per.items():
        cost = float(np.mean([c for v in by_task.values() for c in v]))
        common = [t for t in by_task if t in sac]
        ratio = float(np.mean([np.mean(by_task[t]) / sac[t] for t in common])) if common else math.nan
        out[label] = {"s_per_1k_steps": cost, "vs_sac": ratio, "runs": sum(len(v) for v in by_task.values())}
    return out


def score_matrix(per_task: dict[str, np.ndarray], tasks: Sequence[str]) -> np.ndarray:
    """(runs x tasks) with the first k seeds of every task, k the fewest any task has (rliable's layout)."""
    k = min(len(per_task[t]) for t in tasks)
    return np.stack([per_task[t][:k] for t in tasks], axis=1)


def aggregate(scores: dict[str, dict[str, np.ndarray]], reference: str | None, reps: int = 2_000,
              use_rliable: bool = True, seed: int = 0) -> dict:
    """IQM per method and probability of improvement of `reference` over every other method, with CIs."""
    rly = metrics = None
    notice = None
    if use_rliable:
        try:
            from rliable import library as rly
            from rliable import metrics
        except Exception as e:  # ImportError, or rliable's own import failing (e.g. pandas 3 with arch)
            notice = (f"rliable is not importable ({type(e).__name__}); IQM and probability of improvement use "
                      "cuprl's numpy stratified bootstrap (same estimator)")
    else:
        notice = "rliable not used (--no-rliable); IQM and probability of improvement use cuprl's numpy bootstrap"
    backend = "rliable" if rly is not None else "numpy"

    def interval(mats: list[np.ndarray], kind: str) -> tuple[float, float, float]:
        nonlocal backend, notice
        if rly is not None and metrics is not None and backend == "rliable":
            try:
                fn = ((lambda x: np.array([metrics.aggregate_iqm(x)])) if kind == "iqm"
                      else (lambda x, y: np.array([metrics.probability_of_improvement(x, y)])))
                with warnings.catch_warnings():  # arch deprecates the RandomState rliable hands it
                    warnings.simplefilter("ignore", FutureWarning)
                    point, ci = rly.get_interval_estimates({"m": mats if kind == "poi" else mats[0]}, fn, reps=reps,
                                                           random_state=np.random.RandomState(seed))
                return float(point["m"][0]), float(ci["m"][0][0]), float(ci["m"][1][0])
            except Exception as e:
                backend = "numpy"
                notice = f"rliable failed on these scores ({type(e).__name__}: {e}); used cuprl's numpy bootstrap"
        return stats.stratified_bootstrap_ci(mats, kind, reps=reps, rng=seed)

    iqm_rows = {}
    for label, per_task in scores.items():
        tasks = sorted(t for t, v in per_task.items() if len(v) and not np.isnan(v).all())
        if not tasks:
            continue
        m = score_matrix(per_task, tasks)
        point, lo, hi = interval([m], "iqm")
        iqm_rows[label] = {"iqm": point, "lo": lo, "hi": hi, "tasks": len(tasks), "runs_per_task": m.shape[0]}
    poi_rows = {}
    if reference is not None and reference in scores:
        for label, per_task in scores.items():
            if label == reference:
                continue
            tasks = sorted(set(per_task) & set(scores[reference]))
            if not tasks:
                continue
            x, y = score_matrix(scores[reference], tasks), score_matrix(per_task, tasks)
            point, lo, hi = interval([x, y], "poi")
            poi_rows[label] = {"poi": point, "lo": lo, "hi": hi, "tasks": len(tasks)}
    return {"backend": backend, "notice": notice, "reference": reference, "reps": reps, "iqm": iqm_rows,
            "poi": poi_rows}


def plot_intervals(rows: dict[str, dict], key: str, path: Path, title: str, xlabel: str, colors: dict,
                   vline: float | None = None) -> Path:
    """Point estimates with their CIs as horizontal bars, one row per method (rliable's style)."""
    plt = _plt()
    labels = list(rows)
    fig, ax = plt.subplots(figsize=(6, 0.45 * max(len(labels), 1) + 1.4))
    for i, label in enumerate(labels):
        r = rows[label]
        ax.barh(i, r["hi"] - r["lo"], left=r["lo"], height=0.6, color=colors.get(label, "C0"), alpha=0.75)
        ax.plot([r[key]] * 2, [i - 0.3, i + 0.3], color="k", lw=2)
    if vline is not None:
        ax.axvline(vline, color="gray", ls="--", lw=1)
    ax.set_yticks(range(len(labels)), labels, fontsize=8)
    ax.set_xlim(-0.02, 1.02)
    ax.set_xlabel(xlabel, fontsize=9)
    ax.set_title(title, fontsize=10)
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def read_ea(path: Path) -> dict[str, np.ndarray]:
    with path.open() as f:
        rows = list(csv.DictReader(f))
    return {k[3:]: np.array([float(r[k]) for r in rows]) for k in (rows[0] if rows else {}) if k.startswith("ea/")}


def plot_ea(records: Sequence[RunRecord], path: Path, title: str) -> Path | None:
    """Each source's expected advantage over the target along an episode, mean over the seeds that have one."""
    per = [read_ea(r.path / "analysis" / "ea_along_episode.csv") for r in records
           if (r.path / "analysis" / "ea_along_episode.csv").exists()]
    per = [p for p in per if p]
    if not per:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 3.4))
    for name in sorted(set().union(*per)):
        series = [p[name] for p in per if name in p]
        n = min(len(s) for s in series)
        ax.plot(np.arange(n), np.mean([s[:n] for s in series], axis=0), lw=1.2, label=name)
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlabel("environment step in the episode")
    ax.set_ylabel("expected advantage over target")
    ax.set_title(f"{title} ({len(per)} seed{'s' * (len(per) > 1)})", fontsize=10)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _shown(path: Path, out: Path) -> str:
    """A run's path as the report shows it: relative to the report folder when below it (so a copied or
    committed report stays readable), else as given."""
    try:
        return Path(path).resolve().relative_to(Path(out).resolve()).as_posix()
    except ValueError:
        return str(path)


def _fmt(x: float, digits: int = 2) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def build_report(dirs: Sequence[str | Path], out: str | Path, reference: str | None = None, reps: int = 2_000,
                 use_rliable: bool = True, seed: int = 0, console: Console | None = None) -> Path:
    """Write every figure, report.md and summary.json for the runs under `dirs` into `out`."""
    from rich.console import Console

    from cuprl.analysis.plots import plot_selection

    console = console or Console(stderr=True, soft_wrap=True)
    out = Path(out)
    runs, notices = find_runs(dirs)
    if not runs:
        raise CuprlError(f"no run with logged evaluations under {', '.join(map(str, dirs))} (looked for config.json)")
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    groups = group_runs(runs)
    ref = choose_reference(runs, reference)
    labels = sorted({r.label for r in runs}, key=lambda m: (m != ref, m))
    colors = _colors(labels)
    algo_of = {r.label: r.algo for r in runs}

    figures: dict[str, Path] = {}
    figures["success"] = plot_task_curves(groups, SUCCESS, out / "success_rate.png", colors, rng)
    figures["return"] = plot_task_curves(groups, RETURN, out / "return.png", colors, rng)
    scores, at = final_scores(groups, SUCCESS)
    returns, _ = final_scores(groups, RETURN)
    agg = aggregate(scores, ref, reps=reps, use_rliable=use_rliable, seed=seed)
    if agg["notice"]:
        notices.append(agg["notice"])
        console.print(f"notice: {agg['notice']}", highlight=False)
    ordered_iqm = {m: agg["iqm"][m] for m in labels if m in agg["iqm"]}
    figures["iqm"] = plot_intervals(ordered_iqm, "iqm", out / "aggregate_iqm.png",
                                    "IQM of final success rate (95% stratified-bootstrap CI)", "IQM success rate",
                                    colors)
    if agg["poi"]:
        ordered_poi = {m: agg["poi"][m] for m in labels if m in agg["poi"]}
        figures["poi"] = plot_intervals(ordered_poi, "poi", out / "probability_of_improvement.png",
                                        f"P({ref} > method), final success (95% CI)", "probability of improvement",
                                        colors, vline=0.5)
    elif ref is None:
        notices.append("no CUP run among these runs: no probability of improvement (choose one with --reference)")
    selection: list[tuple[str, str, Path]] = []
    ea: list[tuple[str, str, Path]] = []
    for task, by in groups.items():
        for label, recs in by.items():
            stem = f"{task_dirname(task)}_{label.replace('/', '_')}.png"
            if any(k.startswith("cup/select/") for r in recs for k in r.rows[-1]):
                seeds = f"{len(recs)} seed{'s' * (len(recs) > 1)}"
                p = plot_selection([r.path for r in recs], out / "selection" / stem,
                                   title=f"{task}: {label} guidance selection ({seeds})")
                selection.append((task, label, p))
            p2 = plot_ea(recs, out / "ea" / stem, title=f"{task}: {label}, at the end of training")
            if p2 is not None:
                ea.append((task, label, p2))

    rel = lambda p: p.relative_to(out).as_posix()  # noqa: E731
    md = ["# cuprl report", "",
          f"{len(runs)} runs: {len(groups)} task(s) ({', '.join(groups)}), methods {', '.join(labels)}. "
          f"Inputs: {', '.join(f'`{_shown(Path(d), out)}`' for d in dirs)}.", ""]
    if notices:
        md += ["Notices:", ""] + [f"- {n}" for n in notices] + [""]
    md += ["## Final success per task", "",
           "Mean over seeds at the last step every run of the task logged, with a 95% percentile-bootstrap CI "
           "across seeds.", "",
           "AUC is the success rate averaged over every evaluation up to that step (mean over seeds): at short "
           "budgets it separates methods whose final success is still 0.", "",
           "| task | method | seeds | at step | success | 95% CI | AUC | return |", "|---|---|---|---|---|---|---|---|"]
    table = []
    for task, by in groups.items():
        for label in by:
            s = scores[label][task]
            lo, hi = stats.percentile_bootstrap_ci(s, rng=rng)
            ret = float(np.nanmean(returns[label][task]))
            auc = float(np.nanmean([np.nanmean([v for k, v in r.series(SUCCESS).items() if k <= at[task]])
                                    for r in by[label]]))
            table.append({"task": task, "method": label, "algo": algo_of[label], "seeds": int(len(s)),
                          "at_step": at[task], "success": float(np.nanmean(s)), "lo": lo, "hi": hi, "auc": auc,
                          "return": ret})
            ci = f"[{_fmt(lo)}, {_fmt(hi)}]" if len(s) > 1 else "- (1 seed)"
            md.append(f"| {task} | {label} | {len(s)} | {at[task]} | {_fmt(float(np.nanmean(s)))} | {ci} | "
                      f"{_fmt(auc)} | {_fmt(ret, 1)} |")
    md += ["", "## Success rate during training", "", f"![success rate]({rel(figures['success'])})", "",
           "## Return during training", "", f"![return]({rel(figures['return'])})", "",
           "## Aggregate over tasks", "",
           f"Interquartile mean of the final success rate over all runs and tasks, 95% stratified-bootstrap CIs "
           f"({reps} resamples, {agg['backend']}). Methods with fewer tasks are aggregated over their own tasks.", "",
           "| method | IQM | 95% CI | tasks | runs per task |", "|---|---|---|---|---|"]
    md += [f"| {m} | {_fmt(r['iqm'])} | [{_fmt(r['lo'])}, {_fmt(r['hi'])}] | {r['tasks']} | {r['runs_per_task']} |"
           for m, r in ordered_iqm.items()]
    md += ["", f"![aggregate IQM]({rel(figures['iqm'])})", ""]
    if "poi" in figures:
        md += ["## Probability of improvement", "",
               f"P({ref} > method): the chance that a run of {ref} ends with a higher success rate than a run of the "
               "other method on the same task (ties 1/2), averaged over their common tasks; 0.5 is a tie.", "",
               "| method | P(improvement) | 95% CI | tasks |", "|---|---|---|---|"]
        md += [f"| {m} | {_fmt(r['poi'])} | [{_fmt(r['lo'])}, {_fmt(r['hi'])}] | {r['tasks']} |"
               for m, r in agg["poi"].items()]
        md += ["", f"![probability of improvement]({rel(figures['poi'])})", ""]
    cost = wall_clock(groups)
    md += ["## Wall-clock per env step", "",
           "Seconds per 1000 env steps (a run's `time_s` over its steps at its last row, evaluations and updates "
           "included), mean over runs; the ratio to SAC is taken task by task, then averaged. Runs that shared a "
           "machine with other runs also measure that sharing.", "",
           "| method | s / 1000 steps | vs SAC | runs |", "|---|---|---|---|"]
    md += [f"| {m} | {_fmt(cost[m]['s_per_1k_steps'], 1)} | {_fmt(cost[m]['vs_sac'])}x | {cost[m]['runs']} |"
           for m in labels if m in cost]
    md += [""]
    md += ["## CUP's guidance selection over training", ""]
    if selection:
        md += ["Fraction of sampled states whose guidance is each candidate (mean over seeds).", ""]
        md += [f"![{task} {label} selection]({rel(p)})\n" for task, label, p in selection]
    else:
        md += ["No run logged cup/select/* fractions.", ""]
    md += ["## Expected advantage along an episode at the end of training", ""]
    if ea:
        md += ["Each source's soft expected advantage over the target policy (Eq. 7 scores) at every step of one "
               "deterministic evaluation episode; below 0 the source would not improve on the target.", ""]
        md += [f"![{task} {label} EA]({rel(p)})\n" for task, label, p in ea]
    else:
        md += ["No run has analysis/ea_along_episode.csv (a sweep writes it when a CUP run finishes; or run "
               "`cuprl analyze-ea RUN_DIR`).", ""]
    md += ["## Runs", ""] + [f"- `{_shown(r.path, out)}` ({r.task}, {r.label}, seed {r.seed}, {r.last_step} steps)"
                             for r in runs]
    report = out / "report.md"
    report.write_text("\n".join(md) + "\n")
    summary = {"runs": len(runs), "tasks": list(groups), "methods": labels, "reference": ref, "table": table,
               "aggregate": agg, "wall_clock": cost, "figures": sorted(rel(p) for p in out.rglob("*.png")),
               "notices": notices}
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    console.print(f"report: {report} ({len(summary['figures'])} figures, {len(runs)} runs)", highlight=False)
    return report
