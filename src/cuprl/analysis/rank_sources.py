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
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from cuprl.envs.pool import derive_seed
from cuprl.errors import CuprlError
from cuprl.learners.cup import TARGET  # the CUP candidate that is the target policy itself
from cuprl.sources.base import SourcePolicy

if TYPE_CHECKING:
    from cuprl.config import TrainConfig

DEFAULT_SOURCES = ("zoo:reach-v3", "zoo:push-v3", "zoo:pick-place-v3")
DEFAULT_EPISODES = 10
"""fresh-goal episodes per source and action mode (a default call must fit in 5 minutes on 2 cores)"""
DEFAULT_STEPS = 12_000
"""env steps of the short CUP run: the cpu preset's 10k before the KL starts, then 2k of scoring"""
LAST_FRACTION = 0.25
"""the part of the rows after the KL start (the latest ones) that the selection share averages"""
SELECT_MARGIN = 0.02
"""selection shares closer than this (2% of the states) do not make one source the critic's favourite"""
EA_MARGIN = 0.10
"""nor do mean EAs closer than this fraction of the larger magnitude"""
ALONE_SUCCESS_MARGIN = 0.2
ALONE_RETURN_MARGIN = 0.5
"""a source is clearly worse alone than the best one when its success is lower by ALONE_SUCCESS_MARGIN (2 of 10
episodes) or its return by more than ALONE_RETURN_MARGIN of the best's magnitude; closer is within the noise of
a few episodes (push-wall-v3's push and pick-place swap places between 10 and 20 episodes)"""
SHORT_RUN_BUFFER = 100_000
"""replay capacity of the short CUP run"""
SAMPLE_TAG = 11
"""derive_seed tag of the sampled-action generator (1-8 are the trainers', cuprl.training.skeleton)"""
CSV_COLUMNS = ("source", "success_alone", "return_alone", "cup_select", "cup_ea", "success_sampled",
               "return_sampled", "action_distance", "rank_alone", "rank_cup")

Log = Callable[[str], None]


# ----- acting alone --------------------------------------------------------------------------------
class SourceActor:
    """A source as a numpy policy for cuprl.training.evaluate: its deterministic action tanh(mean), or a
    sample tanh(mean + std * eps) from a seeded generator; with `record`, it keeps every observation it
    is asked about (the states it visits), for `action_distance`."""

    def __init__(self, source: SourcePolicy, sampled: bool = False, seed: int = 0, record: bool = False):
        self.source, self.sampled, self.record = source, sampled, record
        self.generator = torch.Generator().manual_seed(derive_seed(seed, SAMPLE_TAG))
        self.states: list[np.ndarray] = []

    @torch.no_grad()
    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if self.record:
            self.states.append(np.array(obs, dtype=np.float32))
        mean, log_std = self.source.distribution(torch.as_tensor(obs, dtype=torch.float32))
        if not self.sampled:
            return torch.tanh(mean).numpy()
        eps = torch.randn(mean.shape, generator=self.generator)
        return torch.tanh(mean + log_std.exp() * eps).numpy()


@dataclass
class AloneResult:
    """One source acting alone on the target, in one action mode."""

    success_rate: float
    mean_return: float
    states: np.ndarray | None = field(default=None, repr=False)
    """the observations it acted on (with `record_states`), (n, observation_dim)"""


def act_alone(source: SourcePolicy, task: str, seed: int, episodes: int, *, sampled: bool = False,
              record_states: bool = False, fixed_goals: bool = False) -> AloneResult:
    """`source` alone on `task` for `episodes` fresh-goal episodes: the episodes a run with seed `seed`
    evaluates on (cuprl.training.evaluate: the same layouts for every source, so they compare fairly).
    The one implementation of "a source acting alone" (benchmarks/sources_on_targets.py calls it)."""
    from cuprl.training.evaluate import evaluate

    actor = SourceActor(source, sampled, seed, record_states)
    res = evaluate(actor, task, seed, episodes, fixed_goals=fixed_goals)
    states = np.concatenate(actor.states) if actor.states else None
    return AloneResult(res.success_rate, res.mean_return, states)


