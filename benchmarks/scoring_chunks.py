"""CUP's stacked update per run, by group size, with the scoring pass in run chunks (HEAD) vs all runs at
once (an older checkout given by --old-src), alternating old and new, each in a fresh process on one core.

    git worktree add $OLD 3e56b6c   # the commit before the chunking
    taskset -c 0 python benchmarks/scoring_chunks.py --old-src $OLD/src --out benchmarks/results/scoring_chunks
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

PROBE = """
import json, torch
torch.set_num_threads(1)
from cuprl.training.group import _probe
for _ in range(2):  # the first pass pays the process's first-touch page faults; the second is reported
    chosen, sec = _probe.__wrapped__("cup", "cpu", 39, 4, (256, 256), 256, 3, "fp32", "fp32", 12)
print(json.dumps({"chosen": chosen, "ms_per_run_update": {k: round(v * 1e3, 2) for k, v in sec.items()}}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old-src", type=Path, required=True)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    new_src = Path(__file__).resolve().parents[1] / "src"
    runs: dict[str, list] = {"all runs at once (3e56b6c)": [], "run chunks (HEAD)": []}
    for _ in range(args.reps):
        for label, src in zip(runs, (args.old_src, new_src), strict=True):
            env = {**os.environ, "PYTHONPATH": str(src)}
            out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
            runs[label].append(json.loads(out.stdout))
            print(label, runs[label][-1], flush=True)
    best = {label: {s: min(r["ms_per_run_update"][s] for r in rs) for s in rs[0]["ms_per_run_update"]}
            for label, rs in runs.items()}
    cpu = next(ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
               if ln.startswith("model name"))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "scoring_chunks.json").write_text(json.dumps(
        {"cpu": cpu, "what": "CUP (3 sources, KL on) stacked update, hammer-v3 shapes, cpu preset, fp32, one thread; "
         "ms per run-update (group update / size), best of 3 updates, the second probe of each process", "runs": runs,
         "best_ms_per_run_update": best}, indent=1) + "\n")
    print(json.dumps(best))


if __name__ == "__main__":
    main()
