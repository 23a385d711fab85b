"""Learners: every off-policy method as a stacked learner (cuprl.learners.grouped: R seeds along a leading run
axis; SAC and CUP there, MULTIPOLAR, PTF and HAAR on the same machinery in their own modules), and MAMBA's
on-policy pieces. The hooks a trainer calls: `cuprl.learners.contract`; the list of methods: `cuprl.registry`.
"""

from __future__ import annotations

from typing import Any

from cuprl.config import TrainConfig
from cuprl.learners.grouped import build_group
from cuprl.registry import ALGOS, SOURCE_ALGOS, method
from cuprl.sources.base import SourcePolicy, limit_source_means


def build_learner(cfg: TrainConfig, obs_dim: int, act_dim: int, sources: list[SourcePolicy]) -> Any:
    """The learner of `cfg.algo` for the one seed `cfg.seed`, off- or on-policy: an off-policy method's stacked
    learner as a group of one run (`make_learner`), MAMBA's on-policy learner; a source-reusing method gets
    `sources` with `cfg.source_mean_limit` applied."""
    m = method(cfg.algo)
    if m.grouped:
        return make_learner(cfg, obs_dim, act_dim, sources)
    if m.uses_sources:
        sources = limit_source_means(sources, cfg.source_mean_limit)
    return m.build_learner(cfg, obs_dim, act_dim, sources)


def make_learner(cfg: TrainConfig, obs_dim: int, act_dim: int, sources: list[SourcePolicy]) -> Any:
    """The off-policy learner of `cfg.algo` for the one seed `cfg.seed`, the documented one-run name of the
    stacked learner's R = 1 case: `cuprl.learners.grouped.build_group(algo, [cfg.seed], ...)`, whose batches are
    (1, B, ...) and whose `update` returns (1,) tensors, exactly what `cuprl train --seed N` trains (the group
    of one). Source-reusing methods get `sources` with `cfg.source_mean_limit` applied, as the group trainer
    gives them (cuprl.training.group.GroupTrainer.view)."""
    m = method(cfg.algo)
    if not m.grouped:
        raise ValueError(
            f"{cfg.algo} is on-policy and has no SAC-family learner: train it with cuprl.training.loop.train "
            f"(which runs {m.trainer.replace(':', '.')}); its pieces are in {m.build.split(':')[0]}"
        )
    if m.uses_sources:
        sources = limit_source_means(sources, cfg.source_mean_limit)
    return build_group(cfg.algo, [cfg.seed], cfg, obs_dim, act_dim, sources)


__all__ = ["ALGOS", "SOURCE_ALGOS", "build_learner", "make_learner"]
