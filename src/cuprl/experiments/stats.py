"""Small, dependency-free (numpy) statistics for reports: bootstrap CIs, IQM, probability of improvement.

Why our own: the curve bands (95% percentile bootstrap of the mean across seeds, as in the paper's
figures) are needed at every evaluation step and must not pull in scipy; the aggregate metrics
follow Agarwal et al. 2021 ("Deep RL at the edge of the statistical precipice", the `rliable`
library). They are the one statistics path of `cuprl report` and the demo's verdict: always
installed, and seeded (rliable's resampling draws from numpy's unseeded global generator, so its
intervals change from one call to the next). tests/test_stats.py checks them against
scipy.stats.bootstrap and rliable.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence

import numpy as np

Array = np.ndarray


def _rng(rng: np.random.Generator | int | None) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def percentile_bootstrap_ci(
    x: Sequence[float] | Array,
    statistic: Callable[..., Array] = np.mean,
    n_resamples: int = 10_000,
    confidence: float = 0.95,
    rng: np.random.Generator | int | None = None,
) -> tuple[float, float]:
    """Percentile-bootstrap confidence interval of `statistic` (called with axis=-1) of a 1-D sample.

    The same estimator as scipy.stats.bootstrap(method="percentile"): resample with replacement,
    take the (1-c)/2 and (1+c)/2 quantiles of the resampled statistics. One observation (or a
    constant sample) gives a zero-width interval.
    """
    x = np.asarray(x, dtype=float).ravel()
    x = x[~np.isnan(x)]
    if x.size == 0:
        return float("nan"), float("nan")
    idx = _rng(rng).integers(0, x.size, (n_resamples, x.size))
    stats = statistic(x[idx], axis=-1)
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.percentile(stats, [100 * alpha, 100 * (1 - alpha)])
    return float(lo), float(hi)


def bootstrap_mean_band(
    values: Array,
    n_resamples: int = 5_000,
    confidence: float = 0.95,
    rng: np.random.Generator | int | None = None,
) -> tuple[Array, Array, Array]:
    """Mean over seeds and its 95% percentile-bootstrap band, for `values[seed, step]` curves.

    Seeds are resampled jointly across steps (a resample is a set of whole runs), so the band is
    what the paper's "95% bootstrapped confidence intervals" across seeds show. NaNs (a step a
    seed did not log) are ignored per step.
    """
    v = np.asarray(values, dtype=float)
    if v.ndim == 1:
        v = v[None]
    mean = np.nanmean(v, axis=0)
    if v.shape[0] < 2:
        return mean, mean.copy(), mean.copy()
    idx = _rng(rng).integers(0, v.shape[0], (n_resamples, v.shape[0]))
    with warnings.catch_warnings():  # a step no resampled seed logged is NaN, not a warning
        warnings.simplefilter("ignore", RuntimeWarning)
        stats = np.nanmean(v[idx], axis=1)  # (resamples, steps)
        alpha = (1.0 - confidence) / 2.0
        lo, hi = np.nanpercentile(stats, [100 * alpha, 100 * (1 - alpha)], axis=0)
    return mean, lo, hi


def iqm(scores: Array, axis: int | tuple[int, ...] | None = None) -> Array | float:
    """Interquartile mean: the mean of the middle 50% (scipy.stats.trim_mean(x, 0.25)); rliable's IQM.

    With axis=None all runs and tasks are pooled, as rliable's aggregate_iqm does.
    """
    x = np.asarray(scores, dtype=float)
    if axis is None:
        x = x.reshape(-1)
        axis = 0
    if isinstance(axis, tuple):
        keep = [d for d in range(x.ndim) if d not in axis]
        x = np.transpose(x, keep + list(axis)).reshape(*[x.shape[d] for d in keep], -1)
        axis = -1
    x = np.sort(np.moveaxis(x, axis, -1), axis=-1)
    n = x.shape[-1]
    cut = int(0.25 * n)
    return x[..., cut: n - cut].mean(axis=-1)


def probability_of_improvement(x: Array, y: Array) -> float:
    """P(X > Y) averaged over tasks, ties counted 1/2 (the Mann-Whitney U / (n m) of rliable).

    x, y: score matrices (runs x tasks) of two methods on the same tasks; run counts may differ.
    """
    return float(_poi_batched(np.asarray(x, float)[None], np.asarray(y, float)[None])[0])


def _poi_batched(x: Array, y: Array) -> Array:
    """x: (B, n, T), y: (B, m, T) -> (B,) probability of improvement for each bootstrap replicate."""
    gt = (x[:, :, None, :] > y[:, None, :, :]).mean(axis=(1, 2))
    eq = (x[:, :, None, :] == y[:, None, :, :]).mean(axis=(1, 2))
    return (gt + 0.5 * eq).mean(axis=-1)


def _iqm_batched(x: Array) -> Array:
    return iqm(x, axis=(1, 2))  # type: ignore[return-value]


def stratified_resample(scores: Array, reps: int, rng: np.random.Generator) -> Array:
    """(reps, runs, tasks): runs resampled with replacement independently within each task."""
    s = np.asarray(scores, dtype=float)
    n, t = s.shape
    idx = rng.integers(0, n, (reps, n, t))
    return s[idx, np.arange(t)[None, None, :]]


def stratified_bootstrap_ci(
    scores: Sequence[Array],
    statistic: str | Callable[..., Array] = "iqm",
    reps: int = 2_000,
    confidence: float = 0.95,
    rng: np.random.Generator | int | None = None,
) -> tuple[float, float, float]:
    """Point estimate and percentile CI of an aggregate metric under the stratified bootstrap.

    `scores` holds one (runs x tasks) matrix per method the statistic needs (one for "iqm", two,
    X then Y, for "poi"); each is resampled within tasks independently, as rliable's
    StratifiedBootstrap does. A callable statistic gets batched arrays (B, runs, tasks) per input
    and returns (B,).
    """
    fn = {"iqm": _iqm_batched, "poi": _poi_batched}.get(statistic) if isinstance(statistic, str) else statistic
    if fn is None:
        raise ValueError(f"unknown statistic {statistic!r}; use 'iqm', 'poi' or a callable")
    mats = [np.asarray(s, dtype=float) for s in scores]
    point = float(fn(*[m[None] for m in mats])[0])
    g = _rng(rng)
    reps_stats = fn(*[stratified_resample(m, reps, g) for m in mats])
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.percentile(reps_stats, [100 * alpha, 100 * (1 - alpha)])
    return point, float(lo), float(hi)