@torch.no_grad()
def action_distance(source: SourcePolicy, reference: torch.nn.Module, states: np.ndarray | None) -> float:
    """Mean over `states` of the per-dimension RMS distance between the deterministic actions of `source`
    and of `reference` (a TanhGaussianActor): 0 when they act alike, up to 2 (opposite corners)."""
    if states is None or not len(states):
        return math.nan
    o = torch.as_tensor(states, dtype=torch.float32)
    mean, _ = source.distribution(o)
    ref_mean, _ = reference(o)
    return float((torch.tanh(mean) - torch.tanh(ref_mean)).pow(2).mean(-1).sqrt().mean())


def sources_alone(sources: Sequence[SourcePolicy], task: str, seed: int, episodes: int, fixed_goals: bool = False,
                  verbose: bool = False) -> list[tuple[AloneResult, AloneResult]]:
    """Every source alone: (deterministic, with its visited states; sampled) per source. `verbose` prints a
    progress line per source on stderr (this runs in a child process beside the CUP run)."""
    import sys

    out = []
    for i, src in enumerate(sources):
        det = act_alone(src, task, seed, episodes, record_states=True, fixed_goals=fixed_goals)
        smp = act_alone(src, task, seed, episodes, sampled=True, fixed_goals=fixed_goals)
        if verbose:
            print(f"  alone {i + 1}/{len(sources)} {src.name}, {episodes} episodes: success {det.success_rate:.2f} "
                  f"(sampled {smp.success_rate:.2f}), return {det.mean_return:.1f} (sampled {smp.mean_return:.1f})",
                  file=sys.stderr, flush=True)
        out.append((det, smp))
    return out


def _exit_with_parent(parent_pid: int) -> None:
    """In the child: end it when its parent ends in any way (SIGKILL included), instead of finishing the
    rollouts for nobody. Linux's parent-death signal where it exists, else a thread that watches the
    parent's pid (a child is re-parented when its parent dies)."""
    import os
    import signal
    import threading

    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os._exit(1)

    if os.getppid() != parent_pid:  # the parent ended before the signal was set
        os._exit(1)
    threading.Thread(target=watch, daemon=True).start()


def _alone_child(conn: Any, args: tuple, parent_end: Any = None, parent_pid: int | None = None) -> None:
    """Child-process body of `AloneJob`: the results (or the error, in one line) back through `conn`.
    `parent_end`: the parent's end of the pipe, which a forked child inherits; closed first, so that a
    write to a pipe whose reader is gone fails (EPIPE) instead of blocking forever."""
    import signal

    # a forked child inherits the parent's handlers (cuprl's SIGTERM raises in the parent's main thread):
    # the parent stops the child with SIGTERM (AloneJob.cancel), and Ctrl-C, sent to both, is the parent's
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if parent_end is not None:
        parent_end.close()
    if parent_pid is not None:
        _exit_with_parent(parent_pid)
    torch.set_num_threads(1)
    try:
        try:
            message: tuple = ("ok", sources_alone(*args))
        except Exception as e:  # reported by the parent in one line
            message = ("error", f"{type(e).__name__}: {e}" if not isinstance(e, CuprlError) else str(e))
        conn.send(message)
    except OSError:  # the parent is gone (its end of the pipe closed): nobody to report to
        pass
    finally:
        conn.close()


class AloneJob:
    """`sources_alone` in a child process, so that on 2 cores the rollouts run beside the short CUP run
    instead of after it. Forked where the OS can (Linux: no re-import, and a caller's script needs no
    `if __name__ == "__main__"` guard; it is started before any training thread exists), spawned
    elsewhere, where the sources must then pickle: those that do not run in this process instead, when
    `result()` is asked for."""

    def __init__(self, sources: Sequence[SourcePolicy], task: str, seed: int, episodes: int, fixed_goals: bool,
                 verbose: bool, parallel: bool = True):
        import multiprocessing as mp
        import pickle

        self.args = (list(sources), task, seed, episodes, fixed_goals, verbose)
        self.process = self.conn = None
        method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
        if parallel and method == "spawn":
            try:
                pickle.dumps(self.args)
            except Exception:  # anything unpicklable: run here instead
                parallel = False
        if parallel:
            import os

            ctx = mp.get_context(method)
            self.conn, child = ctx.Pipe(duplex=False)
            inherited = self.conn if method == "fork" else None  # a spawned child gets only what it is passed
            self.process = ctx.Process(target=_alone_child, args=(child, self.args, inherited, os.getpid()),
                                       daemon=True)
            self.process.start()
            child.close()

    def result(self) -> list[tuple[AloneResult, AloneResult]]:
        if self.process is None:
            return sources_alone(*self.args)
        try:
            status, value = self.conn.recv()
        except EOFError:
            raise CuprlError(f"the acting-alone rollouts stopped (exit code {self.process.exitcode})") from None
        finally:
            self.process.join()
        if status != "ok":
            raise CuprlError(f"acting alone: {value}")
        return value

    def cancel(self) -> None:
        if self.process is not None and self.process.is_alive():
            self.process.terminate()
            self.process.join()


