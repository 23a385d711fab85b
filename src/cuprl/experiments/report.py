"""Per-method summary rows of run directories (final/best/mean success, return, speed) as a markdown table.

Plain means, no intervals: the quick table of benchmarks/collect_runs.py. Experiment reports with
intervals, the demo's included, are cuprl.experiments.paper_report."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cuprl.training.rundir import read_metrics


def summarize(run_dir: Path) -> dict[str, float]:
    rows = read_metrics(run_dir)
    if not rows:
        return {}
    succ = [r["eval/success_rate"] for r in rows]
    return {
        "final_success": succ[-1],
        "best_success": float(np.nanmax(succ)),
        "mean_success": float(np.nanmean(succ)),
        "final_return": rows[-1]["eval/return"],
        "steps": rows[-1]["step"],
        "wall_s": rows[-1]["time_s"],
        "steps_per_s": rows[-1]["step"] / max(rows[-1]["time_s"], 1e-9),
    }


def summary_table(runs: dict[str, list[Path]]) -> list[dict]:
    table = []
    for method, dirs in runs.items():
        stats = [summarize(d) for d in dirs]
        stats = [s for s in stats if s]
        if not stats:
            continue
        row = {"method": method, "seeds": len(stats)}
        for k in stats[0]:
            row[k] = float(np.mean([s[k] for s in stats]))
        table.append(row)
    return table


def markdown_table(table: list[dict]) -> str:
    cols = ["method", "seeds", "final_success", "best_success", "mean_success", "final_return", "steps",
            "wall_s", "steps_per_s"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in table:
        cells = [r[c] if isinstance(r[c], str) else (f"{r[c]:.2f}" if isinstance(r[c], float) else str(r[c]))
                 for c in cols]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines)
