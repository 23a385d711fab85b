"""Figures from run directories: success-rate curves per method, CUP's selection fractions."""

from __future__ import annotations

import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np

from cuprl.training.rundir import read_metrics


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def curves_by_method(runs: dict[str, list[Path]], key: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """method -> (steps, values[seed, step]) on the steps every seed of that method has logged."""
    out = {}
    for method, dirs in runs.items():
        per_seed = [{int(r["step"]): r.get(key, np.nan) for r in read_metrics(d)} for d in dirs]
        per_seed = [p for p in per_seed if p]
        if not per_seed:
            continue
        steps = sorted(set.intersection(*(set(p) for p in per_seed)))
        out[method] = (np.array(steps), np.array([[p[s] for s in steps] for p in per_seed], dtype=float))
    return out


def plot_curves(runs: dict[str, list[Path]], path: Path, key: str = "eval/success_rate", title: str = "") -> Path:
    """Mean over seeds, with the min-max band when there are several seeds."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for method, (steps, vals) in curves_by_method(runs, key).items():
        mean = np.nanmean(vals, axis=0)
        ax.plot(steps, mean, marker="o", ms=3, label=f"{method} ({vals.shape[0]} seed{'s' * (vals.shape[0] > 1)})")
        if vals.shape[0] > 1:
            ax.fill_between(steps, np.nanmin(vals, 0), np.nanmax(vals, 0), alpha=0.2)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(key.split("/")[-1].replace("_", " "))
    if key.endswith("success_rate"):
        ax.set_ylim(-0.03, 1.03)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def selection_fractions(run_dirs: list[Path]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Steps and, per candidate, the fraction of sampled states whose guidance it was (mean over seeds)."""
    per = defaultdict(list)
    steps: list[int] = []
    for d in run_dirs:
        rows = read_metrics(d)
        steps = [int(r["step"]) for r in rows] if not steps else steps
        for key in {k for r in rows for k in r if k.startswith("cup/select/")}:
            per[key[len("cup/select/"):]].append([r.get(key, np.nan) for r in rows][: len(steps)])
    n = min((len(v) for vals in per.values() for v in vals), default=0)
    with warnings.catch_warnings():  # an evaluation before any selection was logged is NaN, not a warning
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.array(steps[:n]), {k: np.nanmean([v[:n] for v in vals], axis=0) for k, vals in per.items()}


def plot_selection(run_dirs: list[Path], path: Path, title: str = "") -> Path:
    plt = _plt()
    steps, fractions = selection_fractions(run_dirs)
    fig, ax = plt.subplots(figsize=(6, 3.6))
    if len(steps):
        names = sorted(fractions, key=lambda k: (k == "target", k))
        ax.stackplot(steps, [fractions[k] for k in names], labels=names, alpha=0.85)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("fraction of states guided by")
    ax.set_ylim(0, 1)
    ax.set_title(title or "CUP guidance selection over training", fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
