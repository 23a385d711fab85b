"""The verdict's statistics: the exact permutation test by hand, Welch and Holm against independent
computations, the rule's false-positive rate under the null, and the sentences it prints."""

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from cuprl.experiments import stats
from cuprl.experiments.verdict import ALPHA, Comparison, adjust_across_targets, compare, interval_text

REPO = Path(__file__).resolve().parents[1]


def brute_force_p(x, y):
    """Two-sided permutation p by listing every relabelling of the pooled values (independent of
    stats.permutation_test's vectorised split matrix)."""
    pooled = list(x) + list(y)
    obs = abs(np.mean(x) - np.mean(y))
    hits = total = 0
    for idx in itertools.combinations(range(len(pooled)), len(x)):
        a = [pooled[i] for i in idx]
        b = [pooled[i] for i in range(len(pooled)) if i not in idx]
        hits += abs(np.mean(a) - np.mean(b)) >= obs - 1e-12
        total += 1
    return hits / total


def test_exact_p_of_hand_made_cases():
    # complete separation at 3 vs 3: only the observed split and its mirror are as extreme: 2 / C(6,3)
    r = stats.permutation_test([0.3, 0.4, 0.5], [0.0, 0.1, 0.2])
    assert r["exact"] and r["splits"] == 20 and r["p"] == pytest.approx(0.10) and r["min_p"] == pytest.approx(0.10)
    assert r["p_greater"] == pytest.approx(0.05) and r["p_less"] == pytest.approx(1.0)
    # 4 vs 4: 2 / 70; 6 vs 6: 2 / 924
    assert stats.permutation_test([1, 2, 3, 4], [5, 6, 7, 8])["p"] == pytest.approx(2 / 70)
    assert stats.permutation_test(range(6), range(6, 12))["p"] == pytest.approx(2 / 924)
    # one overlap at 3 vs 3: |diff| of the observed split is reached by 4 of the 20 splits
    assert stats.permutation_test([0.1, 0.4, 0.5], [0.0, 0.2, 0.3])["p"] == pytest.approx(
        brute_force_p([0.1, 0.4, 0.5], [0.0, 0.2, 0.3]))
    rng = np.random.default_rng(3)
    for n, m in [(3, 4), (5, 2), (6, 6)]:
        x, y = rng.random(n).round(1), rng.random(m).round(1)  # rounding makes ties
        assert stats.permutation_test(x, y)["p"] == pytest.approx(brute_force_p(x, y))


def test_tie_rule_counts_ties_as_extreme():
    # 0 vs 0 everywhere: no evidence at all
    assert stats.permutation_test([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])["p"] == 1.0
    # one success among six runs: wherever it lands |diff| = 1/3, so every split is as extreme
    assert stats.permutation_test([0.0, 0.0, 1.0], [0.0, 0.0, 0.0])["p"] == 1.0
    # float noise must not split a tie: 0.1 + 0.2 and 0.3 are the same value for the test
    assert stats.permutation_test([0.1 + 0.2, 0.0, 0.0], [0.3, 0.0, 0.0])["p"] == 1.0


def test_monte_carlo_beyond_the_exact_limit_states_its_draws():
    x, y = np.arange(10.0), np.arange(10.0) + 3
    assert math.comb(20, 10) > stats.EXACT_SPLITS_MAX
    r = stats.permutation_test(x, y, draws=20_000, rng=0)
    assert not r["exact"] and r["splits"] == 20_000
    # the Monte Carlo p is never 0 and agrees with a large-draw estimate within its error
    big = stats.permutation_test(x, y, draws=200_000, rng=1)["p"]
    assert 0 < r["p"] and abs(r["p"] - big) < 4 * math.sqrt(big * (1 - big) / 20_000) + 1e-4


def test_welch_matches_scipy_and_t_quantiles():
    scipy_stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(0)
    for n, m in [(3, 3), (4, 6), (6, 6), (10, 3)]:
        x, y = rng.normal(0.3, 0.2, n), rng.normal(0.1, 0.05, m)
        w = stats.welch_interval(x, y)
        ref = scipy_stats.ttest_ind(x, y, equal_var=False)
        assert w["p"] == pytest.approx(ref.pvalue, rel=1e-9) and w["df"] == pytest.approx(ref.df, rel=1e-9)
        lo, hi = ref.confidence_interval(0.95)
        assert w["ci"] == pytest.approx((lo, hi), rel=1e-9)
    for df in (1.0, 2.5, 7.0, 30.0):
        assert stats.student_t_ppf(0.975, df) == pytest.approx(scipy_stats.t.ppf(0.975, df), rel=1e-10)
    # zero variance in both arms: a point, not an interval
    assert stats.welch_interval([1.0, 1.0], [0.0, 0.0])["ci"] == (1.0, 1.0)


def test_holm_by_hand():
    # sorted 0.01, 0.03, 0.04, 0.5 -> x4, x3, x2, x1 = 0.04, 0.09, 0.08 -> monotone 0.09, 0.5
    assert stats.holm([0.01, 0.04, 0.03, 0.5]) == pytest.approx([0.04, 0.09, 0.09, 0.5])
    assert stats.holm([0.2]) == [0.2] and stats.holm([0.6, 0.6]) == [1.0, 1.0]


