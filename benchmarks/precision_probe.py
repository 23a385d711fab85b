"""What `auto` precision sees on this machine: capability, and fp32 vs bf16 timings of the cpu preset's shapes.

    python benchmarks/precision_probe.py --out benchmarks/results/precision_auto

Times CUP's scoring pass (QEnsemble.evaluate: 2 heads, 3 samples x 256 states x 4 candidates) and a SAC-sized
forward+backward (batch 256) in both precisions, alternating, one torch thread, with cuprl.precision's own
timers, whatever the capability check says (so a machine without bf16 instructions shows what bf16 would cost).
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
from pathlib import Path

import torch

from cuprl import precision


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return platform.processor() or "unknown"
    return next((line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name")),
                "unknown")


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--out", default="benchmarks/results/precision_auto")
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    args = p.parse_args()
    torch.set_num_threads(1)
    hidden, in_dim = tuple(args.hidden), 39 + 4
    hw, why = precision.bf16_hardware(torch.device("cpu"))
    score = precision.time_scoring("cpu", in_dim, hidden, 3 * 256 * 4)
    update = precision.time_update("cpu", in_dim, hidden, 256)
    row = {
        "argv": sys.argv, "cpu": cpu_model(), "torch": torch.__version__, "bf16_hardware": hw, "why": why,
        "scoring_s": score, "update_s": update,
        "scoring_bf16_over_fp32": score["bf16"] / score["fp32"],
        "update_bf16_over_fp32": update["bf16"] / update["fp32"],
        "auto_scoring": precision.auto_precision("score", "cpu", in_dim, hidden, 3 * 256 * 4)[0],
        "auto_update": precision.auto_precision("update", "cpu", in_dim, hidden, 256)[0],
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = "probe_" + "".join(c if c.isalnum() else "_" for c in row["cpu"]).strip("_").lower() + ".json"
    (out / name).write_text(json.dumps(row, indent=2) + "\n")
    print(json.dumps(row, indent=2))


if __name__ == "__main__":
    main()
