"""The report's figures (matplotlib, Agg): curves with bands, interval plots, selection and EA per method.

Figures only draw numbers computed elsewhere (`report_stats`), so drawing never changes a number.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cuprl.experiments.grid import task_dirname
from cuprl.experiments.report_runs import SUCCESS, Groups, RunRecord, read_run_ea
from cuprl.experiments.report_stats import Band

DPI = 110


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    _plt().close(fig)
    return path


def method_colors(labels: Sequence[str]) -> dict[str, tuple]:
    """One colour per method, in the order given (the reference first keeps its colour across reports)."""
    plt = _plt()
    cmap = plt.get_cmap("tab10" if len(labels) <= 10 else "tab20")
    return {m: cmap(i % cmap.N) for i, m in enumerate(labels)}


def plot_task_curves(bands: dict[str, dict[str, Band]], key: str, path: Path, colors: dict) -> Path:
    """One panel per task: mean over seeds and its 95% bootstrap band (across seeds) per method."""
    plt = _plt()
    n = len(bands)
    ncols = min(3, n)
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.6 * ncols, 3.3 * nrows + 0.6), squeeze=False)
    handles: dict[str, object] = {}
    for ax, (task, by) in zip(axes.ravel(), bands.items(), strict=False):
        for label, b in by.items():
            (line,) = ax.plot(b.steps, b.mean, color=colors[label], lw=1.6, marker="o" if len(b.steps) <= 30 else None,
                              ms=2.5)
            if b.seeds > 1:
                ax.fill_between(b.steps, b.lo, b.hi, color=colors[label], alpha=0.2, lw=0)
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
    return _save(fig, path)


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
    return _save(fig, path)


def plot_ea(records: Sequence[RunRecord], path: Path, title: str) -> Path | None:
    """Each source's expected advantage over the target along an episode, mean over the seeds that have one."""
    per = read_run_ea(records)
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
    return _save(fig, path)


def plot_per_method(groups: Groups, out: Path) -> tuple[list[tuple[str, str, Path]], list[tuple[str, str, Path]]]:
    """CUP's selection fractions (runs that logged cup/select/*) and the EA along an episode (runs with
    analysis/ea_along_episode.csv), one figure per task and method: (task, label, path) lists."""
    from cuprl.analysis.plots import plot_selection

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
    return selection, ea
