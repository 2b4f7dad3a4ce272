"""Tests for the two-level bootstrap in fsrnn_jax.stats.

References: a distribution worked out by hand (listed below), and a brute-force enumeration of
every resample with plain loops (independent of the mixture-convolution shortcut the code uses).
"""
import itertools
from fractions import Fraction

import numpy as np
import pytest

from fsrnn_jax import stats

# Hand case: D = 2 sets, S = 2 seeds, set A = [0, 1], set B = [2, 2]. Grand mean 5/4.
# One replicate: draw 2 sets with replacement (4 ways), then 2 seeds with replacement within
# each drawn set (4 ways each): 4 * 4 * 4 = 64 equally likely resamples.
# Seed-resample mean of A: 0 (1/4), 1/2 (1/2), 1 (1/4); of B: 2 (1). A drawn slot is A or B
# with 1/2 each, so one slot's mean is 0 (1/8), 1/2 (1/4), 1 (1/8), 2 (1/2); the replicate is
# the average of two independent slots. Sums of two slots, in 64ths:
#   0: 1 (0+0);  1/2: 4 (0+1/2 in either order: 2 * 1/8 * 1/4 = 4/64);
#   1: 2 (0+1) + 4 (1/2+1/2) = 6;  3/2: 4 (1/2+1);  2: 8 (0+2) + 1 (1+1) = 9;
#   5/2: 16 (1/2+2);  3: 8 (1+2);  4: 16 (2+2);  total 64.
# Replicate means (sum / 2) and probabilities:
HAND_VALUES = [[0.0, 1.0], [2.0, 2.0]]
HAND_SUPPORT = [0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0]
HAND_PROB_64 = [1, 4, 6, 4, 9, 16, 8, 16]
# CDF in 64ths: 1, 5, 11, 15, 24, 40, 48, 64. 2.5% = 1.6/64 -> first atom with CDF >= it is
# 0.25; 97.5% = 62.4/64 -> 2.0. So the exact 95% interval is [0.25, 2.0].
HAND_LO, HAND_HI = 0.25, 2.0


def _brute_force(values):
    """Every (set draw, seed draw) resample with plain loops; {mean: probability} as Fractions."""
    D, S = len(values), len(values[0])
    out = {}
    for sets in itertools.product(range(D), repeat=D):
        for seeds in itertools.product(itertools.product(range(S), repeat=S), repeat=D):
            tot = sum(Fraction(str(values[j][i]))
                      for j, idx in zip(sets, seeds, strict=True) for i in idx)
            m = tot / (D * S)
            out[m] = out.get(m, 0) + Fraction(1, D ** D * S ** (S * D))
    return out


def test_exact_matches_hand_computed_case():
    support, prob = stats.bootstrap_distribution(HAND_VALUES)
    np.testing.assert_allclose(support, HAND_SUPPORT, atol=1e-12)
    np.testing.assert_allclose(prob * 64, HAND_PROB_64, atol=1e-9)
    r = stats.exact_hierarchical_bootstrap(HAND_VALUES)
    assert r == {"mean": 1.25, "lo": HAND_LO, "hi": HAND_HI, "n_sets": 2, "n_seeds": 2}
    assert stats.hierarchical_bootstrap(HAND_VALUES, exact=True) == r
    # at 50% the quantiles are 25% (16/64, first CDF >= it: 24/64 at 1.0) and 75% (48/64: 1.5)
    r50 = stats.exact_hierarchical_bootstrap(HAND_VALUES, level=0.5)
    assert (r50["lo"], r50["hi"]) == (1.0, 1.5)


@pytest.mark.parametrize("values", [[[0.0, 1.0, 1.0], [0.5, 0.0, 1.0]],
                                    [[0.2, 0.4], [1.0, 0.0], [0.3, 0.9]]])
def test_exact_matches_brute_force(values):
    ref = _brute_force(values)
    support, prob = stats.bootstrap_distribution(values)
    keys = sorted(ref)
    np.testing.assert_allclose(support, [float(k) for k in keys], atol=1e-12)
    np.testing.assert_allclose(prob, [float(ref[k]) for k in keys], atol=1e-12)


def test_monte_carlo_converges_to_exact():
    r = stats.hierarchical_bootstrap(HAND_VALUES, n_boot=200_000, seed=3)
    assert (r["lo"], r["hi"], r["mean"]) == (HAND_LO, HAND_HI, 1.25)
    # other levels read other quantiles of the same replicates; from the CDF above, in 64ths
    # (1, 5, 11, 15, 24, 40, 48, 64): 10% = 6.4 -> 0.5, 90% = 57.6 -> 2.0; 35% = 22.4 -> 1.0,
    # 65% = 41.6 -> 1.5; 5% = 3.2 -> 0.25
    for level, lo, hi in ((0.8, 0.5, 2.0), (0.3, 1.0, 1.5), (0.9, 0.25, 2.0)):
        r = stats.hierarchical_bootstrap(HAND_VALUES, n_boot=200_000, seed=4, level=level)
        assert (r["lo"], r["hi"]) == (lo, hi), level
        assert stats.exact_hierarchical_bootstrap(HAND_VALUES, level) == r