def test_rule_by_hand():
    # 3 vs 3 complete separation: the bootstrap interval excludes 0, but p = 0.10: no claim, and it says why
    sep3 = compare("t", "CUP", "SAC", [0.3, 0.4, 0.5], [0.0, 0.0, 0.1], 100)
    assert sep3.diff_ci[0] > 0 and sep3.p == pytest.approx(0.1)
    assert sep3.verdict == "indistinguishable"
    assert "can give no two-sided p below 0.10" in sep3.sentence()
    assert "9 of 9 pairs of runs favour CUP" in sep3.sentence()
    # 4 vs 4 complete separation: p = 2/70 <= 0.05 and the interval excludes 0
    sep4 = compare("t", "CUP", "SAC", [0.3, 0.4, 0.5, 0.6], [0.0, 0.0, 0.1, 0.2], 100)
    assert sep4.verdict == "ahead" and sep4.p == pytest.approx(2 / 70) and "ahead of SAC" in sep4.sentence()
    assert compare("t", "CUP", "SAC", [0.0, 0.0, 0.0, 0.1], [0.2, 0.3, 0.4, 0.5], 100).verdict == "behind"
    mixed = compare("t", "CUP", "SAC", [0.0, 0.5, 0.1, 0.3], [0.1, 0.4, 0.0, 0.2], 100)
    assert mixed.verdict == "indistinguishable" and mixed.diff_ci[0] < 0 < mixed.diff_ci[1]
    # fewer than 3 seeds in an arm: no verdict, even at a large difference
    few = compare("t", "CUP", "SAC", [0.9, 1.0], [0.0, 0.1, 0.0], 100)
    assert few.verdict == "no verdict" and few.sentence().startswith("No verdict for CUP against SAC")
    # one seed per arm: the bootstrap "interval" is a point and is not printed as a 95% CI
    one = compare("t", "CUP", "SAC", [0.11], [0.10], 100)
    assert one.diff_ci[0] == one.diff_ci[1] and "95% CI +0.01, +0.01" not in one.sentence()
    assert "no bootstrap 95% CI" in one.sentence()
    assert interval_text(0.5, 0.5) == "no 95% CI: every resample gives +0.50"
    # ties count 1/2 in P(ref > other)
    assert compare("t", "CUP", "SAC", [0.0, 0.0], [0.0, 0.0], 100).poi == 0.5
    # summary.json round trip (the demo reads the report's comparison back and relabels it)
    back = Comparison.from_dict(json.loads(json.dumps(sep4.to_dict())), ref="cup")
    assert back.verdict == "ahead" and back.sentence().startswith("cup is ahead of SAC")


def test_holm_across_targets_can_withdraw_a_claim():
    # two targets at p = 2/70 each: Holm doubles the smaller one to 0.057 > 0.05, so neither is claimed
    a = compare("hammer", "cup", "sac", [0.3, 0.4, 0.5, 0.6], [0.0, 0.0, 0.1, 0.2], 100)
    b = compare("push-wall", "cup", "sac", [0.3, 0.4, 0.5, 0.6], [0.0, 0.0, 0.1, 0.2], 100)
    assert a.verdict == b.verdict == "ahead"
    adjusted = adjust_across_targets([a, b])
    assert [c.p_holm for c in adjusted] == pytest.approx([4 / 70, 4 / 70])
    assert [c.verdict for c in adjusted] == ["indistinguishable", "indistinguishable"]
    assert "Holm-adjusted over 2 targets" in adjusted[0].sentence()
    # a different pair of methods is its own family
    c = compare("hammer", "cup", "ptf", [0.3, 0.4, 0.5, 0.6], [0.0, 0.0, 0.1, 0.2], 100)
    assert adjust_across_targets([a, c])[1].p_holm is None


@pytest.mark.parametrize("n", [3, 4, 6])
def test_null_false_positive_rate_is_at_most_nominal(n):
    """Both arms drawn from one distribution: the rule may say ahead or behind at most 5% of the time (plus
    three Monte Carlo standard errors). The bootstrap-only rule this replaced said so 19.7% of the time at
    3 vs 3 and 10.6% at 6 vs 6, so this test fails on it."""
    rng = np.random.default_rng(100 + n)
    sims = 600
    claims = 0
    for i in range(sims):
        x, y = rng.beta(0.5, 2.0, n), rng.beta(0.5, 2.0, n)
        claims += compare("t", "a", "b", x, y, 100, reps=1_000, seed=i).verdict in ("ahead", "behind")
    rate = claims / sims
    assert rate <= ALPHA + 3 * math.sqrt(ALPHA * (1 - ALPHA) / sims), rate


def test_the_demo_sentence_on_the_committed_demo_runs():
    """The demo's sentence on a fixture: the per-seed AUCs of the committed demo (benchmarks/results/
    demo_hammer, seeds 0-2, Intel Xeon), where the old rule printed "ahead" at p = 0.20."""
    demo = json.loads((REPO / "benchmarks/results/demo_hammer/demo.json").read_text())["comparison"]
    c = compare("hammer-v3", "CUP", "SAC", demo["ref_auc"], demo["other_auc"], demo["up_to"])
    assert c.p == pytest.approx(0.2)
    s = c.sentence()
    assert c.verdict == "indistinguishable" and s.startswith("CUP and SAC cannot be told apart on hammer-v3 (p = 0.200")
    assert "pool a second group of seeds" in s and "Welch 95% CI" in s and "bootstrap 95% CI" in s


def test_the_demo_prints_the_whole_sentence_intervals_included(tmp_path):
    """The console line is the sentence as written, brackets included: rich's markup would read
    "[bootstrap 95% CI ...]" as a style tag and drop it (it did, on the console only)."""
    import io

    from rich.console import Console

    from cuprl.experiments.demo import DemoConfig, print_verdict

    cmp = compare("hammer-v3", "CUP", "SAC", [0.09, 0.05, 0.15], [0.03, 0.0, 0.0], 37500)
    buf = io.StringIO()
    print_verdict(Console(file=buf, soft_wrap=True, width=400), cmp, DemoConfig(), tmp_path)
    out = buf.getvalue()
    assert cmp.sentence() in out and "[bootstrap 95% CI" in out and "--seed-start 3" in out
