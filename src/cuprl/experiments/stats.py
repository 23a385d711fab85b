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

import functools
import itertools
import math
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


# ----- tests of a difference between two arms (the verdict's evidence) ---------------------------------
EXACT_SPLITS_MAX = 20_000
"""Permutation tests enumerate every split when there are at most this many (8 vs 8 seeds: 12,870), else draw."""
PERMUTATION_DRAWS = 100_000


def _n_splits(n: int, m: int) -> int:
    return math.comb(n + m, n)


@functools.lru_cache(maxsize=32)
def _all_splits(n: int, m: int) -> Array:
    """(splits, n + m) boolean rows: which pooled runs go to the first arm, for every split (cached: the
    null simulation and a report's tasks ask for the same sizes again and again)."""
    members = np.zeros((_n_splits(n, m), n + m), dtype=bool)
    for i, idx in enumerate(itertools.combinations(range(n + m), n)):
        members[i, list(idx)] = True
    members.setflags(write=False)
    return members


def permutation_test(
    x: Sequence[float] | Array,
    y: Sequence[float] | Array,
    draws: int = PERMUTATION_DRAWS,
    rng: np.random.Generator | int | None = None,
) -> dict:
    """Two-sample permutation test of mean(x) - mean(y): every way of splitting the pooled runs into
    groups of len(x) and len(y) is equally likely under the null that the arms do not differ.

    Exact (every split enumerated) when there are at most EXACT_SPLITS_MAX splits, so any comparison up to
    8 vs 8 seeds; beyond that `draws` random splits, with p = (1 + count) / (1 + draws) (a Monte Carlo p
    that is never 0). Tie rule: a split counts as at least as extreme when its |difference| is >= the
    observed one up to 1e-12 relative, so tied values (0 vs 0 success) are never read as evidence.
    Returns {"p": two-sided, "p_greater": one-sided for mean(x) > mean(y), "p_less", "exact", "splits"
    (enumerated or drawn), "min_p": the smallest two-sided p these arm sizes can give (distinct values)}.
    """
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    n, m = x.size, y.size
    if n == 0 or m == 0:
        raise ValueError("permutation_test needs at least one value per arm")
    pooled = np.concatenate([x, y])
    total = _n_splits(n, m)
    exact = total <= EXACT_SPLITS_MAX
    if exact:
        members = _all_splits(n, m)
    else:
        g = _rng(rng)
        order = np.argsort(g.random((draws, n + m)), axis=1)
        members = np.zeros((draws, n + m), dtype=bool)
        np.put_along_axis(members, order[:, :n], True, axis=1)
    sx = (members * pooled).sum(axis=1)
    diffs = sx / n - (pooled.sum() - sx) / m
    obs = x.mean() - y.mean()
    tol = 1e-12 * max(1.0, float(np.abs(pooled).max()))
    counts = {"p": int((np.abs(diffs) >= abs(obs) - tol).sum()), "p_greater": int((diffs >= obs - tol).sum()),
              "p_less": int((diffs <= obs + tol).sum())}
    if exact:
        ps = {k: c / total for k, c in counts.items()}
    else:
        # the observed split is one of the equally likely splits; counting it keeps the p valid
        ps = {k: (1 + c) / (1 + draws) for k, c in counts.items()}
    return {**{k: float(v) for k, v in ps.items()}, "exact": exact, "splits": total if exact else draws,
            "min_p": min(1.0, 2.0 / total)}


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the regularized incomplete beta function (modified Lentz)."""
    tiny, eps = 1e-300, 3e-16
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for k in range(1, 400):
        k2 = 2 * k
        aa = k * (b - k) * x / ((qam + k2) * (a + k2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        h *= d * c
        aa = -(a + k) * (qab + k) * x / ((a + k2) * (qap + k2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < eps:
            break
    return h


def _betainc(a: float, b: float, x: float) -> float:
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1.0) / (a + b + 2.0):
        return front * _betacf(a, b, x) / a
    return 1.0 - front * _betacf(b, a, 1.0 - x) / b


def student_t_cdf(t: float, df: float) -> float:
    """P(T <= t) for Student's t with `df` (possibly fractional) degrees of freedom."""
    tail = 0.5 * _betainc(df / 2.0, 0.5, df / (df + t * t))
    return 1.0 - tail if t > 0 else tail


def student_t_ppf(q: float, df: float) -> float:
    """The q-quantile of Student's t (bisection on the CDF; 1e-12 absolute)."""
    if not 0.0 < q < 1.0:
        raise ValueError(f"quantile level must be in (0, 1), got {q}")
    lo, hi = -1.0, 1.0
    while student_t_cdf(lo, df) > q:
        lo *= 2.0
    while student_t_cdf(hi, df) < q:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if student_t_cdf(mid, df) < q:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12:
            break
    return 0.5 * (lo + hi)


def welch_interval(x: Sequence[float] | Array, y: Sequence[float] | Array, confidence: float = 0.95) -> dict:
    """Welch's t interval for mean(x) - mean(y) (unequal variances, Welch-Satterthwaite degrees of freedom)
    and its two-sided p. A second opinion beside the bootstrap: at 3 seeds per arm the percentile bootstrap
    is too narrow (it cannot see beyond the few values drawn), Welch's interval is wider and honest about it.
    Needs >= 2 runs per arm; zero variance in both arms gives a point interval and p = 0 or 1."""
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    if x.size < 2 or y.size < 2:
        raise ValueError("Welch's interval needs at least 2 runs per arm")
    diff = float(x.mean() - y.mean())
    vx, vy = x.var(ddof=1) / x.size, y.var(ddof=1) / y.size
    se = math.sqrt(vx + vy)
    if se == 0.0:
        return {"diff": diff, "ci": (diff, diff), "p": 0.0 if diff != 0 else 1.0, "df": math.nan}
    df = (vx + vy) ** 2 / (vx**2 / (x.size - 1) + vy**2 / (y.size - 1))
    half = student_t_ppf(0.5 + confidence / 2.0, df) * se
    p = 2.0 * (1.0 - student_t_cdf(abs(diff) / se, df))
    return {"diff": diff, "ci": (diff - half, diff + half), "p": float(min(1.0, p)), "df": float(df)}


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm's step-down adjustment of a family of p-values (controls the family-wise error rate): the
    i-th smallest p is multiplied by (k - i), then made monotone, capped at 1. NaN entries are left out."""
    p = np.asarray(pvalues, dtype=float)
    out = np.full(p.shape, np.nan)
    ok = np.flatnonzero(~np.isnan(p))
    k = ok.size
    running = 0.0
    for rank, i in enumerate(ok[np.argsort(p[ok], kind="stable")]):
        running = max(running, min(1.0, (k - rank) * p[i]))
        out[i] = running
    return out.tolist()
