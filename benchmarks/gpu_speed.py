"""GPU readiness: SAC's and CUP's update at the paper preset (3x400, batch 1280, 3 sources) in three modes,
eager, torch.compile, and torch.compile(mode="reduce-overhead") (CUDA graphs), timed side by side,
alternating modes round by round, on the stacked learner SAC and CUP train with (cuprl.learners.grouped) as a
group of one run (`--seed N`); then the stacked learners at S runs per process, S = --runs (default 1 to 64):
run-updates per second, i.e. how many seeds one GPU can carry.
Writes a JSON and a markdown table. Meant for a CUDA machine; on a CPU it runs too, with --device cpu.

    python benchmarks/gpu_speed.py --device cuda --out benchmarks/results/gpu_speed [--runs 1 2 4 8 16 32 64]

(Results before issue #31 timed the one-run SACLearner/CUPLearner in the mode table; the stacked learner of
one run replaces them, so mode-table rows of the two periods are not the same learner.)

Each timing is the update alone on a fixed replay batch (collection and evaluation excluded): the part a
GPU changes. A mode that fails to compile is recorded with its error, not hidden.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from cuprl.config import CUPConfig, SACConfig, preset
from cuprl.learners.grouped import GroupCUP, GroupSAC
from cuprl.sources.base import RandomSource

OBS, ACT, SOURCES = 39, 4, 3


def build(algo: str, device: str, runs: int) -> GroupSAC:
    """The stacked learner of `algo` for seeds 0..runs-1 at the paper preset."""
    sac_cfg: SACConfig = preset("paper", algo).sac
    seeds = list(range(runs))
    if algo == "sac":
        return GroupSAC(seeds, OBS, ACT, sac_cfg, device)
    sources = [RandomSource(OBS, ACT, seed=i) for i in range(SOURCES)]
    return GroupCUP(seeds, OBS, ACT, sac_cfg, CUPConfig(kl_start=0), sources, device)


def fixed_batch(learner: GroupSAC, device: str) -> dict[str, torch.Tensor]:
    """One fixed replay batch (R, B, ...), the same rows for every run, with the sources' outputs."""
    b = learner.cfg.batch_size
    g = torch.Generator().manual_seed(0)
    one = {"obs": torch.randn(b, OBS, generator=g), "action": torch.rand(b, ACT, generator=g) * 2 - 1,
           "reward": torch.randn(b, generator=g), "next_obs": torch.randn(b, OBS, generator=g),
           "terminated": torch.zeros(b)}
    batch = {k: v.to(device).unsqueeze(0).expand(learner.runs, *v.shape).contiguous() for k, v in one.items()}
    batch.update(learner.source_outputs(batch["obs"]))
    return batch


def make(algo: str, device: str) -> tuple[GroupSAC, dict[str, torch.Tensor]]:
    """The learner of one run (`--seed 0`) and its batch (1, B, ...)."""
    learner = build(algo, device, 1)
    return learner, fixed_batch(learner, device)


