"""Learners: SAC, CUP on top of it, and the baselines MULTIPOLAR, PTF and HAAR on the same SAC machinery.

`make_learner` picks one from a TrainConfig.
"""

from __future__ import annotations

from cuprl.config import TrainConfig
from cuprl.learners.cup import CUPLearner
from cuprl.learners.haar import HAARLearner
from cuprl.learners.multipolar import MultipolarLearner
from cuprl.learners.ptf import PTFLearner
from cuprl.learners.sac import SACLearner
from cuprl.sources.base import SourcePolicy, limit_source_means

ALGOS = ("sac", "cup", "multipolar", "ptf", "haar", "mamba")
SOURCE_ALGOS = ("cup", "multipolar", "ptf", "haar", "mamba")
"""algorithms that reuse source policies (they need --sources)"""


def make_learner(cfg: TrainConfig, obs_dim: int, act_dim: int, sources: list[SourcePolicy]) -> SACLearner:
    """The learner `cfg.algo` names; source-reusing ones get `sources` with `cfg.source_mean_limit` applied."""
    if cfg.algo == "mamba":
        raise ValueError(
            "mamba is on-policy and has no SAC-family learner: train it with cuprl.training.loop.train "
            "(which runs cuprl.training.onpolicy.OnPolicyTrainer); its pieces are in cuprl.learners.mamba"
        )
    if cfg.algo == "sac":
        return SACLearner(obs_dim, act_dim, cfg.sac, cfg.device)
    sources = limit_source_means(sources, cfg.source_mean_limit)
    if cfg.algo == "cup":
        return CUPLearner(obs_dim, act_dim, cfg.sac, cfg.cup, sources, cfg.device)
    if cfg.algo == "multipolar":
        return MultipolarLearner(
            obs_dim, act_dim, cfg.sac, cfg.multipolar, sources, cfg.device, source_specs=cfg.source_specs()
        )
    if cfg.algo == "ptf":
        return PTFLearner(obs_dim, act_dim, cfg.sac, cfg.ptf, sources, cfg.device, seed=cfg.seed)
    if cfg.algo == "haar":
        return HAARLearner(obs_dim, act_dim, cfg.sac, cfg.haar, sources, cfg.device, seed=cfg.seed)
    raise ValueError(f"unknown algo {cfg.algo!r}; choose one of {', '.join(ALGOS)}")


__all__ = [
    "ALGOS", "SOURCE_ALGOS", "CUPLearner", "HAARLearner", "MultipolarLearner", "PTFLearner", "SACLearner",
    "make_learner",
]
