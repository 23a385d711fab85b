"""Learners: SAC, CUP on top of it, the baselines MULTIPOLAR, PTF and HAAR on the same SAC machinery,
and MAMBA's on-policy pieces. The hooks a trainer calls: `cuprl.learners.contract`; the list of
methods: `cuprl.registry`.
"""

from __future__ import annotations

from cuprl.config import TrainConfig
from cuprl.learners.cup import CUPLearner
from cuprl.learners.haar import HAARLearner
from cuprl.learners.multipolar import MultipolarLearner
from cuprl.learners.ptf import PTFLearner
from cuprl.learners.sac import SACLearner
from cuprl.registry import ALGOS, SOURCE_ALGOS, method
from cuprl.sources.base import SourcePolicy, limit_source_means


def build_learner(cfg: TrainConfig, obs_dim: int, act_dim: int, sources: list[SourcePolicy]):
    """The learner of `cfg.algo` (off- or on-policy), from the registry's factory; a source-reusing
    method gets `sources` with `cfg.source_mean_limit` applied."""
    m = method(cfg.algo)
    if m.uses_sources:
        sources = limit_source_means(sources, cfg.source_mean_limit)
    return m.build_learner(cfg, obs_dim, act_dim, sources)


def make_learner(cfg: TrainConfig, obs_dim: int, act_dim: int, sources: list[SourcePolicy]) -> SACLearner:
    """The off-policy (SAC-family) learner `cfg.algo` names; source-reusing ones get `sources` with
    `cfg.source_mean_limit` applied."""
    m = method(cfg.algo)
    if m.on_policy:
        raise ValueError(
            f"{cfg.algo} is on-policy and has no SAC-family learner: train it with cuprl.training.loop.train "
            f"(which runs {m.trainer.replace(':', '.')}); its pieces are in {m.build.split(':')[0]}"
        )
    return build_learner(cfg, obs_dim, act_dim, sources)


__all__ = [
    "ALGOS", "SOURCE_ALGOS", "CUPLearner", "HAARLearner", "MultipolarLearner", "PTFLearner", "SACLearner",
    "build_learner", "make_learner",
]
