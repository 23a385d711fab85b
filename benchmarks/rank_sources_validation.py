"""Validate `cuprl rank-sources` on the six main targets with the default sources: does a default call's
ranking (each source acting alone; the short CUP run's critic) agree with what the committed 50k-step
CUP runs later showed (their selection shares at the end, and CUP against SAC)? One target at a time;
a target whose ranking.json is already there is read back, not redone (pass --redo). Usage:

    nohup nice -n 10 python benchmarks/rank_sources_validation.py \
        > benchmarks/results/rank_sources/validation.log 2>&1 &

Writes benchmarks/results/rank_sources/TARGET/ (the report of one default `cuprl rank-sources` call:
ranking.csv, ranking.json, rank_sources.png, the EA along an episode), validation.csv and
validation.json; the short CUP runs themselves go to --runs (not committed: checkpoints).
"""

from __future__ import annotations

import argparse
import csv
import glob
import json
import math
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from cuprl.analysis import rank_sources as rs
from cuprl.analysis.rank_sources import DEFAULT_EPISODES, DEFAULT_SOURCES, DEFAULT_STEPS, cup_evidence, rank_sources
from cuprl.training.rundir import read_config, read_metrics

TARGETS = ("hammer-v3", "push-wall-v3", "peg-insert-side-v3", "push-back-v3", "shelf-place-v3", "pick-place-wall-v3")
RESULTS = Path("benchmarks/results")
OUT = RESULTS / "rank_sources"
# main_50k_*/ (not main_50k/: pick-place-wall's runs there used an earlier preset, 1 env copy)
COMMITTED = "main_50k_*/runs/main/{target}/{algo}/s*"


def short(name: str) -> str:
    return name.removeprefix("zoo:").removesuffix("-v3")


def order(values: dict[str, tuple]) -> str:
    """'push > reach > pick-place' by descending value tuples (ties shown as '=')."""
    ranked = sorted(values, key=lambda k: values[k], reverse=True)
    text = short(ranked[0])
    for a, b in zip(ranked, ranked[1:], strict=False):
        text += (" = " if values[a] == values[b] else " > ") + short(b)
    return text


def committed_runs(target: str, algo: str) -> list[Path]:
    """The committed 50k runs of `algo` on `target`, one per seed (first found kept)."""
    seen, runs = set(), []
    for d in sorted(glob.glob(str(RESULTS / COMMITTED.format(target=target, algo=algo)))):
        seed = read_config(Path(d))["config"]["seed"]
        if seed not in seen and (Path(d) / "metrics.csv").exists():
            seen.add(seed)
            runs.append(Path(d))
    return runs


def outcome(runs: list[Path]) -> dict[str, float]:
    """Mean over seeds of the final evaluation and of the mean over all evaluations."""
    last = [read_metrics(r)[-1] for r in runs]
    every = [read_metrics(r) for r in runs]
    return {
        "seeds": len(runs),
        "final_success": float(np.mean([m["eval/success_rate"] for m in last])),
        "final_return": float(np.mean([m["eval/return"] for m in last])),
        "mean_return": float(np.mean([np.mean([row["eval/return"] for row in rows]) for rows in every])),
        "auc_success": float(np.mean([np.mean([row["eval/success_rate"] for row in rows]) for rows in every])),
    }


