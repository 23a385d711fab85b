"""`cuprl demo`: the main job. CUP and SAC on a Meta-World task with shipped zoo sources, several seeds
each, through the same pipeline as every experiment (grid -> sweep -> report), then a verdict.

The demo is the `demo` experiment of `cuprl.experiments.grid` with the cpu preset's settings (chosen
by the documented search of benchmarks/results/preset_search/), a short budget and frequent
evaluations. Its report is `cuprl report`'s (curves with 95% bootstrap bands across seeds, IQM,
P(improvement)) plus the transfer verdict of `cuprl.experiments.verdict` on the area under the
success curve. An existing --out folder is continued: finished runs are kept, interrupted ones resume.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from cuprl.errors import CuprlError
from cuprl.experiments.verdict import ALPHA

if TYPE_CHECKING:
    from rich.console import Console

    from cuprl.config import TrainConfig
    from cuprl.experiments.grid import RunSpec
    from cuprl.experiments.verdict import Comparison

DEFAULT_TARGET = "hammer-v3"
DEFAULT_SOURCES = ("zoo:reach-v3", "zoo:push-v3", "zoo:pick-place-v3")


@dataclass
class DemoConfig:
    """The demo's settings (`cuprl demo`'s options)."""

    target: str = DEFAULT_TARGET
    sources: tuple[str, ...] = DEFAULT_SOURCES
    steps: int = 37_500
    """37.5k: 19 min on an idle 2-core Xeon with AMX (40k took 19:59-20:02, benchmarks/results/demo_hammer_40k/);
    44 min on a 2-core AVX2 AMD EPYC, where CUP scores in fp32 (benchmarks/results/demo_amd/)"""
    seeds: int = 3
    seed_start: int = 0
    preset: str = "cpu"
    device: str = "cpu"
    out: str = "demo"
    eval_every: int = 2_500
    eval_episodes: int = 10
    workers: int = field(default_factory=lambda: max(1, min(os.cpu_count() or 1, 8)))
    video: bool = True
    video_size: int = 256
    """frame width and height of the video in pixels"""
    cup_overrides: dict = field(default_factory=dict)
    """CUPConfig fields to change from the preset (e.g. {"guided_exploration": 0.5})"""
    sac_overrides: dict = field(default_factory=dict)
    """SACConfig fields to change from the preset, for both arms (e.g. {"init_temperature": 1.0})"""

    def seed_list(self) -> list[int]:
        return list(range(self.seed_start, self.seed_start + self.seeds))


def demo_runs(demo: DemoConfig) -> list[RunSpec]:
    """The demo's runs: the `demo` grid on the chosen target and sources, one CUP and one SAC run per seed."""
    from cuprl.experiments.grid import expand

    def configure(cfg: TrainConfig) -> TrainConfig:
        # eager: at the demo's budget a compiled update would first cost a timing with its own compilations
        # (~45 s each, per group size) on a fresh machine, and it was slower at every size where measured
        # (benchmarks/results/compile_speed/); `cuprl experiment` keeps `auto`, which pays that once per machine
        return dataclasses.replace(
            cfg, sources=tuple(demo.sources) if cfg.algo != "sac" else (), compile="off",
            cup=dataclasses.replace(cfg.cup, **demo.cup_overrides),
            sac=dataclasses.replace(cfg.sac, **demo.sac_overrides),
        )

    return expand("demo", out=Path(demo.out) / "runs", preset_name=demo.preset, steps=demo.steps,
                  seeds=demo.seed_list(), device=demo.device, tasks=[demo.target], eval_every=demo.eval_every,
                  eval_episodes=demo.eval_episodes, configure=configure)


def run_demo(demo: DemoConfig) -> Path:
    """Check the target and sources, train (or finish) the demo's runs, write the report and the verdict."""
    from rich.console import Console

    from cuprl.envs.factory import EnvSpec, make_env, validate_task
    from cuprl.experiments.paper_report import build_report
    from cuprl.experiments.sweep import run_sweep
    from cuprl.sources.specs import load_sources
    from cuprl.training.skeleton import validate_config

    validate_task(demo.target)
    spec = EnvSpec.of(demo.target, make_env(demo.target, 0))
    load_sources(list(demo.sources), spec.observation_dim, spec.action_dim)  # fail fast, before any process
    runs = demo_runs(demo)
    for r in runs:  # every value checked before a process starts or a folder is made (as `cuprl train` does)
        validate_config(r.config)
    out = Path(demo.out)
    console = Console(stderr=True, soft_wrap=True)
    cup_cfg = next(r.config for r in runs if r.config.algo == "cup")
    console.print(f"cuprl demo: CUP vs SAC on {demo.target}, sources {', '.join(demo.sources)}, {demo.steps} env "
                  f"steps x seeds {demo.seed_list()}, evaluation every {demo.eval_every} steps, {demo.workers} "
                  f"worker processes (a method's seeds stacked in processes cut by their cost on this machine, "
                  f"longest first; the expected time below is from this machine's probe) -> {out}/", highlight=False)
    console.print(f"  CUP: {cup_settings(cup_cfg)}", highlight=False)
    t0 = time.time()
    summary = run_sweep(runs, workers=demo.workers, ea=True, console=console)
    failed = {k: r.get("error") for k, r in summary.runs.items() if r["status"] == "failed"}
    if failed:
        raise CuprlError("; ".join(f"{k}: {e}" for k, e in failed.items()))
    trained = summary.count("done") > 0
    out.mkdir(parents=True, exist_ok=True)
    report = build_report([out / "runs"], out, console=console)
    wall = time.time() - t0
    return write_demo_summary(demo, runs, out, wall, trained, console, report)


