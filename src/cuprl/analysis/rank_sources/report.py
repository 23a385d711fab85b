"""Output: ranking.csv, ranking.json, rank_sources.png (and the EA along one episode), and the plain-text
table the command prints."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from cuprl.analysis.rank_sources.ranking import SourceRanking, _finite
from cuprl.analysis.rank_sources.settings import CSV_COLUMNS
from cuprl.learners.cup import TARGET


def _cell(v: Any) -> Any:
    return "" if isinstance(v, float) and not math.isfinite(v) else "" if v is None else v


def write_ranking(ranking: SourceRanking, out: Path) -> list[Path]:
    """ranking.csv (CSV_COLUMNS; empty cells where not measured), ranking.json, rank_sources.png and,
    with CUP evidence, ea_along_episode.csv/png."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "ranking.csv", out / "ranking.json", out / "rank_sources.png"]
    with paths[0].open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(CSV_COLUMNS))
        w.writeheader()
        w.writerows({k: _cell(v) for k, v in row.items()} for row in ranking.table())
    paths[1].write_text(json.dumps(ranking.to_dict(), indent=2, default=_json_default) + "\n")
    plot_ranking(ranking, paths[2])
    if ranking.cup is not None and ranking.cup.ea_rows:
        from cuprl.analysis.expected_advantage import write_ea

        paths += list(write_ea(ranking.cup.ea_rows, out, title=f"{ranking.target}: EA along one episode"))
    return paths


def _json_default(o: Any) -> Any:
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(type(o).__name__)


def plot_ranking(ranking: SourceRanking, path: Path) -> None:
    """Left: each candidate's selection share over the CUP run. Right: each source's return acting alone
    (deterministic and sampled), its success rate written beside it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 3.8), gridspec_kw={"width_ratios": [1.2, 1]})
    names = [r.source for r in ranking.rows]
    colours = {n: f"C{i}" for i, n in enumerate(names)}
    if ranking.cup is not None and ranking.cup.history:
        history = ranking.cup.history
        steps = [h["step"] for h in history]
        for n in [*names, TARGET]:
            left.plot(steps, [h[n] for h in history], label=n, color=colours.get(n, "k"),
                      ls="-" if n != TARGET else "--", lw=1.4)
        left.axvline(ranking.cup.kl_start, color="grey", lw=0.8, ls=":")
        lo, hi = ranking.cup.rows_used
        if hi:  # a row's shares are the means since the row before it
            before = [s for s in steps if s < lo]
            left.axvspan(before[-1] if before else lo, hi, color="grey", alpha=0.15, lw=0)
        if not any(_finite(r.cup_select) and r.cup_select > 0 for r in ranking.rows):
            eas = ", ".join(f"{r.source} {r.cup_ea:+.3f}" for r in ranking.rows if _finite(r.cup_ea))
            left.text(0.03, 0.3, "no source picked yet" + (f"; mean EA along an episode:\n{eas}" if eas else ""),
                      transform=left.transAxes, fontsize=7, va="center")
        left.set_ylim(-0.03, 1.03)
        left.set_xlabel("env step of the CUP run (dotted: KL start; shaded: averaged)")
        left.set_ylabel("share of states guided")
        left.legend(fontsize=7, loc="center right")
    else:
        left.text(0.5, 0.5, "no CUP run (--steps 0)", ha="center", va="center", transform=left.transAxes)
        left.set_xticks([])
        left.set_yticks([])
    left.set_title("CUP's critic: selection over time", fontsize=10)
    y = np.arange(len(names))
    right.barh(y - 0.2, [r.return_alone for r in ranking.rows], 0.4, color=[colours[n] for n in names],
               label="deterministic")
    right.barh(y + 0.2, [r.return_sampled for r in ranking.rows], 0.4, color=[colours[n] for n in names],
               alpha=0.45, label="sampled")
    for i, r in enumerate(ranking.rows):
        if _finite(r.success_alone):
            right.text(max(r.return_alone, 0), i - 0.2, f" success {r.success_alone:.2f}", va="center", fontsize=7)
    if ranking.target_alone is not None:
        right.axvline(ranking.target_alone.mean_return, color="k", ls="--", lw=0.9, label="early target policy")
    right.set_yticks(y, names, fontsize=8)
    right.invert_yaxis()
    right.set_xlabel("mean episode return, acting alone")
    right.set_title("each source acting alone (best first)", fontsize=10)
    right.legend(fontsize=7, loc="lower right")
    fig.suptitle(f"{ranking.target}: which sources help?", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def format_table(ranking: SourceRanking) -> str:
    """The ranked table as plain text (it reads the same in a terminal and in a log)."""
    def num(v: float, fmt: str) -> str:
        return format(v, fmt) if _finite(v) else "-"

    head = ("rank", "source", "success alone", "return alone", "act. dist", "CUP select", "CUP EA", "CUP rank")
    lines = [head]
    for r in ranking.rows:
        lines.append((str(r.rank_alone), r.source,
                      f"{num(r.success_alone, '.2f')} ({num(r.success_sampled, '.2f')})",
                      f"{num(r.return_alone, '.1f')} ({num(r.return_sampled, '.1f')})",
                      num(r.action_distance, ".2f"),
                      num(r.cup_select, ".0%"), num(r.cup_ea, "+.3f"), str(r.rank_cup or "-")))
    if ranking.cup is not None:
        t = ranking.cup.select.get(TARGET, math.nan)
        lines.append(("", TARGET + " (itself)", "", "", "", num(t, ".0%"), "", ""))
    widths = [max(len(row[i]) for row in lines) for i in range(len(head))]
    text = ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip() for row in lines]
    text.insert(1, "  ".join("-" * w for w in widths))
    ta = ranking.target_alone
    footer = [f"alone: deterministic (sampled) actions, {ranking.settings['episodes']} fresh-goal episodes each; "
              "act. dist: RMS distance per action dim from the early target policy's action"]
    if ta is not None:
        footer.append(f"the early target policy on the same episodes: success {ta.success_rate:.2f}, "
                      f"return {ta.mean_return:.1f}")
    if ranking.cup is not None and ranking.cup.rows_used[1]:
        lo, hi = ranking.cup.rows_used
        footer.append(f"CUP select: share of states guided, steps {lo}-{hi} of {ranking.cup.run_dir}; "
                      "CUP EA: mean expected advantage over the target along one episode")
    return "\n".join(text + footer)
