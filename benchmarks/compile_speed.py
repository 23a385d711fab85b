"""Eager vs compiled update (`--compile off|on`), whole processes, on the CPU at hand (issue 28, item 4).

    python benchmarks/compile_speed.py --out benchmarks/results/compile_speed [--steps 3000] [--reps 1]

Each case is a fresh `cuprl train` process (imports, envs, random phase, updates, one evaluation, exit),
timed from outside: SAC and CUP (the demo's zoo sources, KL on after the random phase) on hammer-v3 at the
cpu preset, 1 seed and 6 seeds stacked, eager and compiled alternating case by case, so a change of load
hits both alike. Also reads each compiled run's update rate from its metrics.csv. Writes speed.json and
speed.md with the CPU model. The learning side (digits differ, learning should not) is
benchmarks/learning_test_seeds.py with '{"compile": "on"}' against the same seeds eager.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from cuprl.precision import cpu_model

SOURCES = "zoo:reach-v3,zoo:push-v3,zoo:pick-place-v3"


def command(algo: str, seeds: int, steps: int, mode: str, run_dir: Path) -> list[str]:
    random_steps = steps // 6
    cmd = [sys.executable, "-m", "cuprl.cli.main", "train", "--task", "hammer-v3", "--algo", algo,
           "--steps", str(steps), "--random-steps", str(random_steps), "--eval-every", str(steps),
           "--eval-episodes", "1", "--compile", mode, "--sac.precision", "fp32", "--no-progress",
           "--run-dir", str(run_dir)]
    if algo == "cup":
        cmd += ["--sources", SOURCES, "--cup.kl-start", str(random_steps), "--cup.score-precision", "fp32"]
    cmd += ["--seeds", f"0-{seeds - 1}"] if seeds > 1 else ["--seed", "0"]
    return cmd


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--reps", type=int, default=1)
    ap.add_argument("--scratch", type=Path, default=Path("/tmp/cuprl_compile_speed"))
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for rep in range(a.reps):
        for algo in ("sac", "cup"):
            for seeds in (1, 6):
                for mode in ("off", "on"):
                    d = a.scratch / f"{algo}-{seeds}-{mode}-{rep}"
                    subprocess.run(["rm", "-rf", str(d)], check=True)
                    cmd = command(algo, seeds, a.steps, mode, d)
                    t = time.perf_counter()
                    r = subprocess.run(cmd, capture_output=True, text=True)
                    wall = time.perf_counter() - t
                    if r.returncode != 0:
                        raise SystemExit(f"{' '.join(cmd)} failed: {r.stderr[-500:]}")
                    rows.append({"algo": algo, "seeds": seeds, "compile": mode, "rep": rep, "wall_s": round(wall, 1),
                                 "env_steps_per_s": round(seeds * a.steps / wall, 1)})
                    print(rows[-1], flush=True)
    cpu = cpu_model()
    (a.out / "speed.json").write_text(json.dumps({"cpu": cpu, "steps": a.steps, "rows": rows}, indent=1) + "\n")
    lines = [f"# Eager vs compiled update, whole processes ({cpu})", "",
             f"`python benchmarks/compile_speed.py --out {a.out} --steps {a.steps} --reps {a.reps}`: hammer-v3, "
             f"cpu preset, {a.steps} env steps per run ({a.steps // 6} random, then updates; CUP's KL on from "
             "there), one evaluation episode, fp32, one torch thread; each case a fresh process, eager and "
             "compiled alternating. Wall time includes start-up and, compiled, the compilation.", "",
             "| method | seeds | eager wall s | compiled wall s | compiled / eager |", "|---|---|---|---|---|"]
    for algo in ("sac", "cup"):
        for seeds in (1, 6):
            e = [r["wall_s"] for r in rows if (r["algo"], r["seeds"], r["compile"]) == (algo, seeds, "off")]
            c = [r["wall_s"] for r in rows if (r["algo"], r["seeds"], r["compile"]) == (algo, seeds, "on")]
            lines.append(f"| {algo} | {seeds} | {min(e):.1f} | {min(c):.1f} | {min(c) / min(e):.2f} |")
    (a.out / "speed.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
