"""cuprl.experiments.stats against scipy (percentile bootstrap, trimmed mean) and rliable (IQM, PoI)."""

import numpy as np
import pytest

from cuprl.experiments import stats


@pytest.mark.parametrize("n, dist", [(8, "normal"), (30, "exponential")])
def test_percentile_bootstrap_matches_scipy(n, dist):
    scipy_stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(n)
    x = rng.normal(0.4, 0.2, n) if dist == "normal" else rng.exponential(1.0, n)
    lo, hi = stats.percentile_bootstrap_ci(x, n_resamples=20_000, rng=1)
    ref = scipy_stats.bootstrap((x,), np.mean, method="percentile", n_resamples=20_000, random_state=2,
                                confidence_level=0.95).confidence_interval
    width = ref.high - ref.low
    # Two Monte Carlo estimates of the same quantiles: they agree to a few percent of the width.
    assert abs(lo - ref.low) < 0.05 * width and abs(hi - ref.high) < 0.05 * width
    assert lo < x.mean() < hi


def test_bootstrap_band_per_step_matches_one_dimensional_ci():
    rng = np.random.default_rng(0)
    vals = rng.random((6, 5))
    mean, lo, hi = stats.bootstrap_mean_band(vals, n_resamples=20_000, rng=3)
    np.testing.assert_allclose(mean, vals.mean(0))
    for j in range(vals.shape[1]):
        l1, h1 = stats.percentile_bootstrap_ci(vals[:, j], n_resamples=20_000, rng=4)
        assert abs(lo[j] - l1) < 0.03 and abs(hi[j] - h1) < 0.03
    # one seed: no band; NaN steps (a seed that has not logged them) are ignored
    m1, l1, h1 = stats.bootstrap_mean_band(vals[:1])
    np.testing.assert_array_equal(m1, l1)
    vals[0, -1] = np.nan
    m2, _, _ = stats.bootstrap_mean_band(vals)
    assert m2[-1] == pytest.approx(np.nanmean(vals[:, -1]))


def test_constant_sample_has_zero_width_ci():
    assert stats.percentile_bootstrap_ci([0.5] * 5) == (0.5, 0.5)
    assert stats.stratified_bootstrap_ci([np.ones((3, 2))], "iqm")[1:] == (1.0, 1.0)


def test_iqm_is_scipy_trim_mean_and_poi_counts_ties_half():
    scipy_stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(1)
    s = rng.random((7, 3))
    assert stats.iqm(s) == pytest.approx(scipy_stats.trim_mean(s, 0.25, axis=None))
    x = np.array([[1.0], [0.0]])
    y = np.array([[0.0], [0.0]])
    # pairs (1,0) (1,0) win, (0,0) (0,0) tie -> (2 + 0.5 * 2) / 4
    assert stats.probability_of_improvement(x, y) == pytest.approx(0.75)
    assert stats.probability_of_improvement(s, s) == pytest.approx(0.5)


@pytest.mark.filterwarnings("ignore::FutureWarning")  # arch's notice about rliable's RandomState
def test_stratified_bootstrap_matches_rliable():
    pytest.importorskip("scipy")
    try:
        from rliable import library as rly
        from rliable import metrics
    except Exception as e:  # not installed, or broken by its dependencies (rliable 1.2 with pandas 3)
        pytest.skip(f"rliable not importable: {type(e).__name__}")
    rng = np.random.default_rng(2)
    x, y = rng.random((6, 4)), 0.8 * rng.random((5, 4))
    ours = stats.stratified_bootstrap_ci([x], "iqm", reps=2_000, rng=0)
    point, ci = rly.get_interval_estimates({"x": x}, lambda a: np.array([metrics.aggregate_iqm(a)]), reps=2_000,
                                           random_state=np.random.RandomState(0))
    assert ours[0] == pytest.approx(point["x"][0])
    assert abs(ours[1] - ci["x"][0][0]) < 0.03 and abs(ours[2] - ci["x"][1][0]) < 0.03
    x, y = x[:, :2], y[:, :2]  # rliable's PoI is a scipy call per task and resample: keep it small
    ours = stats.stratified_bootstrap_ci([x, y], "poi", reps=2_000, rng=0)
    point, ci = rly.get_interval_estimates({"xy": [x, y]},
                                           lambda a, b: np.array([metrics.probability_of_improvement(a, b)]),
                                           reps=2_000, random_state=np.random.RandomState(0))
    assert ours[0] == pytest.approx(point["xy"][0])
    assert abs(ours[1] - ci["xy"][0][0]) < 0.04 and abs(ours[2] - ci["xy"][1][0]) < 0.04


def test_report_aggregate_is_one_seeded_path():
    from cuprl.experiments.report_stats import aggregate

    rng = np.random.default_rng(5)
    scores = {"cup": {"a": rng.random(5), "b": rng.random(5)}, "sac": {"a": rng.random(4), "b": rng.random(4)}}
    first, again = aggregate(scores, "cup", reps=500), aggregate(scores, "cup", reps=500)
    assert first == again and first["backend"] == "numpy"  # the same numbers on every call
    cup = np.stack([scores["cup"]["a"], scores["cup"]["b"]], axis=1)
    assert first["iqm"]["cup"]["iqm"] == pytest.approx(stats.iqm(cup))
    assert first["poi"]["sac"]["lo"] <= first["poi"]["sac"]["poi"] <= first["poi"]["sac"]["hi"]