def long_run_view(target: str, names: list[str]) -> dict:
    """The committed CUP runs' selection shares over their last part (the same rows rank-sources averages)
    and their mean EA along an episode (analysis/ea_along_episode.csv), averaged over seeds."""
    runs = committed_runs(target, "cup")
    ev = [cup_evidence(r, names) for r in runs]
    select = {n: float(np.mean([e.select[n] for e in ev])) for n in [*names, "target"]}
    ea = {n: float(np.nanmean([e.ea[n] for e in ev])) for n in names}
    per_seed = {str(r): {short(n): round(e.select[n], 3) for n in names} for r, e in zip(runs, ev, strict=True)}
    return {"runs": [str(r) for r in runs], "select": select, "ea": ea, "rows_used": ev[0].rows_used,
            "per_seed_select": per_seed,
            "per_seed_top": [short(max(names, key=lambda n, e=e: e.select[n])) for e in ev]}


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        return next(line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name"))
    except (OSError, subprocess.CalledProcessError, StopIteration):
        return "unknown"


def cpu_seconds() -> tuple[float, float]:
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime, kids.ru_utime + kids.ru_stime


def source_rows(rows: list[dict]) -> list[rs.SourceRow]:
    return rs.assign_ranks([rs.SourceRow(**{k: v for k, v in r.items() if not k.startswith("rank_")}) for r in rows])


def reassess(result: dict) -> dict:
    """The warning and the recommendation recomputed from a saved report's rows with today's rules (they
    are a function of the rows alone), so that a read-back report says what a new call would."""
    rows = source_rows(result["rows"])
    ta = result.get("target_alone")
    target_alone = rs.AloneResult(ta["success_rate"], ta["mean_return"]) if ta else None
    result["disagreement"] = rs.disagreement(rows)
    result["recommendation"] = rs.recommend(rows, target_alone, result["disagreement"])
    return result


def rank_one(target: str, seed: int, runs_dir: Path, redo: bool) -> dict:
    out = OUT / target
    if (out / "ranking.json").exists() and not redo:
        print(f"== {target}: reading {out / 'ranking.json'} (pass --redo to recompute)", flush=True)
        result = reassess(json.loads((out / "ranking.json").read_text()))
        (out / "ranking.json").write_text(json.dumps(result, indent=2) + "\n")
        return result
    print(f"== {target}: a default rank-sources call, seed {seed}", flush=True)
    load_before = os.getloadavg()
    (me0, kids0), t0 = cpu_seconds(), time.perf_counter()
    ranking = rank_sources(target, DEFAULT_SOURCES, out, episodes=DEFAULT_EPISODES, steps=DEFAULT_STEPS, seed=seed,
                           cup_dir=runs_dir / target, log=lambda m: print(m, file=sys.stderr, flush=True),
                           progress=False)
    wall = time.perf_counter() - t0
    me1, kids1 = cpu_seconds()
    result = ranking.to_dict()
    result["timing"] = {"wall_s": round(wall, 1), "cpu_s_main": round(me1 - me0, 1),
                        "cpu_s_child": round(kids1 - kids0, 1), "load_before": load_before,
                        "load_after": os.getloadavg()}
    (out / "ranking.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--targets", default=",".join(TARGETS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--runs", default="/tmp/rank_sources_runs", help="where the short CUP runs go")
    p.add_argument("--redo", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(1)
    OUT.mkdir(parents=True, exist_ok=True)
    names = list(DEFAULT_SOURCES)
    table, details = [], {}
    for target in args.targets.split(","):
        r = rank_one(target, args.seed, Path(args.runs), args.redo)
        rows = {row["source"]: row for row in r["rows"]}
        alone = {n: (rows[n]["success_alone"], rows[n]["return_alone"]) for n in names}
        short_view = {n: (rows[n]["cup_select"], rows[n]["cup_ea"]) for n in names}
        long = long_run_view(target, names)
        long_view = {n: (long["select"][n], long["ea"][n]) for n in names}
        long_rows = [rs.SourceRow(n, *alone[n], cup_select=long["select"][n], cup_ea=long["ea"][n]) for n in names]
        cup, sac = outcome(committed_runs(target, "cup")), outcome(committed_runs(target, "sac"))
        ranked_alone = sorted(names, key=lambda n: alone[n], reverse=True)
        fav_short, fav_long = rs.critic_favourite(source_rows(r["rows"])), rs.critic_favourite(long_rows)
        top = {"alone": None if alone[ranked_alone[0]] == alone[ranked_alone[1]] else ranked_alone[0],
               "short": fav_short.source if fav_short else None, "long": fav_long.source if fav_long else None}
        line = {
            "target": target,
            "alone": order(alone),
            "short_cup": order(short_view),
            "short_cup_picks_a_source": any(rows[n]["cup_select"] > 0 for n in names),
            "short_favourite": short(top["short"]) if top["short"] else "none clear",
            "long_cup_select": ", ".join(f"{short(n)} {long['select'][n]:.2f}" for n in names),
            "long_cup": order(long_view),
            "long_favourite": short(top["long"]) if top["long"] else "none clear",
            "long_top_per_seed": " ".join(long["per_seed_top"]),
            "agree_alone_vs_long": top["alone"] == top["long"],
            "agree_short_vs_long": top["short"] == top["long"],
            "warning": bool(r["disagreement"]),
            "recommendation": r["recommendation"],
            "cup_final_success": cup["final_success"], "sac_final_success": sac["final_success"],
            "cup_auc_success": cup["auc_success"], "sac_auc_success": sac["auc_success"],
            "cup_final_return": cup["final_return"], "sac_final_return": sac["final_return"],
            "seeds_50k": f"{cup['seeds']}+{sac['seeds']}",
            "wall_s": r.get("timing", {}).get("wall_s", math.nan),
        }
        table.append(line)
        details[target] = {"rank_sources": r, "long_50k": long, "outcome_50k": {"cup": cup, "sac": sac}}
        print(json.dumps(line), flush=True)
    with (OUT / "validation.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)
    (OUT / "validation.json").write_text(json.dumps(
        {"command": " ".join(sys.argv), "cpu": cpu_model(), "cores": os.cpu_count(), "table": table,
         "details": details}, indent=2, default=str) + "\n")
    print(" ".join(sys.argv), flush=True)


if __name__ == "__main__":
    main()
