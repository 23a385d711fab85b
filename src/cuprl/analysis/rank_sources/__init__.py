"""Which of my policies help this task? A source report in minutes, before paying for a long run.

Two kinds of evidence, side by side, because either alone misleads:

- **acting alone**: each source drives the target task by itself for N fresh-goal episodes, with its
  deterministic (mean) action and with sampled actions: success, return, and how far its actions are
  from the target's early SAC policy along the states it visits (the CUP run's exported actor at its end:
  CUP's policy is a SAC policy plus guidance). This is what a source *would* earn.
- **what CUP's critic thinks**: a short CUP run (or an existing one): the share of states on which the
  critic picks each source as guidance over the run's last part (metrics.csv's `cup/select/<name>`),
  and each source's mean expected advantage over the target along one episode
  (cuprl.analysis.expected_advantage). This is what CUP *will* pull the policy toward.

When the two disagree, the report says so: on push-back-v3 the critic picks the reach source on a
third of the states, yet reach is the worst of the three acting alone, and CUP's return there ends
behind SAC's (benchmarks/results/main_50k_evaluation_seeds3-5/). `rank_sources` is the library
function (any Gymnasium task, any SourcePolicy); `cuprl rank-sources` is its command.

The package, by job: settings (defaults, bounds, margins), alone (acting alone), evidence (what CUP's
critic thinks; the short CUP run), ranking (rows and orders), verdict (the favourite, the warning, the
recommendation), report (the files and the table); `rank_sources` itself, which runs them in order, is here.
Every name is also reachable as `cuprl.analysis.rank_sources.<name>`, as when this was one module.
"""

from __future__ import annotations

import csv  # noqa: F401  (the single module's imports, still reachable here)
import dataclasses  # noqa: F401
import json  # noqa: F401
import math
import time
from collections.abc import Callable, Sequence  # noqa: F401
from dataclasses import dataclass, field  # noqa: F401
from pathlib import Path
from typing import TYPE_CHECKING, Any  # noqa: F401

import numpy as np  # noqa: F401
import torch  # noqa: F401

from cuprl.analysis.rank_sources.alone import (  # noqa: F401
    AloneJob,
    AloneResult,
    SourceActor,
    _alone_child,
    _exit_with_parent,
    act_alone,
    action_distance,
    sources_alone,
)
from cuprl.analysis.rank_sources.evidence import (  # noqa: F401
    CupEvidence,
    check_bounds,
    check_out,
    check_steps,
    cup_evidence,
    last_part,
    read_cup_run,
    run_short_cup,
    selection_history,
    short_cup_config,
)
from cuprl.analysis.rank_sources.ranking import (  # noqa: F401
    SourceRanking,
    SourceRow,
    _finite,
    alone_key,
    assign_ranks,
    cup_key,
)
from cuprl.analysis.rank_sources.report import (  # noqa: F401
    _cell,
    _json_default,
    format_table,
    plot_ranking,
    write_ranking,
)
from cuprl.analysis.rank_sources.settings import (  # noqa: F401
    ALONE_RETURN_MARGIN,
    ALONE_SUCCESS_MARGIN,
    CSV_COLUMNS,
    DEFAULT_EPISODES,
    DEFAULT_SOURCES,
    DEFAULT_STEPS,
    EA_MARGIN,
    LAST_FRACTION,
    MAX_EPISODES,
    MAX_STEPS,
    SAMPLE_TAG,
    SELECT_MARGIN,
    SHORT_RUN_BUFFER,
    Log,
)
from cuprl.analysis.rank_sources.verdict import (  # noqa: F401
    _critic_view,
    _ordinal,
    _perf,
    clearly_worse_alone,
    critic_favourite,
    disagreement,
    recommend,
)
from cuprl.envs.pool import derive_seed  # noqa: F401
from cuprl.errors import CuprlError
from cuprl.learners.cup import TARGET  # noqa: F401  (the CUP candidate that is the target policy itself)
from cuprl.sources.base import SourcePolicy

if TYPE_CHECKING:
    from cuprl.config import TrainConfig