def stacked_rate(algo: str, device: str, runs: int, updates: int) -> float:
    """Run-updates per second of the stacked learner with `runs` seeds (eager), on fixed batches."""
    learner = build(algo, device, runs)
    batch = fixed_batch(learner, device)
    for _ in range(3):
        learner.update(batch)
    sync(device)
    t0 = time.perf_counter()
    for _ in range(updates):
        learner.update(batch)
    sync(device)
    return runs * updates / (time.perf_counter() - t0)


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--out", default="benchmarks/results/gpu_speed")
    p.add_argument("--updates", type=int, default=200, help="timed updates per mode per round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--runs", type=int, nargs="*", default=[1, 2, 4, 8, 16, 32, 64],
                   help="stacked runs per process to time (none: skip)")
    p.add_argument("--modes", nargs="*", default=["eager", "compile", "compile+cudagraphs"],
                   help="update modes of the first table (eager alone: a quick check without compiling)")
    args = p.parse_args()
    modes = {"eager": None, "compile": "default", "compile+cudagraphs": "reduce-overhead"}
    if not args.device.startswith("cuda"):
        modes.pop("compile+cudagraphs")
    modes = {m: how for m, how in modes.items() if m in args.modes}
    rows = []
    for algo in ("sac", "cup"):
        runners, errors = {}, {}
        for mode, how in modes.items():
            learner, batch = make(algo, args.device)
            step = learner.update if how is None else torch.compile(learner.update, mode=how)
            try:
                t0 = time.perf_counter()
                for _ in range(3):  # warm-up (and compilation)
                    step(batch)
                sync(args.device)
                runners[mode] = (step, batch, time.perf_counter() - t0)
            except Exception as e:  # noqa: BLE001 - recorded, the other modes still run
                errors[mode] = f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"
        seconds = dict.fromkeys(runners, 0.0)
        for _ in range(args.rounds):  # alternating, so drifts in clock or load hit every mode alike
            for mode, (step, batch, _) in runners.items():
                sync(args.device)
                t0 = time.perf_counter()
                for _ in range(args.updates):
                    step(batch)
                sync(args.device)
                seconds[mode] += time.perf_counter() - t0
        n = args.updates * args.rounds
        for mode in modes:
            row = {"algo": algo, "mode": mode, "device": args.device, "learner": "stacked, 1 run"}
            if mode in runners:
                row.update(updates_per_s=n / seconds[mode], warmup_s=runners[mode][2],
                           speedup_vs_eager=seconds["eager"] / seconds[mode] if "eager" in seconds else None)
            else:
                row["error"] = errors[mode]
            rows.append(row)
            print(json.dumps(row), flush=True)
    stacked = []
    for algo in ("sac", "cup"):
        for runs in args.runs:
            try:
                rate = stacked_rate(algo, args.device, runs, max(5, args.updates // 4))
                stacked.append({"algo": algo, "runs": runs, "run_updates_per_s": rate})
            except (RuntimeError, MemoryError) as e:  # out of memory at large S: recorded, larger S skipped
                stacked.append({"algo": algo, "runs": runs, "error": f"{type(e).__name__}: {str(e)[:200]}"})
                break
            print(json.dumps(stacked[-1]), flush=True)
    name = torch.cuda.get_device_name() if args.device.startswith("cuda") else "cpu"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "gpu_speed.json").write_text(json.dumps({"argv": sys.argv, "device_name": name, "torch": torch.__version__,
                                                    "rows": rows, "stacked": stacked}, indent=2) + "\n")
    lines = [f"# Update speed at the paper preset on {name}", "", "| algo | mode | updates/s | vs eager | warm-up s |",
             "|---|---|---:|---:|---:|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['algo']} | {r['mode']} | failed: {r['error']} | | |")
        else:
            vs = "-" if r["speedup_vs_eager"] is None else f"{r['speedup_vs_eager']:.2f}x"  # --modes without eager
            lines.append(f"| {r['algo']} | {r['mode']} | {r['updates_per_s']:.1f} | {vs} | {r['warmup_s']:.1f} |")
    lines += ["", "## Stacked runs per process (eager, paper preset)", "", "| algo | runs | run-updates/s | vs 1 run |",
              "|---|---:|---:|---:|"]
    base = {r["algo"]: r["run_updates_per_s"] for r in stacked if r.get("runs") == 1 and "error" not in r}
    for r in stacked:
        if "error" in r:
            lines.append(f"| {r['algo']} | {r['runs']} | failed: {r['error']} | |")
        else:
            ratio = r["run_updates_per_s"] / base[r["algo"]] if r["algo"] in base else float("nan")
            lines.append(f"| {r['algo']} | {r['runs']} | {r['run_updates_per_s']:.1f} | {ratio:.2f}x |")
    (out / "gpu_speed.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
