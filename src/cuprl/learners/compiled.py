"""A compiled update (torch.compile), chosen like precision: by measurement on this machine, per run budget.

`--compile auto|on|off` (TrainConfig.compile). `on` wraps the stacked learner's three update steps (critic,
actor + regulariser + temperature, target) in `torch.compile`; the networks, optimisers, checkpoints and
noise streams are the same objects as eager, so a compiled run resumes an eager one and the other way round.
The digits are not the same: the compiled kernels add in another order (learning equivalence is a
benchmark's question: benchmarks/compile_speed.py).

`auto` compiles only where it pays for itself end to end, warm-up included:
1. A run too short to pay back a typical compilation (~45 s) even at the best speed-up measured so far
   (1.43x) is eager, untimed (every test-sized run: compiling costs tens of seconds).
2. Otherwise the run's own shapes are timed, eager against compiled, alternating, with the compilation's
   own seconds; ONCE PER MACHINE (CPU model, torch, device, shapes, group size), kept in the cache of
   `cuprl.precision` (`cache_path()`), so every run on the machine decides from the same timing.
3. Compiled is chosen when (updates of the run) x (eager - compiled seconds) exceeds the compilation's
   seconds and compiled is at least `SPEEDUP_NEEDED` times faster.
Measured: on a 2-core AMD EPYC (AVX2) the compiled SAC update was SLOWER than eager (0.70-0.74x,
benchmarks/results/compile_speed/), so `auto` is eager there; a 2-core Xeon with AMX ran a SAC-shaped
update 1.43x faster compiled (issue 28, a micro-benchmark of the same shapes).
A resumed run keeps the value it started with (configs from before this setting: eager).
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from cuprl.config import TrainConfig
    from cuprl.learners.grouped import GroupSAC

SPEEDUP_NEEDED = 1.10
"""compiled must be at least this much faster per update to be chosen (the timing is short)"""
TYPICAL_COMPILE_S = 45.0
"""a compilation's seconds assumed before any is measured (40-50 s were measured on 2-core CPUs)"""
BEST_CASE_SAVING = 0.3
"""the share of eager's update time compiling is assumed to save at best, for skipping hopeless timings (a
SAC-shaped update on a Xeon with AMX: 17.0 -> 11.9 ms, 1.43x)"""
PROBE_UPDATES = 20
TEST_PROBE_ENV = "CUPRL_TEST_COMPILE_PROBE"
"""a test hook: "EAGER_S,COMPILED_S,COMPILE_S" replaces the timing (no real compilation)"""
STEPS = ("critic_step", "actor_step", "target_step")
COMPILED_ALGOS = ("sac", "cup")
"""the methods whose compiled update was checked (learning equivalence, speed: benchmarks/compile_speed.py);
the baselines' extra steps (option networks, the high level) were never compiled, so they run eager"""


def compile_learner(learner: GroupSAC) -> None:
    """Wrap the learner's update steps in torch.compile (instance attributes: nothing saved changes)."""
    for name in STEPS:
        setattr(learner, name, torch.compile(getattr(learner, name), dynamic=False))


def eager_record(cfg: TrainConfig) -> dict[str, Any]:
    """config.json's compile record of a method whose update is never compiled; `--compile on` is refused."""
    if cfg.compile == "on":
        from cuprl.errors import CuprlError

        raise CuprlError(f"--compile on is for {' and '.join(COMPILED_ALGOS)} (the only updates checked "
                         f"compiled); --algo {cfg.algo} runs eager (--compile off or auto)")
    return {"value": "off", "how": f"{cfg.algo}'s update is not compiled (only {' and '.join(COMPILED_ALGOS)}'s "
                                   "were checked)"}


def run_updates(cfg: TrainConfig) -> int:
    """Gradient updates a run of `cfg` makes from its start to its budget."""
    iterations = max(0, cfg.steps - cfg.random_steps) // max(1, cfg.num_envs)
    return iterations * cfg.updates_per_iteration + cfg.catch_up_updates


