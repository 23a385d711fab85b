"""`train(cfg)`: the library's entry point for one run, with whichever trainer `cuprl.registry` names for
cfg.algo: the group trainer's group of one for the off-policy methods (SAC, CUP, MULTIPOLAR, PTF, HAAR:
cuprl.training.group, cuprl.training.run), MAMBA's on-policy trainer (cuprl.training.onpolicy). Several seeds
in one process: `cuprl.training.group.train_group`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from cuprl.config import TrainConfig
from cuprl.registry import method
from cuprl.sources.base import SourcePolicy
from cuprl.training.rundir import (  # noqa: F401  (the run-directory rules, importable from here as before)
    RESUMABLE_CHANGES,
    check_resume_steps,
    config_differences,
    default_run_dir,
    hold_run_dir,
    prepare_run_dir,
    resume_record,
)
from cuprl.training.skeleton import (  # noqa: F401
    ENV_TAG,
    RunSkeleton,
    apply_resumable_changes,
    check_state_finite,
    eval_row,
    log_row,
    validate_config,
)


def train(
    cfg: TrainConfig,
    sources: list[SourcePolicy] | None = None,
    on_progress: Callable[[int, dict[str, float]], None] | None = None,
    on_start: Callable[[RunSkeleton], None] | None = None,
) -> dict[str, Any]:
    """Library entry point: train (or resume) one run with the trainer cuprl.registry names for
    cfg.algo, and return its final evaluation. The run directory is locked for the whole run (another
    process training it is refused, naming its pid). `on_start(trainer)` is called once every start-up
    check has passed, just before training (`cuprl train` prints its warnings there)."""
    validate_config(cfg, sources_given=bool(sources))  # before the run directory is made
    with hold_run_dir(Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg)):
        trainer = method(cfg.algo).trainer_class()(cfg, sources)
        if on_start is not None:
            on_start(trainer)
        return trainer.run(on_progress)
