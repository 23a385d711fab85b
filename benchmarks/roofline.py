"""How close the stacked update's matrix products run to this CPU's fp32 matrix-product peak (one thread).

For the cpu preset's shapes (2x256, batch 256; CUP's scoring pass at 3 sources x 3 samples), times one
`baddbmm` per layer as the stacked networks run it, for S runs per process, and reports GFLOP/s against
a large square matmul (the peak a single core reaches here). A layer near the peak cannot get faster by
stacking more runs; only less arithmetic (or a faster chip) helps.

    taskset -c 1 python benchmarks/roofline.py --out benchmarks/results/roofline
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import torch


def best_ms(fn, reps: int = 5, inner: int = 10) -> float:
    for _ in range(3):
        fn()
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        best = min(best, (time.perf_counter() - t0) / inner)
    return best * 1e3


def layer(groups: int, rows: int, k: int, n: int) -> dict:
    g = torch.Generator().manual_seed(0)
    x, w, b = (torch.randn(groups, rows, k, generator=g), torch.randn(groups, k, n, generator=g),
               torch.randn(groups, 1, n, generator=g))
    ms = best_ms(lambda: torch.baddbmm(b, x, w))
    return {"shape": [groups, rows, k, n], "ms": round(ms, 3), "gflops": round(2 * groups * rows * k * n / ms / 1e6, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--obs", type=int, default=39)  # Meta-World v3
    ap.add_argument("--act", type=int, default=4)
    args = ap.parse_args()
    torch.set_num_threads(1)
    a = torch.randn(2048, 2048)
    peak_ms = best_ms(lambda: a @ a, reps=3, inner=3)
    peak = 2 * 2048**3 / peak_ms / 1e6
    cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")), platform.processor())
    rows = []
    d, h, act = args.obs + args.act, 256, args.act
    for runs in (1, 2, 4, 6, 12):
        for name, shapes in {
            "critic (twin Q), batch 256": [(2 * runs, 256, d, h), (2 * runs, 256, h, h), (2 * runs, 256, h, 1)],
            "actor, batch 256": [(runs, 256, args.obs, h), (runs, 256, h, h), (runs, 256, h, 2 * act)],
            "CUP scoring, 4 candidates x 3 samples x 256": [(2 * runs, 3072, d, h), (2 * runs, 3072, h, h),
                                                             (2 * runs, 3072, h, 1)],
        }.items():
            layers = [layer(*s) for s in shapes]
            total_ms = sum(x["ms"] for x in layers)
            flops = sum(2 * g * r * k * n for g, r, k, n in shapes)
            gflops = flops / total_ms / 1e6
            rows.append({"runs": runs, "network": name, "layers": layers, "total_ms": round(total_ms, 3),
                         "gflops": round(gflops, 1), "of_peak": round(gflops / peak, 2)})
            print(runs, name, rows[-1]["total_ms"], "ms", rows[-1]["gflops"], "GFLOP/s",
                  [x["gflops"] for x in layers], flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    out = {"cpu": cpu, "torch": torch.__version__, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
           "threads": 1, "peak_gflops_2048_matmul": round(peak, 1), "forward_layers": rows}
    (args.out / "roofline.json").write_text(json.dumps(out, indent=1) + "\n")
    print("peak", round(peak, 1), "GFLOP/s")


if __name__ == "__main__":
    main()
