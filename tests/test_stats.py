"""The bootstrap by hand: coverage of a known mean, pairing, seeds as a second resampled axis."""
import numpy as np

from jsoft import stats


def test_weighted_mean_by_hand():
    v = np.array([[1.0, 3.0], [3.0, 5.0]])
    assert stats.weighted_mean(v) == 3.0
    assert stats.weighted_mean(v, [3.0, 1.0]) == (1 * 3 + 3 * 1 + 3 * 3 + 5 * 1) / 8.0


def test_interval_covers_the_known_mean_about_95_percent_of_the_time():
    rng = np.random.default_rng(1)
    hits = 0
    trials = 300
    for t in range(trials):
        x = rng.normal(2.0, 1.0, size=30)
        _, (lo, hi) = stats.bootstrap_ci(x, rounds=1000, seed=t)
        hits += lo <= 2.0 <= hi
    assert 0.88 <= hits / trials <= 0.99, hits / trials
    # The interval's width is about 2 x 1.96 standard errors.
    _, (lo, hi) = stats.bootstrap_ci(rng.normal(0.0, 1.0, size=400), rounds=4000)
    assert abs((hi - lo) - 2 * 1.96 / 20.0) < 0.04


def test_paired_difference_finds_a_small_consistent_gain_unpaired_intervals_miss():
    rng = np.random.default_rng(0)
    level = rng.normal(5.0, 2.0, size=12)  # sequences differ a lot in difficulty
    a = level - 0.1 + rng.normal(0, 0.02, 12)  # a is 0.1 better on every sequence
    b = level
    _, (alo, ahi) = stats.bootstrap_ci(a)
    _, (blo, bhi) = stats.bootstrap_ci(b)
    assert alo < bhi and blo < ahi  # the separate intervals overlap
    d, (lo, hi) = stats.bootstrap_ci(stats.paired(a, b))
    assert hi < 0 and abs(d + 0.1) < 0.03  # the paired one excludes zero
    # A single-seed baseline broadcasts over the other model's seeds.
    three = np.stack([a, a + 0.01, a - 0.01])
    assert stats.paired(three, b[None]).shape == (3, 12)


def test_seeds_are_resampled_too():
    seq = np.zeros(10)
    v = np.stack([seq, seq + 1.0, seq + 2.0])  # seeds disagree, sequences agree
    m, (lo, hi) = stats.bootstrap_ci(v)
    assert m == 1.0 and lo < 0.7 and hi > 1.3
    m, (lo, hi) = stats.bootstrap_ci(v[:1])
    assert lo == hi == 0.0
