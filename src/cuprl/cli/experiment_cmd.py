"""`cuprl experiment NAME`: run one of the paper's named experiments as a resumable sweep."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated, Literal

import tyro
from tyro.conf import FlagCreatePairsOff, Positional

from cuprl.cli.common import hint, parse
from cuprl.errors import CuprlError
from cuprl.registry import METHODS
from cuprl.validation import check_nonnegative, check_positive_int


@dataclass(frozen=True)
class ExperimentArgs:
    """Expand a named experiment into runs (task x method x seed) under OUT/NAME/TASK/METHOD/sSEED and
    train them: locally one spawned process per core (one torch thread each), or as Ray tasks on a
    cluster. Rerunning the same command continues the sweep: finished runs are skipped, interrupted ones
    resume from their checkpoints, failed ones are retried; OUT/NAME/sweep_status.json says which is
    which. Then: cuprl report OUT/NAME --out REPORT_DIR."""

    name: Annotated[Positional[str | None], hint(metavar="[NAME]", note="(see --list)")] = None
    """experiment name"""
    listing: Annotated[bool, tyro.conf.arg(name="list"), FlagCreatePairsOff] = False
    """list the experiments, their sizes and what each is"""
    backend: Literal["local", "ray"] = "local"
    """local: a spawn process pool on this machine; ray: one Ray task per run"""
    address: Annotated[str | None, hint("start a local Ray instance", "ADDRESS")] = None
    """Ray cluster address (e.g. ray://head:10001 or auto)"""
    out: Annotated[str, hint(metavar="DIR")] = "experiments"
    """sweep root folder"""
    workers: Annotated[int | None, hint("local: the CPU cores; ray: as many as the cluster fits", "INT")] = None
    """runs at once"""
    preset: Literal["cpu", "paper"] = "cpu"
    """hyper-parameter preset"""
    steps: Annotated[int | None, hint("the preset's", "INT")] = None
    """env steps per run"""
    seeds: Annotated[int | None, hint("6, as in the paper", "INT")] = None
    """seeds per method, 0..N-1"""
    tasks: Annotated[str | None, hint("the experiment's own", "TASKS")] = None
    """comma-separated targets replacing the experiment's (e.g. push-wall-v3,pick-place-wall-v3)"""
    methods: Annotated[str | None, hint("all of the experiment's", "METHODS")] = None
    """comma-separated method columns to keep (e.g. cup,sac; --dry-run lists them)"""
    eval_every: Annotated[int | None, hint("the preset's", "INT")] = None
    """env steps between evaluations"""
    eval_episodes: Annotated[int | None, hint("the preset's, 10", "INT")] = None
    """episodes per evaluation"""
    device: str = "cpu"
    """torch device of every run, e.g. cuda"""
    precision: Annotated[Literal["auto", "fp32", "bf16"] | None, hint("the preset's, auto", "{auto,fp32,bf16}")] = None
    """network compute precision; bf16 = autocast; auto = bf16 where this machine runs it faster (cuprl.precision)"""
    gpus_per_run: Annotated[float | None, hint("1 with --device cuda, else 0", "FLOAT")] = None
    """ray: GPUs each task reserves (0.25 packs 4 per GPU)"""
    ea: bool = True
    """record sources' expected advantage along an episode when a CUP run finishes (--no-ea skips it)"""
    dry_run: Annotated[bool, FlagCreatePairsOff] = False
    """list the runs and what a sweep would do, train nothing"""

    def validate(self) -> None:
        for name in ("workers", "steps", "seeds", "eval_every", "eval_episodes"):
            if getattr(self, name) is not None:
                check_positive_int(name, getattr(self, name))
        if self.gpus_per_run is not None:
            check_nonnegative("gpus_per_run", self.gpus_per_run)
        if self.listing:
            return  # the list ignores every other option
        if not self.name:
            raise CuprlError("name an experiment (cuprl experiment --list shows them)")
        if not self.dry_run and self.gpus_per_run and not self.device.startswith("cuda"):
            raise CuprlError("--gpus-per-run needs --device cuda")


def main(argv: Sequence[str]) -> int:
    return run(parse(ExperimentArgs, argv, "cuprl experiment"))


# The reference tables (cuprl.experiments.sweep_scheduler), used only where this machine has no measurement.
COST_VS_SAC = {m.name: m.cost_vs_sac for m in METHODS.values()}


def estimate_line(planned, workers: int | None) -> str:
    """The expected wall-clock time of the runs still to train (new ones, and the rest of resumed ones), packed
    into jobs as the sweep packs them (`sweep_scheduler.plan_jobs`): each job's seconds from this machine's own
    probe (its env step and stacked update, measured once per machine and cached), else from the reference
    tables; the line says which."""
    import os

    from cuprl.experiments.sweep_scheduler import plan_jobs

    if workers:
        cores = workers
    else:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    todo = {spec.key: spec for spec, state in planned if state in ("new", "resume")}
    if not todo:
        return "estimated time: nothing left to train"
    packing = plan_jobs(todo, list(todo), cores)
    hours = packing.core_s / 3600
    at_once = min(cores, len(packing.jobs))
    where = ("measured on this machine: its env step and stacked update, cached per machine"
             if packing.source == "this machine's probe" else
             f"{packing.source}: the reference tables of docs/experiments.md, a 2-core reference machine")
    return (f"estimated time: ~{hours:.1f} core-hours for {len(todo)} run(s) in {len(packing.jobs)} process(es), "
            f"~{packing.wall_s / 3600:.1f} h wall with {at_once} at once, per-core loads "
            f"{', '.join(f'{x / 3600:.1f}' for x in packing.loads)} h (costs {where}; more sources cost more; "
            "GPUs not measured)")


def _split(value: str | None) -> list[str] | None:
    return None if value is None else [v.strip() for v in value.split(",") if v.strip()]


def run(args: ExperimentArgs) -> int:
    from rich.console import Console

    from cuprl.experiments.grid import DEFAULT_SEEDS, describe, expand

    if args.listing:
        seeds = args.seeds or DEFAULT_SEEDS
        rows = describe(seeds)
        width = max(len(n) for n, _, _ in rows)
        print(f"{'experiment':<{width}}  runs  ({seeds} seeds; size = tasks x methods x seeds)")
        for name, size, text in rows:
            print(f"{name:<{width}}  {size:>4}  {text}")
        return 0
    runs = expand(args.name, out=args.out, preset_name=args.preset, steps=args.steps, seeds=args.seeds,
                  device=args.device, precision=args.precision, tasks=_split(args.tasks),
                  methods=_split(args.methods), eval_every=args.eval_every, eval_episodes=args.eval_episodes)
    if args.dry_run:
        from cuprl.experiments.sweep import plan, stale_status, sweep_root

        notice = stale_status(sweep_root(runs))
        if notice:
            print(f"notice: {notice}")

        counts: dict[str, int] = {}
        for spec, state in plan(runs):
            counts[state] = counts.get(state, 0) + 1
            c = spec.config
            print(f"{state:<9} {spec.run_dir}  algo={c.algo} steps={c.steps} preset={c.preset} "
                  f"sources={','.join(c.source_specs()) or '-'}"
                  + (f" beta1={c.cup.beta1:g} beta2={c.cup.beta2:g}" if c.algo == "cup" else ""))
        print(f"{args.name}: {len(runs)} runs ({', '.join(f'{v} {k}' for k, v in sorted(counts.items()))})")
        print(estimate_line(plan(runs), args.workers))
        return 0
    from cuprl.experiments.sweep import run_sweep

    console = Console(stderr=True, soft_wrap=True)
    summary = run_sweep(runs, backend=args.backend, workers=args.workers, address=args.address,
                        gpus_per_run=args.gpus_per_run, ea=args.ea, console=console)
    if summary.failed:
        console.print(f"{len(summary.failed)} run(s) failed or were refused (errors in {summary.status_path}); "
                      "rerunning the same command retries failed runs", highlight=False)
        return 1
    return 0
