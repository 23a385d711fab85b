"""The cpu preset chosen by learning per wall-clock (issue #10 item 5), on reach-v3.

Wall-clock to a success threshold = (env steps a preset needs to reach it) x (seconds per env step).
The two factors are measured apart, so that neither depends on what else shared the machine:
- steps to threshold from ordinary `cuprl train` runs of SAC (3 seeds per preset; their metrics.csv);
- seconds per env step of SAC and CUP at each preset, side by side in one process, timed in
  interleaved chunks (A, B, C, A, B, C, ...), so a change of load hits every preset alike.

Usage:

    python benchmarks/preset_learning.py time --out benchmarks/results/preset_learning/timing.json
    python benchmarks/preset_learning.py table RUNS_DIR --timing benchmarks/results/preset_learning/timing.json \
        --out benchmarks/results/preset_learning/table.md

RUNS_DIR holds PRESET/sSEED run directories (see benchmarks/results/preset_learning/README.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
from pathlib import Path

import numpy as np
from overhead_cup import advance, one_run  # the same timed chunk of collect + train (benchmarks/ is on sys.path)

# Each candidate: SAC's network and batch, and env copies per update (2 copies, 1 update per
# iteration = 0.5 updates per transition).
PRESETS = {
    "A": {"label": "2x256, batch 256, 1 update/transition (cpu preset until now)", "hidden": (256, 256),
          "batch": 256, "num_envs": 1},
    "B": {"label": "2x128, batch 256, 1 update/transition", "hidden": (128, 128), "batch": 256, "num_envs": 1},
    "C": {"label": "2x256, batch 256, 0.5 updates/transition", "hidden": (256, 256), "batch": 256, "num_envs": 2},
}
THRESHOLDS = (0.5, 0.8)
SOURCES = ("random:1", "random:2", "random:3")


def _trainer(name: str, algo: str, tmp: str):
    from cuprl.config import preset

    p = PRESETS[name]
    cfg = preset("cpu", algo)
    cfg = dataclasses.replace(
        cfg, task="reach-v3", algo=algo, steps=10**9, run_dir=f"{tmp}/{name}-{algo}", progress=False,
        random_steps=2000, buffer_size=100_000, num_envs=p["num_envs"], torch_threads=1,
        sources=SOURCES if algo != "sac" else (), cup=dataclasses.replace(cfg.cup, kl_start=0),
        sac=dataclasses.replace(cfg.sac, hidden=p["hidden"], batch_size=p["batch"]),
    )
    trainer = one_run(cfg)  # SAC and CUP: the group of one run, as `cuprl train --seed N`
    advance(trainer, 2000 + 20 * p["num_envs"])
    return trainer


def time_presets(rounds: int, chunk: int, algos: tuple[str, ...]) -> dict:
    import torch

    torch.set_num_threads(1)
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        trainers = {(n, a): _trainer(n, a, tmp) for n in PRESETS for a in algos}
        seconds = dict.fromkeys(trainers, 0.0)
        loads = []
        for _ in range(rounds):
            for key, trainer in trainers.items():
                seconds[key] += advance(trainer, chunk)
            loads.append(Path("/proc/loadavg").read_text().split()[0])
    for (n, a), s in seconds.items():
        rows.setdefault(n, {})[f"{a}_steps_per_s"] = chunk * rounds / s
    return {"task": "reach-v3", "rounds": rounds, "chunk": chunk, "threads": 1, "load_1min_per_round": loads,
            "presets": rows}


def _metrics(run_dir: Path) -> list[dict]:
    """The evaluated rows of a run's metrics.csv."""
    from cuprl.training.rundir import read_metrics

    return [r for r in read_metrics(run_dir) if not np.isnan(r.get("eval/success_rate", np.nan))]


def steps_to(rows: list[dict], threshold: float) -> float:
    """First evaluated step whose success rate is at least `threshold` (inf if never)."""
    for r in rows:
        if float(r["eval/success_rate"]) >= threshold:
            return float(r["step"])
    return float("inf")


def table(runs: Path, timing: dict | None) -> tuple[str, dict]:
    out, lines = {}, []
    head = "| preset | seeds | " + " | ".join(f"steps to {t:.1f} (per seed)" for t in THRESHOLDS)
    head += " | AUC (mean) | final success (mean of last 2) | SAC steps/s | CUP steps/s | minutes to 0.5 (median) |"
    lines += [head, "|" + "---|" * (head.count("|") - 1)]
    for name, p in PRESETS.items():
        seeds = sorted((runs / name).glob("s*"))
        if not seeds:
            continue
        curves = [_metrics(s) for s in seeds]
        reach = {t: [steps_to(c, t) for c in curves] for t in THRESHOLDS}
        auc = float(np.mean([np.mean([float(r["eval/success_rate"]) for r in c]) for c in curves]))
        final = float(np.mean([np.mean([float(r["eval/success_rate"]) for r in c[-2:]]) for c in curves]))
        rate = (timing or {}).get("presets", {}).get(name, {})
        sac_rate, cup_rate = rate.get("sac_steps_per_s"), rate.get("cup_steps_per_s")
        med = float(np.median(reach[0.5]))
        minutes = med / sac_rate / 60 if sac_rate and np.isfinite(med) else float("inf")
        out[name] = {"label": p["label"], "seeds": [s.name for s in seeds], "steps_to": reach, "auc": auc,
                     "final": final, "sac_steps_per_s": sac_rate, "cup_steps_per_s": cup_rate,
                     "minutes_to_0.5_median": minutes}

        def fmt(xs):
            return ", ".join("never" if not np.isfinite(x) else f"{x / 1000:g}k" for x in xs)

        lines.append(f"| {name}: {p['label']} | {len(seeds)} | " + " | ".join(fmt(reach[t]) for t in THRESHOLDS)
                     + f" | {auc:.2f} | {final:.2f} | {sac_rate or float('nan'):.0f} | {cup_rate or float('nan'):.0f}"
                     f" | {minutes:.1f} |")
    return "\n".join(lines) + "\n", out


def main() -> None:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("time")
    t.add_argument("--out", required=True)
    t.add_argument("--rounds", type=int, default=4)
    t.add_argument("--chunk", type=int, default=400)
    t.add_argument("--algos", nargs="+", default=["sac", "cup"])
    s = sub.add_parser("table")
    s.add_argument("runs", type=Path)
    s.add_argument("--timing", type=Path)
    s.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    if args.cmd == "time":
        result = time_presets(args.rounds, args.chunk, tuple(args.algos))
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=2))
        print(json.dumps(result["presets"], indent=2))
    else:
        timing = json.loads(args.timing.read_text()) if args.timing else None
        md, data = table(args.runs, timing)
        args.out.write_text(md)
        args.out.with_suffix(".json").write_text(json.dumps(data, indent=2, default=str))
        print(md)


if __name__ == "__main__":
    main()