def cup_settings(cfg: TrainConfig) -> str:
    """The CUP settings a reader needs to judge the verdict, in one line."""
    c, s = cfg.cup, cfg.sac
    scoring = c.score_precision
    if scoring == "auto":  # what auto means on this machine (cuprl.precision; each run records its own choice)
        from cuprl.precision import auto_precision

        rows = c.num_samples * s.batch_size * (len(cfg.source_specs()) + 1)
        value, record = auto_precision("score", cfg.device, 39 + 4, s.hidden, rows)
        scoring = f"auto = {value} here ({record['how']})"
    return (f"initial temperature {s.init_temperature:g}, KL from {c.kl_start} steps, Eq. 7 log-density "
            f"{c.score_log_prob}, scoring in {scoring}, guided exploration {c.guided_exploration:g}, "
            f"source mean limit {cfg.source_mean_limit}")


def write_demo_summary(demo: DemoConfig, runs: Sequence[RunSpec], out: Path, wall_s: float, trained: bool,
                       console: Console, report: Path) -> Path:
    """The verdict (CUP vs SAC on the area under the success curve), appended to report.md, printed, and
    saved in demo.json; and a video of one final CUP policy. The verdict is the report's own comparison
    (summary.json's "comparisons", `cuprl.experiments.verdict.compare`), relabelled for the sentence."""
    from cuprl.experiments.verdict import Comparison

    found = [c for c in json.loads((report.parent / "summary.json").read_text()).get("comparisons", [])
             if (c["task"], c["ref"], c["other"]) == (demo.target, "cup", "sac")]
    if not found:
        raise CuprlError(f"{out}: the demo needs finished cup and sac runs on {demo.target}")
    cmp = Comparison.from_dict(found[0], ref="CUP", other="SAC")
    # Wall time: this call's, when it trained; a call that only rebuilt the report keeps the earlier figure.
    previous = out / "demo.json"
    if not trained and previous.exists():
        try:
            wall_s = float(json.loads(previous.read_text()).get("wall_s", wall_s))
        except (json.JSONDecodeError, ValueError):
            pass
    video_line = "video: skipped (--no-video)"
    cup_run = min((r for r in runs if r.config.algo == "cup"), key=lambda r: r.seed)
    if demo.video:
        video_line = _video(cup_run.run_dir, demo.target, out, console, demo.video_size)
    cup_cfg = cup_run.config
    lines = [
        "", "## Transfer verdict", "",
        f"**{cmp.sentence()}**", "",
        f"Seeds {demo.seed_list()}; per-seed AUC CUP {[round(v, 3) for v in cmp.ref_auc]}, SAC "
        f"{[round(v, 3) for v in cmp.other_auc]}. CUP: {cup_settings(cup_cfg)}; sources {', '.join(demo.sources)}. "
        f"Wall time of the command that trained the runs: {wall_s / 60:.1f} min. The digits differ from one CPU "
        "to another (floating-point results drift after a few thousand steps); the verdict is what is meant to "
        f"hold. {pooling_hint(demo, out)}", "", video_line, "",
    ]
    # the verdict goes right under the report's first paragraph: it is what the demo is run for
    body = report.read_text().split("\n## ", 1)
    rest = "\n## " + body[1] if len(body) > 1 else ""
    report.write_text(body[0].rstrip("\n") + "\n" + "\n".join(lines) + rest)
    (out / "demo.json").write_text(json.dumps({
        "demo": dataclasses.asdict(demo), "wall_s": wall_s, "comparison": cmp.to_dict(),
    }, indent=2, default=str) + "\n")
    print_verdict(console, cmp, demo, out)
    console.print(f"report: {report}", highlight=False)
    return report


def print_verdict(console: Console, cmp: Comparison, demo: DemoConfig, out: Path) -> None:
    """The verdict's sentence on the console, and how to pool a second group where 3 seeds cannot decide. Markup
    off: rich would read the sentence's "[bootstrap 95% CI ...]" as a style tag and drop it."""
    console.print(cmp.sentence(), highlight=False, markup=False)
    if cmp.verdict == "indistinguishable" and cmp.p_min > ALPHA:
        console.print(pooling_hint(demo, out), highlight=False, markup=False)


def pooling_hint(demo: DemoConfig, out: Path) -> str:
    """How to get a verdict that one group of seeds cannot give: a second group, reported together with the
    first (the report pools every run directory it is given)."""
    n = len(demo.seed_list())
    nxt = demo.seed_start + n
    return (f"{n} seeds per arm can give no two-sided permutation p below {2 / math.comb(2 * n, n):.2f}; to pool a "
            f"second group of {n} seeds (p can then reach {2 / math.comb(4 * n, 2 * n):.4f}): `cuprl demo --seed-start "
            f"{nxt} --out {out}_s{nxt}` and then `cuprl report {out}/runs {out}_s{nxt}/runs --out {out}_pooled`.")


def _video(run_dir: Path, task: str, out: Path, console, size: int) -> str:
    try:
        from cuprl.analysis.video import record_episode
        from cuprl.policies.export import load_policy
        from cuprl.training.evaluate import actor_policy

        actor, _ = load_policy(run_dir)
        v = record_episode(actor_policy(actor), task, 0, out / "cup_final.mp4", size=size)
        return f"video: cup_final.mp4 (success {v['success']:.0f}, return {v['return']:.0f})"
    except CuprlError as e:
        console.print(f"notice: no video, {e}", highlight=False)
        return f"video: skipped ({e})"
