"""What CUP's critic thinks: reading a CUP run (selection shares over its last part, each source's mean
expected advantage), and the short CUP run's settings, checks and training."""

from __future__ import annotations

import csv
import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cuprl.analysis.rank_sources.settings import (
    DEFAULT_EPISODES,
    DEFAULT_STEPS,
    LAST_FRACTION,
    MAX_EPISODES,
    MAX_STEPS,
    SHORT_RUN_BUFFER,
)
from cuprl.errors import CuprlError
from cuprl.learners.cup import TARGET  # the CUP candidate that is the target policy itself
from cuprl.sources.base import SourcePolicy

if TYPE_CHECKING:
    from cuprl.config import TrainConfig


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