def test_monte_carlo_interval_close_to_exact_on_a_larger_case():
    rng = np.random.default_rng(0)
    values = rng.uniform(0, 1, size=(3, 3))
    ex = stats.exact_hierarchical_bootstrap(values)
    mc = stats.hierarchical_bootstrap(values, n_boot=100_000, seed=1)
    assert abs(mc["lo"] - ex["lo"]) < 0.01 and abs(mc["hi"] - ex["hi"]) < 0.01
    assert mc["mean"] == pytest.approx(values.mean())


def test_trailing_dims_and_constant_values():
    v = np.stack([np.full((4, 5), 0.3), np.full((4, 5), 0.7)], -1)  # [D, S, 2]
    r = stats.hierarchical_bootstrap(v, n_boot=500)
    np.testing.assert_allclose(r["mean"], [0.3, 0.7])
    np.testing.assert_allclose(r["lo"], [0.3, 0.7])
    np.testing.assert_allclose(r["hi"], [0.3, 0.7])
    assert (r["n_sets"], r["n_seeds"]) == (4, 5)


def test_seed_level_variation_only_within_sets():
    # identical sets: resampling sets changes nothing; all spread comes from the seeds
    v = np.tile([0.0, 1.0], (3, 1))
    support, prob = stats.bootstrap_distribution(v)
    assert support.min() == 0.0 and support.max() == 1.0
    # the replicate is 0 only if all 3 * 2 drawn seeds are the 0 seed: (1/2)^6
    assert prob[0] == pytest.approx(0.5 ** 6)


def test_paired_difference():
    # differences [[0, 1], [2, 2]]: set means 0.5 and 2, grand mean 1.25; their sd
    # 1.5 / sqrt(2), t(0.975, df 1) = 12.7062, half width 12.7062 * (1.5 / sqrt(2)) / sqrt(2)
    # = 12.7062 * 0.75 = 9.52966. The bootstrap beside it is the hand-computed exact one.
    a = [[0.5, 1.5], [2.5, 2.5]]
    b = [[0.5, 0.5], [0.5, 0.5]]
    r = stats.paired_difference(a, b, exact=True)
    assert (r["mean"], r["boot_lo"], r["boot_hi"]) == (1.25, HAND_LO, HAND_HI)
    assert r["lo"] == pytest.approx(1.25 - 9.52966, abs=1e-4)
    assert r["hi"] == pytest.approx(1.25 + 9.52966, abs=1e-4)
    assert (r["n_sets"], r["n_seeds"]) == (2, 2)
    one = stats.set_t_interval([[0.2, 0.4]])
    assert one["mean"] == pytest.approx(0.3) and one["lo"] is one["hi"] is None
    with pytest.raises(ValueError, match="equal shapes"):
        stats.paired_difference(a, [[0.0, 0.0, 0.0]] * 2)


def test_the_primary_interval_covers_at_the_study_design():
    """The study's design, 8 demonstration sets x 3 seeds, with a set-level spread like the
    measured one (per-set means of the paired effects moved by sd 0.03-0.05 over 4 sets x 5
    seeds; members within a set by sd 0.06-0.12): the t interval over set means covers >= 93%
    at nominal 95%. Over 4 sets whose spread dominates the seeds', the two-level bootstrap
    covers well under that (about 85%), the t interval does not."""
    for set_sd, seed_sd in ((0.03, 0.1), (0.05, 0.06), (0.0, 0.12)):
        r = stats.coverage(8, 3, set_sd, seed_sd, n_sims=4000, seed=1)
        assert r["t"] >= 0.93, (set_sd, seed_sd, r)
    few = stats.coverage(4, 5, 0.05, 0.02, n_sims=400, seed=2, n_boot=400)
    assert few["bootstrap"] < 0.9 and few["t"] >= 0.92, few


def test_refusals():
    with pytest.raises(ValueError, match="NaN"):
        stats.hierarchical_bootstrap([[0.1, np.nan], [0.2, 0.3]])
    with pytest.raises(ValueError, match="NaN"):
        stats.paired_difference([[0.1, 0.2]], [[np.nan, 0.2]])
    with pytest.raises(ValueError, match="sets, seeds"):
        stats.hierarchical_bootstrap([0.1, 0.2])
    with pytest.raises(ValueError, match="level"):
        stats.hierarchical_bootstrap([[0.1]], level=1.5)
    with pytest.raises(ValueError, match="too large"):
        stats.bootstrap_distribution(np.zeros((4, 8)))
