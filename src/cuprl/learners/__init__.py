"""Learners: SAC and CUP as stacked learners (cuprl.learners.grouped: R seeds along a leading run axis),
the baselines MULTIPOLAR, PTF and HAAR on the same SAC machinery, and MAMBA's on-policy pieces. The hooks a
trainer calls: `cuprl.learners.contract`; the list of methods: `cuprl.registry`.
"""

from __future__ import annotations

from typing import Any

from cuprl.config import TrainConfig
from cuprl.learners.grouped import build_group
from cuprl.learners.haar import HAARLearner
from cuprl.learners.multipolar import MultipolarLearner
from cuprl.learners.ptf import PTFLearner
from cuprl.registry import ALGOS, SOURCE_ALGOS, method
from cuprl.sources.base import SourcePolicy, limit_source_means


def build_learner(cfg: TrainConfig, obs_dim: int, act_dim: int, sources: list[SourcePolicy]) -> Any:
    """The one-run learner of `cfg.algo` (off- or on-policy), from the registry's factory; a source-reusing
    method gets `sources` with `cfg.source_mean_limit` applied."""
    m = method(cfg.algo)
    if m.uses_sources:
        sources = limit_source_means(sources, cfg.source_mean_limit)
    return m.build_learner(cfg, obs_dim, act_dim, sources)


def make_learner(cfg: TrainConfig, obs_dim: int, act_dim: int, sources: list[SourcePolicy]) -> Any:
    """The off-policy learner of `cfg.algo` for the one seed `cfg.seed`; source-reusing methods get `sources`
    with `cfg.source_mean_limit` applied.

    A method with a stacked learner (`cuprl.registry.method(algo).grouped`: SAC, CUP, ...) gets it as a
    group of one run, `cuprl.learners.grouped.build_group(algo, [cfg.seed], ...)`: its batches are
    (1, B, ...) and `update` returns (1,) tensors, exactly what `cuprl train --seed N` trains (the group
    of one). A method without one still gets its one-run learner (batches (B, ...)) until it has one."""
    m = method(cfg.algo)
    if m.on_policy:
        raise ValueError(
            f"{cfg.algo} is on-policy and has no SAC-family learner: train it with cuprl.training.loop.train "
            f"(which runs {m.trainer.replace(':', '.')}); its pieces are in {m.build.split(':')[0]}"
        )
    if not m.grouped:
        return build_learner(cfg, obs_dim, act_dim, sources)
    if m.uses_sources:  # as the group trainer limits them (cuprl.training.group.GroupTrainer.view)
        sources = limit_source_means(sources, cfg.source_mean_limit)
    return build_group(cfg.algo, [cfg.seed], cfg, obs_dim, act_dim, sources)


__all__ = [
    "ALGOS", "SOURCE_ALGOS", "HAARLearner", "MultipolarLearner", "PTFLearner", "build_learner", "make_learner",
]