def time_compiled(cfg: TrainConfig, obs_dim: int, act_dim: int, runs: int, sources: list) -> dict[str, float]:
    """Seconds per update of the run's stacked learner, eager and compiled (alternating rounds, the best of
    each), and the compilation's own seconds; on throw-away learners, without touching any global RNG."""
    from cuprl.learners.grouped import build_group, random_batch

    forced = os.environ.get(TEST_PROBE_ENV)
    if forced:
        eager, compiled, warm = (float(x) for x in forced.split(","))
        return {"eager_s": eager, "compiled_s": compiled, "compile_s": warm}
    device = torch.device(cfg.device)
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        probe_cfg = dataclasses.replace(cfg, cup=dataclasses.replace(cfg.cup, kl_start=0))
        seeds = list(range(runs))
        learners = {k: build_group(cfg.algo, seeds, probe_cfg, obs_dim, act_dim, sources) for k in ("eager", "on")}
        for lr in learners.values():
            lr.env_step = probe_cfg.cup.kl_start + 1  # CUP's regulariser on: the cost of most of a run
        batch = random_batch(learners["eager"], cfg.sac.batch_size, torch.Generator().manual_seed(0))
        compile_learner(learners["on"])
        t0 = time.perf_counter()
        learners["on"].update(batch)  # compiles
        compile_s = time.perf_counter() - t0
        best = {"eager": float("inf"), "on": float("inf")}
        for _ in range(3):
            for k, lr in learners.items():
                t = time.perf_counter()
                for _ in range(PROBE_UPDATES):
                    lr.update(batch)
                best[k] = min(best[k], (time.perf_counter() - t) / PROBE_UPDATES)
    return {"eager_s": best["eager"], "compiled_s": best["on"], "compile_s": compile_s}


def resolve_compile(cfg: TrainConfig, obs_dim: int, act_dim: int, runs: int = 1, sources: list | None = None,
                    saved: dict | None = None) -> tuple[bool, dict[str, Any]]:
    """(compile or not, config.json's record of how) for a run of `cfg` in a group of `runs`."""
    from cuprl.precision import cache_path, cached_measurement, machine_key

    value = cfg.compile
    if saved is not None:  # a resume computes as the run did; configs from before the setting ran eager
        before = saved.get("compile", "off")
        if value == "auto" or value == before:
            on = before == "on"
            return on, {"value": "on" if on else "off", "how": "kept from the saved run"}
    if cfg.algo not in COMPILED_ALGOS:
        return False, eager_record(cfg)
    if value in ("on", "off"):
        return value == "on", {"value": value, "how": "given"}
    updates = run_updates(cfg)
    eager_guess = _eager_guess(cfg)
    if updates * eager_guess * BEST_CASE_SAVING < TYPICAL_COMPILE_S:
        return False, {"value": "off", "how": f"the run's {updates} updates are too few to pay back a compilation "
                                              f"(~{TYPICAL_COMPILE_S:.0f} s) even at {1 / (1 - BEST_CASE_SAVING):.2f}x"}
    key = {**machine_key(cfg.device), "algo": cfg.algo, "obs_dim": obs_dim, "act_dim": act_dim,
           "hidden": list(cfg.sac.hidden), "batch": cfg.sac.batch_size, "runs": runs,
           "sources": len(cfg.source_specs()), "samples": cfg.cup.num_samples,
           "precision": [cfg.sac.precision, cfg.cup.score_precision]}
    t, where = cached_measurement("compile.update", key,
                                  lambda: time_compiled(cfg, obs_dim, act_dim, runs, sources or []))
    saved_s = updates * (t["eager_s"] - t["compiled_s"])
    on = t["eager_s"] >= SPEEDUP_NEEDED * t["compiled_s"] and saved_s > t["compile_s"]
    how = "measured" if where.startswith("measured") else "measured once on this machine, read from its cache"
    return on, {"value": "on" if on else "off",
                "how": f"{how}: {t['eager_s'] * 1e3:.1f} ms eager vs {t['compiled_s'] * 1e3:.1f} ms compiled per "
                       f"update, {t['compile_s']:.0f} s to compile, {updates} updates",
                "seconds": {k: round(v, 6) for k, v in t.items()}, "cached": where == "cache",
                "cache": f"{where}: {cache_path()}"}


def _eager_guess(cfg: TrainConfig) -> float:
    """A rough eager seconds per update from the network's arithmetic (for skipping hopeless probes only):
    ~6 flops per weight per row (forward + backward) for actor and critic twice, at ~50 GFLOP/s."""
    dims = [64, *cfg.sac.hidden, 8]
    weights = sum(a * b for a, b in zip(dims[:-1], dims[1:], strict=True))
    flops = 6 * weights * cfg.sac.batch_size * 5
    if cfg.algo == "cup":
        flops += 2 * weights * cfg.sac.batch_size * cfg.cup.num_samples * (len(cfg.source_specs()) + 1) * 2
    return flops / 50e9