# ----- what CUP's critic thinks ----------------------------------------------------------------------
@dataclass
class CupEvidence:
    """What one CUP run says about each source."""

    run_dir: Path
    kl_start: int
    select: dict[str, float]
    """share of sampled states on which each candidate (the sources and "target") was the guidance,
    averaged over the last LAST_FRACTION of the metrics rows after kl_start"""
    ea: dict[str, float]
    """each source's mean expected advantage over the target along one episode (NaN: not available)"""
    rows_used: tuple[int, int]
    """(first, last) step of the metrics rows averaged"""
    history: list[dict[str, float]]
    """per metrics row: "step" and each candidate's selection share"""
    ea_rows: list[dict[str, float]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def read_cup_run(run_dir: Path, source_names: Sequence[str] | None = None) -> dict[str, Any]:
    """A CUP run directory's config.json, checked: readable, a CUP run, with metrics; one-line CuprlError
    otherwise (`source_names`: the run must have used exactly these sources)."""
    from cuprl.training.rundir import read_config

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise CuprlError(f"--run-dir {run_dir}: no such directory")
    try:
        saved = read_config(run_dir)
        algo = saved["config"]["algo"]
    except (OSError, KeyError, TypeError) as e:
        raise CuprlError(f"--run-dir {run_dir}: cannot read its config.json ({type(e).__name__}: {e})") from None
    except CuprlError as e:
        raise CuprlError(f"--run-dir {run_dir}: {e}") from None
    if algo != "cup":
        raise CuprlError(f"--run-dir {run_dir} is a {algo} run; the critic's view needs a CUP run")
    if not (run_dir / "metrics.csv").is_file():
        raise CuprlError(f"--run-dir {run_dir} has no metrics.csv (the run has not reached its first evaluation)")
    names = list(saved.get("sources") or saved["config"].get("sources") or [])
    if source_names is not None and names and list(source_names) != names:
        raise CuprlError(f"--run-dir {run_dir} was trained with sources {', '.join(names)}, not "
                         f"{', '.join(source_names)}; leave --sources out to rank the run's own")
    return saved


def selection_history(rows: list[dict[str, float]], candidates: Sequence[str]) -> list[dict[str, float]]:
    """Per metrics row with selection columns: its step and every candidate's selection share."""
    out = []
    for r in rows:
        shares = {c: r.get(f"cup/select/{c}", math.nan) for c in candidates}
        if all(math.isfinite(v) for v in shares.values()):
            out.append({"step": r["step"], **shares})
    return out


def last_part(history: list[dict[str, float]], kl_start: int,
              fraction: float = LAST_FRACTION) -> list[dict[str, float]]:
    """The latest `fraction` (at least one) of the history rows logged after the KL started."""
    after = [h for h in history if h["step"] > kl_start]
    return after[-max(1, math.ceil(len(after) * fraction)):] if after else []


def cup_evidence(run_dir: Path, source_names: Sequence[str] | None = None,
                 sources: list[SourcePolicy] | None = None, ea_samples: int = 32,
                 last_fraction: float = LAST_FRACTION) -> CupEvidence:
    """Selection shares (metrics.csv, the last part after kl_start) and mean expected advantages (one
    episode of the run's final policy, scored by its final critic) of a CUP run. Without a checkpoint
    (a committed run folder) the EA comes from its analysis/ea_along_episode.csv, else it is NaN."""
    from cuprl.training.rundir import latest_checkpoint, read_metrics

    run_dir = Path(run_dir)
    saved = read_cup_run(run_dir, source_names)
    cfg = saved["config"]
    names = list(source_names or saved.get("sources") or cfg.get("sources") or [])
    kl_start = int(cfg.get("cup", {}).get("kl_start", 0))
    candidates = [*names, TARGET]
    history = selection_history(read_metrics(run_dir), candidates)
    if not history:
        raise CuprlError(f"--run-dir {run_dir}: metrics.csv has no cup/select/ columns for "
                         f"{', '.join(candidates)}")
    part = last_part(history, kl_start, last_fraction)
    notes = []
    if not part:
        notes.append(f"no evaluation after the KL start ({kl_start} steps): the critic had not scored anything; "
                     "the selection columns are left empty")
        select = dict.fromkeys(candidates, math.nan)
        used = (0, 0)
    else:
        select = {c: float(np.mean([h[c] for h in part])) for c in candidates}
        used = (int(part[0]["step"]), int(part[-1]["step"]))
    ea_rows: list[dict[str, float]] = []
    if latest_checkpoint(run_dir) is not None and part:
        from cuprl.analysis.expected_advantage import ea_along_episode

        ea_rows = ea_along_episode(run_dir, num_samples=ea_samples, sources=sources)
    elif (run_dir / "analysis" / "ea_along_episode.csv").is_file():
        with (run_dir / "analysis" / "ea_along_episode.csv").open() as f:
            ea_rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
        notes.append("EA read from the run's analysis/ea_along_episode.csv (it has no checkpoint)")
    else:
        notes.append("no checkpoint and no analysis/ea_along_episode.csv: the EA column is left empty")
    ea = {n: float(np.mean([r[f"ea/{n}"] for r in ea_rows])) if ea_rows and f"ea/{n}" in ea_rows[0] else math.nan
          for n in names}
    return CupEvidence(run_dir, kl_start, select, ea, used, history, ea_rows, notes)


def short_cup_config(target: str, steps: int, seed: int, run_dir: Path, specs: Sequence[str] = (),
                     base: TrainConfig | None = None, progress: bool = True) -> TrainConfig:
    """The short CUP run's settings: `base` (default: the cpu preset's CUP) on `target`, with about 14
    evaluations of one episode (rows for the selection-over-time figure, at little cost), one checkpoint
    at the end (for the EA) and a replay buffer of SHORT_RUN_BUFFER transitions (the preset's 1M would
    allocate ~0.4 GB; a run shorter than this never fills either, so it learns the same). Only settings a
    resume may change depend on `steps`, so a rerun with a larger --steps continues the run."""
    from cuprl.config import preset

    cfg = base if base is not None else preset("cpu", "cup")
    every = max(500, round(steps / 14 / 500) * 500)
    return dataclasses.replace(
        cfg, task=target, algo="cup", steps=steps, seed=seed, run_dir=str(run_dir), sources=tuple(specs),
        eval_every=every, eval_episodes=1, checkpoint_every=steps,
        buffer_size=max(SHORT_RUN_BUFFER, cfg.sac.batch_size), progress=progress, resume=True,
    )


MAX_EPISODES = 1000
"""the most fresh-goal episodes per source and action mode (the defaults' 10 take about a minute)"""
MAX_STEPS = 200_000
"""the most env steps of the short CUP run (the default 12k take about 3 min on 2 cores; a longer run is
trained with `cuprl train` and ranked from with --run-dir)"""


def check_bounds(episodes: int, steps: int) -> None:
    """`--episodes` and `--steps` within what a report in minutes can take."""
    if episodes > MAX_EPISODES:
        raise CuprlError(f"--episodes {episodes} is more than rank-sources rolls out (at most {MAX_EPISODES} "
                         f"per source; default {DEFAULT_EPISODES})")
    if steps > MAX_STEPS:
        raise CuprlError(f"--steps {steps} is longer than rank-sources' short CUP run (at most {MAX_STEPS}; default "
                         f"{DEFAULT_STEPS}); train a longer run with cuprl train and rank from it with --run-dir")


def check_out(out: Path | str | None) -> None:
    """`--out` names a report folder that exists or can be made: not empty, not a file, writable."""
    from cuprl.training.rundir import check_writable_folder

    if out is None:
        return
    if not str(out).strip():
        raise CuprlError(f"--out must name a folder for the report, got {str(out)!r}")
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise CuprlError(f"--out {path} is a file; --out names the report folder (made if missing)")
    check_writable_folder(path, f"--out {path}", "; choose a writable --out")


def check_steps(steps: int, kl_start: int) -> None:
    """`--steps` must reach past the KL start, or be 0 (no CUP run): before it nothing is scored."""
    if 0 < steps <= kl_start:
        raise CuprlError(f"--steps {steps} does not pass the CUP KL start ({kl_start} env steps): the critic will "
                         f"not have scored anything; use --steps above {kl_start} (default {DEFAULT_STEPS}), or "
                         "--steps 0 to skip the CUP run")


def run_short_cup(cfg: TrainConfig, sources: list[SourcePolicy]) -> Path:
    """Train (or finish, or reuse) the short CUP run in cfg.run_dir. An existing folder with the same
    settings is continued or reused; one with other settings is refused in one line."""
    from cuprl.config import to_dict
    from cuprl.training.loop import train
    from cuprl.training.rundir import RESUMABLE_CHANGES, config_differences, read_config

    run_dir = Path(str(cfg.run_dir))
    if (run_dir / "config.json").exists():
        saved = read_config(run_dir)["config"]
        diff = [k for k, _, _ in config_differences(to_dict(cfg), saved) if k not in RESUMABLE_CHANGES]
        if diff:
            raise CuprlError(f"{run_dir} holds a CUP run with other settings ({', '.join(diff)}); choose another "
                             f"--out, or rank from that run as it is with --run-dir {run_dir}")
    train(cfg, sources)
    return run_dir


# ----- the ranking ---------------------------------------------------------------------------------
@dataclass
class SourceRow:
    """One line of ranking.csv."""

    source: str
    success_alone: float
    return_alone: float
    cup_select: float = math.nan
    cup_ea: float = math.nan
    success_sampled: float = math.nan
    return_sampled: float = math.nan
    action_distance: float = math.nan
    rank_alone: int = 0
    rank_cup: int | None = None


@dataclass
class SourceRanking:
    """The report: one row per source (best acting alone first), the CUP evidence, and the verdict."""

    target: str
    rows: list[SourceRow]
    target_alone: AloneResult | None
    """the target's early policy (the CUP run's, at its end) on the same episodes, deterministic"""
    cup: CupEvidence | None
    disagreement: str | None
    recommendation: str
    notes: list[str]
    settings: dict[str, Any]

    def table(self) -> list[dict[str, Any]]:
        """The rows as dicts with CSV_COLUMNS as keys (NaN where a column was not measured)."""
        return [{c: getattr(r, c) for c in CSV_COLUMNS} for r in self.rows]

    def to_dict(self) -> dict[str, Any]:
        cup = None
        if self.cup is not None:
            cup = {"run_dir": str(self.cup.run_dir), "kl_start": self.cup.kl_start, "select": self.cup.select,
                   "ea": self.cup.ea, "rows_used": list(self.cup.rows_used), "history": self.cup.history}
        return {"target": self.target, "rows": self.table(),
                "target_alone": dataclasses.asdict(self.target_alone) if self.target_alone else None,
                "cup": cup, "disagreement": self.disagreement, "recommendation": self.recommendation,
                "notes": self.notes, "settings": self.settings}


def _finite(x: float | None) -> bool:
    return x is not None and math.isfinite(x)


def alone_key(r: SourceRow) -> tuple[float, float]:
    """Acting alone: success first, then return (NaN success, e.g. a task without one, counts as 0)."""
    return (r.success_alone if _finite(r.success_alone) else 0.0, r.return_alone)


def cup_key(r: SourceRow) -> tuple[float, float]:
    """The critic's view: selection share first, then mean expected advantage (which orders the sources
    while the critic still picks none of them, as in every short run of the cpu preset)."""
    return (r.cup_select, r.cup_ea if _finite(r.cup_ea) else -math.inf)


def assign_ranks(rows: list[SourceRow]) -> list[SourceRow]:
    """Sort best-alone first and number both rankings (1 = best; rank_cup None without CUP evidence)."""
    rows = sorted(rows, key=alone_key, reverse=True)
    for i, r in enumerate(rows):
        r.rank_alone = i + 1
    for i, r in enumerate(sorted((r for r in rows if _finite(r.cup_select)), key=cup_key, reverse=True)):
        r.rank_cup = i + 1
    return rows


def critic_favourite(rows: list[SourceRow]) -> SourceRow | None:
    """The source CUP's critic clearly ranks first, or None (no evidence, or no clear first).

    Clearly: picked on SELECT_MARGIN more of the states than any other source; or, among the sources
    whose shares are that close (a short run's are all 0), a mean EA above the runner-up's by more than
    EA_MARGIN of the larger magnitude. The margins keep noise from being read as a preference (hammer-v3's
    short run had EAs of -0.747, -0.748 and -0.751); they are round numbers, not tuned."""
    if not rows or not all(_finite(r.cup_select) for r in rows):
        return None
    by_select = sorted(rows, key=lambda r: r.cup_select, reverse=True)
    top = by_select[0]
    if top.cup_select > 0 and (len(rows) == 1 or top.cup_select - by_select[1].cup_select >= SELECT_MARGIN):
        return top
    close = sorted((r for r in rows if top.cup_select - r.cup_select < SELECT_MARGIN and _finite(r.cup_ea)),
                   key=lambda r: r.cup_ea, reverse=True)
    if len(close) < 2:
        return close[0] if close else None
    a, b = close[0].cup_ea, close[1].cup_ea
    return close[0] if a - b > EA_MARGIN * max(abs(a), abs(b)) else None


def _critic_view(favourite: SourceRow, other: SourceRow) -> str:
    ea = (f"its expected advantages rank {favourite.source} first (mean EA {favourite.cup_ea:+.3f}; "
          f"{other.source}: {other.cup_ea:+.3f})")
    if favourite.cup_select - other.cup_select >= SELECT_MARGIN:
        return (f"CUP's critic picks {favourite.source} most ({favourite.cup_select:.0%} of states; "
                f"{other.source}: {other.cup_select:.0%})")
    if favourite.cup_select < SELECT_MARGIN:
        return f"CUP's critic picks (almost) no source yet (the target on nearly every state), and {ea}"
    return (f"CUP's critic picks {favourite.source} and {other.source} about as often ({favourite.cup_select:.0%}, "
            f"{other.cup_select:.0%}), and {ea}")


def clearly_worse_alone(row: SourceRow, best: SourceRow) -> bool:
    """`row` acts clearly worse alone than `best` (the margins above), not just within a few episodes' noise."""
    s_row, s_best = alone_key(row)[0], alone_key(best)[0]
    return (s_best - s_row >= ALONE_SUCCESS_MARGIN - 1e-9
            or best.return_alone - row.return_alone > ALONE_RETURN_MARGIN * abs(best.return_alone))


def disagreement(rows: list[SourceRow]) -> str | None:
    """A warning when CUP's critic clearly favours a source that acts clearly worse alone than the best one.

    Nothing is said without CUP evidence, without a clear favourite (`critic_favourite`), or when the
    favourite acts about as well alone as the best (`clearly_worse_alone`)."""
    favourite = critic_favourite(rows)
    if favourite is None or len(rows) < 2:
        return None
    ranked = sorted(rows, key=alone_key, reverse=True)
    best = ranked[0]
    if favourite.source == best.source or not clearly_worse_alone(favourite, best):
        return None
    place = ranked.index(favourite) + 1
    return (f"the rankings disagree: {best.source} acts best alone ({_perf(best.success_alone, best.return_alone)}), "
            f"but {_critic_view(favourite, best)}; {favourite.source} is {_ordinal(place)} of {len(rows)} alone "
            f"({_perf(favourite.success_alone, favourite.return_alone)}), and CUP would pull the policy toward it "
            "(on push-back-v3 this cost CUP return against SAC)")


def _perf(success: float, ret: float) -> str:
    """`success 0.15, return 74`, or `return 74` for a task that reports no success (NaN)."""
    return (f"success {success:.2f}, " if _finite(success) else "") + f"return {ret:.0f}"


def _ordinal(n: int) -> str:
    return f"{n}{'th' if 10 <= n % 100 <= 20 else {1: 'st', 2: 'nd', 3: 'rd'}.get(n % 10, 'th')}"


def recommend(rows: list[SourceRow], target_alone: AloneResult | None, warning: str | None) -> str:
    """One line: which source to reuse first, and what to leave out or check."""
    ranked = sorted(rows, key=alone_key, reverse=True)
    best = ranked[0]
    how = f"{_perf(best.success_alone, best.return_alone)} alone"
    if target_alone is not None and alone_key(best) <= (
            target_alone.success_rate if _finite(target_alone.success_rate) else 0.0, target_alone.mean_return):
        return (f"no source acts better alone than the short run's own policy "
                f"({_perf(target_alone.success_rate, target_alone.mean_return)}; best source {best.source}: {how}): "
                "reusing these is unlikely to pay early; train SAC, or find a closer source")
    if len(ranked) > 1 and alone_key(ranked[1]) == alone_key(best):
        return (f"{best.source} and {ranked[1].source} do exactly as well alone ({how}); acting alone cannot "
                "tell them apart")
    favourite = critic_favourite(rows)
    if all(r.success_alone == 0 for r in rows):  # a task with a success flag, and not one success
        return (f"no source succeeds alone in any episode (best return: {best.source}, {best.return_alone:.0f}); "
                "reuse is unlikely to pay early: compare against SAC before a long CUP run"
                + (f", and leave {favourite.source} out: CUP's critic favours it but it acts worse alone"
                   if warning and favourite is not None else ""))
    if warning and favourite is not None:
        return (f"reuse {best.source} first ({how}); CUP's critic favours {favourite.source}, which acts worse "
                "alone: consider a CUP run without it, and compare against SAC before trusting CUP here")
    if favourite is not None and favourite.source == best.source:
        view = (f"CUP's critic picks it most ({best.cup_select:.0%} of states)" if best.cup_select >= SELECT_MARGIN
                else "CUP's critic's expected advantages rank it first, though it picks (almost) no source yet")
        return f"reuse {best.source}: best acting alone ({how}), and {view}"
    if favourite is not None:
        return (f"reuse {best.source} first ({how}); CUP's critic favours {favourite.source}, which acts about as "
                f"well alone ({_perf(favourite.success_alone, favourite.return_alone)})")
    if all(_finite(r.cup_select) for r in rows):
        return (f"reuse {best.source} first ({how}); CUP's critic cannot tell the sources apart yet (selection "
                "shares and expected advantages too close)")
    return f"reuse {best.source} first ({how})"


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


# ----- output ----------------------------------------------------------------------------------------
def _cell(v: Any) -> Any:
    return "" if isinstance(v, float) and not math.isfinite(v) else "" if v is None else v


def write_ranking(ranking: SourceRanking, out: Path) -> list[Path]:
    """ranking.csv (CSV_COLUMNS; empty cells where not measured), ranking.json, rank_sources.png and,
    with CUP evidence, ea_along_episode.csv/png."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "ranking.csv", out / "ranking.json", out / "rank_sources.png"]
    with paths[0].open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(CSV_COLUMNS))
        w.writeheader()
        w.writerows({k: _cell(v) for k, v in row.items()} for row in ranking.table())
    paths[1].write_text(json.dumps(ranking.to_dict(), indent=2, default=_json_default) + "\n")
    plot_ranking(ranking, paths[2])
    if ranking.cup is not None and ranking.cup.ea_rows:
        from cuprl.analysis.expected_advantage import write_ea

        paths += list(write_ea(ranking.cup.ea_rows, out, title=f"{ranking.target}: EA along one episode"))
    return paths


def _json_default(o: Any) -> Any:
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(type(o).__name__)


def plot_ranking(ranking: SourceRanking, path: Path) -> None:
    """Left: each candidate's selection share over the CUP run. Right: each source's return acting alone
    (deterministic and sampled), its success rate written beside it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 3.8), gridspec_kw={"width_ratios": [1.2, 1]})
    names = [r.source for r in ranking.rows]
    colours = {n: f"C{i}" for i, n in enumerate(names)}
    if ranking.cup is not None and ranking.cup.history:
        history = ranking.cup.history
        steps = [h["step"] for h in history]
        for n in [*names, TARGET]:
            left.plot(steps, [h[n] for h in history], label=n, color=colours.get(n, "k"),
                      ls="-" if n != TARGET else "--", lw=1.4)
        left.axvline(ranking.cup.kl_start, color="grey", lw=0.8, ls=":")
        lo, hi = ranking.cup.rows_used
        if hi:  # a row's shares are the means since the row before it
            before = [s for s in steps if s < lo]
            left.axvspan(before[-1] if before else lo, hi, color="grey", alpha=0.15, lw=0)
        if not any(_finite(r.cup_select) and r.cup_select > 0 for r in ranking.rows):
            eas = ", ".join(f"{r.source} {r.cup_ea:+.3f}" for r in ranking.rows if _finite(r.cup_ea))
            left.text(0.03, 0.3, "no source picked yet" + (f"; mean EA along an episode:\n{eas}" if eas else ""),
                      transform=left.transAxes, fontsize=7, va="center")
        left.set_ylim(-0.03, 1.03)
        left.set_xlabel("env step of the CUP run (dotted: KL start; shaded: averaged)")
        left.set_ylabel("share of states guided")
        left.legend(fontsize=7, loc="center right")
    else:
        left.text(0.5, 0.5, "no CUP run (--steps 0)", ha="center", va="center", transform=left.transAxes)
        left.set_xticks([])
        left.set_yticks([])
    left.set_title("CUP's critic: selection over time", fontsize=10)
    y = np.arange(len(names))
    right.barh(y - 0.2, [r.return_alone for r in ranking.rows], 0.4, color=[colours[n] for n in names],
               label="deterministic")
    right.barh(y + 0.2, [r.return_sampled for r in ranking.rows], 0.4, color=[colours[n] for n in names],
               alpha=0.45, label="sampled")
    for i, r in enumerate(ranking.rows):
        if _finite(r.success_alone):
            right.text(max(r.return_alone, 0), i - 0.2, f" success {r.success_alone:.2f}", va="center", fontsize=7)
    if ranking.target_alone is not None:
        right.axvline(ranking.target_alone.mean_return, color="k", ls="--", lw=0.9, label="early target policy")
    right.set_yticks(y, names, fontsize=8)
    right.invert_yaxis()
    right.set_xlabel("mean episode return, acting alone")
    right.set_title("each source acting alone (best first)", fontsize=10)
    right.legend(fontsize=7, loc="lower right")
    fig.suptitle(f"{ranking.target}: which sources help?", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def format_table(ranking: SourceRanking) -> str:
    """The ranked table as plain text (it reads the same in a terminal and in a log)."""
    def num(v: float, fmt: str) -> str:
        return format(v, fmt) if _finite(v) else "-"

    head = ("rank", "source", "success alone", "return alone", "act. dist", "CUP select", "CUP EA", "CUP rank")
    lines = [head]
    for r in ranking.rows:
        lines.append((str(r.rank_alone), r.source,
                      f"{num(r.success_alone, '.2f')} ({num(r.success_sampled, '.2f')})",
                      f"{num(r.return_alone, '.1f')} ({num(r.return_sampled, '.1f')})",
                      num(r.action_distance, ".2f"),
                      num(r.cup_select, ".0%"), num(r.cup_ea, "+.3f"), str(r.rank_cup or "-")))
    if ranking.cup is not None:
        t = ranking.cup.select.get(TARGET, math.nan)
        lines.append(("", TARGET + " (itself)", "", "", "", num(t, ".0%"), "", ""))
    widths = [max(len(row[i]) for row in lines) for i in range(len(head))]
    text = ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip() for row in lines]
    text.insert(1, "  ".join("-" * w for w in widths))
    ta = ranking.target_alone
    footer = [f"alone: deterministic (sampled) actions, {ranking.settings['episodes']} fresh-goal episodes each; "
              "act. dist: RMS distance per action dim from the early target policy's action"]
    if ta is not None:
        footer.append(f"the early target policy on the same episodes: success {ta.success_rate:.2f}, "
                      f"return {ta.mean_return:.1f}")
    if ranking.cup is not None and ranking.cup.rows_used[1]:
        lo, hi = ranking.cup.rows_used
        footer.append(f"CUP select: share of states guided, steps {lo}-{hi} of {ranking.cup.run_dir}; "
                      "CUP EA: mean expected advantage over the target along one episode")
    return "\n".join(text + footer)