# `rank_sources` looks up AloneJob, read_cup_run, cup_evidence, ... in this module's namespace, so that a
# test that patches `cuprl.analysis.rank_sources.<name>` reaches the call, as with the single module.
def rank_sources(
    target: str,
    sources: Sequence[SourcePolicy | str] = DEFAULT_SOURCES,
    out: Path | str | None = None,
    *,
    episodes: int = DEFAULT_EPISODES,
    steps: int = DEFAULT_STEPS,
    seed: int = 0,
    run_dir: Path | str | None = None,
    base_config: TrainConfig | None = None,
    cup_dir: Path | str | None = None,
    log: Log | None = None,
    progress: bool = True,
    parallel: bool = True,
) -> SourceRanking:
    """Rank `sources` (SourcePolicy objects, or specs as `cuprl train --sources` takes them) for `target`
    (a Meta-World v3 task or any Gymnasium id with a Box action space).

    `steps` > 0 trains a short CUP run first (`base_config`, default the cpu preset's CUP, into `cup_dir`,
    default OUT/cup_run); `run_dir` ranks from an existing CUP run instead (`steps` is then ignored);
    `steps` = 0 without `run_dir` skips the critic's view (cup_select, cup_ea, action_distance: NaN).
    `parallel` runs the acting-alone rollouts in a child process beside the CUP run (2 cores: the command's
    wall time is then about the CUP run's). With `out`, writes ranking.csv, ranking.json, rank_sources.png
    and the EA along one episode there. `log` receives progress lines (default: none).
    """
    from cuprl.config import preset
    from cuprl.envs.factory import validate_task
    from cuprl.envs.pool import EnvPool
    from cuprl.policies.export import load_policy
    from cuprl.sources.specs import load_source
    from cuprl.training.rundir import read_config
    from cuprl.validation import check_positive_int, check_seed

    say = log or (lambda _m: None)
    t0 = time.perf_counter()
    check_positive_int("episodes", episodes)
    check_positive_int("steps", steps, minimum=0)
    check_bounds(episodes, 0 if run_dir is not None else steps)
    check_seed("seed", seed)
    check_out(out)
    validate_task(target)
    base = base_config if base_config is not None else preset("cpu", "cup")
    if run_dir is None:
        check_steps(steps, base.cup.kl_start)
    else:
        saved = read_cup_run(Path(run_dir))
        if saved["config"].get("task") != target:
            raise CuprlError(f"--run-dir {run_dir} is a run on {saved['config'].get('task')}, not on {target}")
    if not sources:
        raise CuprlError("--sources needs at least one source spec (e.g. zoo:reach-v3,zoo:push-v3)")
    probe = EnvPool(target, [seed])
    spec = probe.spec
    probe.close()
    objs: list[SourcePolicy] = []
    for s in sources:
        src = load_source(s, spec.observation_dim, spec.action_dim) if isinstance(s, str) else s
        src.check_compatible(spec.observation_dim, spec.action_dim)
        objs.append(src)
    names = [s.name for s in objs]
    if len(set(names)) != len(names):
        raise CuprlError(f"source names must be distinct, got {names}")
    if run_dir is not None:
        read_cup_run(Path(run_dir), names)
    specs = list(sources) if all(isinstance(s, str) for s in sources) else []
    out_path = Path(out) if out is not None else None
    notes: list[str] = []
    fixed = bool(read_config(Path(run_dir))["config"].get("fixed_goals", False)) if run_dir else base.fixed_goals

    # the rollouts of every source acting alone start now, beside the CUP run
    job = AloneJob(objs, target, seed, episodes, fixed, verbose=log is not None,
                   parallel=parallel and (run_dir is not None or steps > 0))
    say(f"acting alone: {len(objs)} sources x {episodes} episodes x (deterministic, sampled) on {target}"
        + (" (in a second process)" if job.process is not None else ""))
    try:
        cup_run: Path | None = None
        if run_dir is not None:
            say(f"reading the CUP run {run_dir}")
            cup_run = Path(run_dir)
        elif steps > 0:
            where = Path(cup_dir) if cup_dir is not None else (out_path or Path(".")) / "cup_run"
            cfg = short_cup_config(target, steps, seed, where, specs, base, progress=progress)
            say(f"short CUP run: {steps} env steps on {target} (KL from {cfg.cup.kl_start}), seed {seed} -> {where}")
            cup_run = run_short_cup(cfg, objs)
        else:
            notes.append("--steps 0 and no --run-dir: no CUP run, so cup_select, cup_ea and action_distance "
                         "are empty")
        cup: CupEvidence | None = None
        reference = None
        if cup_run is not None:
            say("scoring the sources along one episode with the run's critic (EA)")
            cup = cup_evidence(cup_run, names, objs)
            notes += cup.notes
            if (cup_run / "policy.safetensors").exists():
                reference, _ = load_policy(cup_run)
            else:
                notes.append(f"{cup_run} has no exported policy.safetensors: action_distance is left empty")
        alone = job.result()
    finally:
        job.cancel()

    rows = []
    for src, (det, smp) in zip(objs, alone, strict=True):
        row = SourceRow(src.name, det.success_rate, det.mean_return, success_sampled=smp.success_rate,
                        return_sampled=smp.mean_return)
        if reference is not None:
            row.action_distance = action_distance(src, reference, det.states)
        if cup is not None:
            row.cup_select, row.cup_ea = cup.select.get(src.name, math.nan), cup.ea.get(src.name, math.nan)
        rows.append(row)
    target_alone = None
    if reference is not None:
        from cuprl.training.evaluate import actor_policy, evaluate

        res = evaluate(actor_policy(reference), target, seed, episodes, fixed_goals=fixed)
        target_alone = AloneResult(res.success_rate, res.mean_return)
        say(f"the CUP run's own policy on the same episodes: success {res.success_rate:.2f}, "
            f"return {res.mean_return:.1f}")

    rows = assign_ranks(rows)
    warning = disagreement(rows)
    ranking = SourceRanking(
        target=target, rows=rows, target_alone=target_alone, cup=cup, disagreement=warning,
        recommendation=recommend(rows, target_alone, warning), notes=notes,
        settings={"episodes": episodes, "steps": 0 if run_dir is not None else steps, "seed": seed,
                  "run_dir": str(cup_run) if cup_run else None, "sources": names,
                  "last_fraction": LAST_FRACTION, "wall_s": 0.0},
    )
    ranking.settings["wall_s"] = round(time.perf_counter() - t0, 1)
    if out_path is not None:
        write_ranking(ranking, out_path)
    return ranking
