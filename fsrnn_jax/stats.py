"""Confidence intervals for success rates, in one place (plain numpy and the standard library).

``mean_ci``: Student-t interval of a mean (e.g. over seeds); ``wilson_interval``: Wilson score
interval of one binomial proportion (successes out of episodes), well-behaved at 0 and n;
``t_quantile``: Student-t quantiles without scipy (not a declared dependency).

Two-level (hierarchical) bootstrap for a grand mean over ``values [D, S, ...]``: D independent
demonstration sets, S training seeds within each set (trailing dims, e.g. epochs, share the
resampling). One bootstrap replicate draws D sets uniformly with replacement, then for each
drawn set S of its seeds uniformly with replacement, and takes the mean of the D * S drawn
values. The interval is the percentile interval of the replicates at ``(1 -+ level) / 2``,
with the inverse-CDF quantile (the smallest replicate value whose cumulative probability
reaches the level; numpy's ``method="inverted_cdf"``), so the Monte-Carlo interval converges
to the exact one of ``exact_hierarchical_bootstrap``. ``mean`` is the plain grand mean of
``values``. Both levels are resampled because sets and seeds are both sources of variation:
resampling seeds alone would treat one set's seeds as the whole population.

Exact distribution: the D set draws are independent, and each gives a seed-resample mean of a
uniformly chosen set, so a replicate is the mean of D i.i.d. draws from the mixture
``(1/D) sum_j P_j``, where ``P_j`` is the distribution of the mean of S seeds drawn with
replacement from set j (all S**S ordered draws, equally likely). ``bootstrap_distribution``
builds ``P_j`` by enumeration and the D-fold sum by convolution (atoms equal within
1e-9 merged).
NaN values are refused (a missing run must be dealt with by the caller, not averaged away).

Primary interval of a study's pooled means and paired effects: ``set_t_interval``, the
Student-t interval over the D per-set means (df = D - 1). The sets are the independent
units (each its own demonstrations, CAE and evaluation episodes); the seeds within a set only
sharpen its mean. The percentile bootstrap over few sets is too narrow where the sets' spread
dominates the seeds' (with D = 4 it covers about 85% at nominal 95% in simulation), while the
t interval over set means is exact for normal set means and close for the study's sizes
(``coverage`` simulates both; the tests hold the t interval to >= 93% at the study's
design). ``paired_difference`` returns the t interval as ``lo``/``hi`` and the bootstrap
beside it as ``boot_lo``/``boot_hi``.
"""
from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from statistics import NormalDist
from typing import Union

import numpy as np

ArrayLike = Union[np.ndarray, Sequence]  # noqa: UP007  (kept: re-exported alias)


def _t_cdf(x: float, df: float) -> float:
    """Student-t CDF via the regularised incomplete beta function (continued fraction)."""
    if x == 0:
        return 0.5
    z = df / (df + x * x)
    ib = _betainc(df / 2.0, 0.5, z)
    return 1.0 - 0.5 * ib if x > 0 else 0.5 * ib


def _betainc(a: float, b: float, x: float) -> float:
    """Regularised incomplete beta I_x(a, b) (Numerical Recipes' betacf)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    lbeta = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
    front = math.exp(lbeta + a * math.log(x) + b * math.log(1.0 - x))
    if x > (a + 1.0) / (a + b + 2.0):
        return 1.0 - _betainc(b, a, 1.0 - x)
    tiny = 1e-300
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 300):
        m2 = 2 * m
        for num in (m * (b - m) * x / ((a + m2 - 1) * (a + m2)),
                    -(a + m) * (a + b + m) * x / ((a + m2) * (a + m2 + 1))):
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + num / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1.0) < 1e-14:
            break
    return front * h / a


def t_quantile(p: float, df: float) -> float:
    """Quantile of Student's t with ``df`` degrees of freedom (bisection on the CDF)."""
    if not 0.0 < p < 1.0:
        raise ValueError("p must be in (0, 1)")
    if p == 0.5:
        return 0.0
    lo, hi = -1.0, 1.0
    while _t_cdf(lo, df) > p:
        lo *= 2.0
    while _t_cdf(hi, df) < p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12:
            break
    return 0.5 * (lo + hi)


def mean_ci(x: ArrayLike, axis: int = 0, level: float = 0.95):
    """Mean and Student-t confidence interval of the mean along ``axis``.

    Returns ``(mean, lo, hi)``; with a single sample along ``axis`` the interval collapses
    to the mean. NaNs are ignored (per-column sample counts).
    """
    x = np.asarray(x, dtype=float)
    n = np.sum(~np.isnan(x), axis=axis)
    mean = np.nanmean(x, axis=axis)
    sd = np.nanstd(x, axis=axis, ddof=1) if np.max(n) > 1 else np.zeros_like(mean)
    q = np.vectorize(lambda m: t_quantile(0.5 + level / 2.0, m - 1) if m > 1 else 0.0)(n)
    half = np.where(n > 1, q * np.nan_to_num(sd) / np.sqrt(np.maximum(n, 1)), 0.0)
    return mean, mean - half, mean + half


def wilson_interval(successes, trials, level: float = 0.95):
    """Wilson score interval for a binomial proportion. Returns ``(p_hat, lo, hi)``."""
    k = np.asarray(successes, dtype=float)
    n = np.asarray(trials, dtype=float)
    z = NormalDist().inv_cdf(0.5 + level / 2.0)
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return p, np.clip(centre - half, 0, 1), np.clip(centre + half, 0, 1)


# ----------------------------------------------------------------------------- hierarchical

_EXACT_MAX_ATOMS = 2_000_000


def _check_two_level(values, name: str = "values") -> np.ndarray:
    v = np.asarray(values, dtype=float)
    if v.ndim < 2 or v.shape[0] < 1 or v.shape[1] < 1:
        raise ValueError(f"{name} must be [sets, seeds, ...] with >= 1 of each, got {v.shape}")
    if np.isnan(v).any():
        raise ValueError(f"{name} contains NaN ({int(np.isnan(v).sum())} entries); "
                         f"the hierarchical bootstrap needs every (set, seed) value")
    return v


def _interval(mean, lo, hi, shape) -> dict:
    conv = (lambda a: float(a)) if np.ndim(mean) == 0 else np.asarray
    return {"mean": conv(mean), "lo": conv(lo), "hi": conv(hi), "n_sets": int(shape[0]),
            "n_seeds": int(shape[1])}


def hierarchical_bootstrap(values, n_boot: int = 10000, seed: int = 0, level: float = 0.95,
                           exact: bool = False) -> dict:
    """Grand mean of ``values [D, S, ...]`` with its two-level bootstrap percentile interval.

    Returns ``{"mean", "lo", "hi", "n_sets", "n_seeds"}``: floats for ``[D, S]`` input,
    arrays of the trailing shape otherwise. ``exact=True`` uses the exact replicate
    distribution (``[D, S]`` only, small D and S) instead of ``n_boot`` Monte-Carlo replicates
    from ``numpy.random.default_rng(seed)``.
    """
    v = _check_two_level(values)
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    if exact:
        return exact_hierarchical_bootstrap(v, level)
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    D, S = v.shape[:2]
    rng = np.random.default_rng(seed)
    sets = rng.integers(0, D, size=(n_boot, D))
    seeds = rng.integers(0, S, size=(n_boot, D, S))
    reps = v[sets[:, :, None], seeds].mean(axis=(1, 2))  # [n_boot, ...]
    q = np.quantile(reps, [(1 - level) / 2, (1 + level) / 2], axis=0, method="inverted_cdf")
    return _interval(v.mean(axis=(0, 1)), q[0], q[1], v.shape)


def bootstrap_distribution(values) -> tuple[np.ndarray, np.ndarray]:
    """Exact distribution of the two-level bootstrap replicate mean of ``values [D, S]``.

    Returns ``(support [K] ascending, prob [K])``. Cost grows as ``S**S`` and with the
    number of distinct sums; refused beyond ~2e6 atoms.
    """
    v = _check_two_level(values)
    if v.ndim != 2:
        raise ValueError(f"the exact bootstrap takes [sets, seeds], got {v.shape}")
    D, S = v.shape
    if S ** S * D > _EXACT_MAX_ATOMS:
        raise ValueError(f"exact bootstrap too large for D={D}, S={S}; use n_boot")
    draws = np.array(list(itertools.product(range(S), repeat=S)))  # [S**S, S]
    mixture = _merge(v[:, draws].mean(-1).reshape(-1), np.full(D * S ** S, 1.0 / (D * S ** S)))
    support, prob = np.zeros(1), np.ones(1)
    for _ in range(D):
        if support.size * mixture[0].size > _EXACT_MAX_ATOMS:
            raise ValueError(f"exact bootstrap too large for D={D}, S={S}; use n_boot")
        support, prob = _merge((support[:, None] + mixture[0][None]).reshape(-1),
                               (prob[:, None] * mixture[1][None]).reshape(-1))
    return support / D, prob


def _merge(x: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Atoms ``x`` with masses ``p`` -> sorted distinct atoms (equal within 1e-9) and masses."""
    order = np.argsort(x, kind="stable")
    x, p = x[order], p[order]
    new = np.concatenate([[True], np.diff(x) > 1e-9 * max(1.0, float(np.abs(x).max()))])
    group = np.cumsum(new) - 1
    return x[new], np.bincount(group, weights=p)


def exact_hierarchical_bootstrap(values, level: float = 0.95) -> dict:
    """``hierarchical_bootstrap`` with the exact replicate distribution (small ``[D, S]``)."""
    v = _check_two_level(values)
    support, prob = bootstrap_distribution(v)
    cdf = np.cumsum(prob)
    # inverse CDF; the 1e-12 slack keeps float round-off in the cumsum from skipping an atom
    lo = support[np.searchsorted(cdf, (1 - level) / 2 - 1e-12)]
    hi = support[min(np.searchsorted(cdf, (1 + level) / 2 - 1e-12), len(support) - 1)]
    return _interval(v.mean(), lo, hi, v.shape)


def set_t_interval(values, level: float = 0.95) -> dict:
    """Grand mean of ``values [D, S]`` with the Student-t interval over the D set means
    (df = D - 1). Returns ``{"mean", "lo", "hi", "n_sets", "n_seeds"}``; with one set there
    is no interval (``lo``, ``hi`` None): its seeds are not independent replications."""
    v = _check_two_level(values)
    if v.ndim != 2:
        raise ValueError(f"the set-level t interval takes [sets, seeds], got {v.shape}")
    if v.shape[0] < 2:
        return {"mean": float(v.mean()), "lo": None, "hi": None, "n_sets": 1,
                "n_seeds": int(v.shape[1])}
    mean, lo, hi = mean_ci(v.mean(1), level=level)
    return _interval(float(v.mean()), float(lo), float(hi), v.shape)


def pooled_interval(values, n_boot: int = 10000, seed: int = 0, level: float = 0.95) -> dict:
    """The primary interval (``set_t_interval``) of ``values [D, S]`` with the two-level
    bootstrap's beside it (``boot_lo``, ``boot_hi``)."""
    out = set_t_interval(values, level)
    b = hierarchical_bootstrap(values, n_boot=n_boot, seed=seed, level=level)
    return {**out, "boot_lo": b["lo"], "boot_hi": b["hi"]}


def paired_difference(a, b, n_boot: int = 10000, seed: int = 0, level: float = 0.95,
                      exact: bool = False) -> dict:
    """The paired difference ``a - b`` (both ``[D, S]``, paired by (set, seed)): grand mean,
    primary t interval over the set means (``lo``, ``hi``) and the two-level bootstrap
    interval (``boot_lo``, ``boot_hi``; ``exact`` as in ``hierarchical_bootstrap``)."""
    a = _check_two_level(a, "a")
    b = _check_two_level(b, "b")
    if a.shape != b.shape:
        raise ValueError(f"paired difference needs equal shapes, got {a.shape} and {b.shape}")
    d = a - b
    boot = hierarchical_bootstrap(d, n_boot=n_boot, seed=seed, level=level, exact=exact)
    return {**set_t_interval(d, level), "boot_lo": boot["lo"], "boot_hi": boot["hi"]}


def coverage(n_sets: int, n_seeds: int, set_sd: float, seed_sd: float, n_sims: int = 2000,
             seed: int = 0, level: float = 0.95, n_boot: int = 0) -> dict:
    """Simulated coverage of the intervals for a design of ``n_sets`` x ``n_seeds`` members:
    member value = set effect ``N(0, set_sd^2)`` + member noise ``N(0, seed_sd^2)`` (true mean
    0). Returns ``{"t": share of t intervals over set means that contain 0, "bootstrap":
    the same for the two-level bootstrap with ``n_boot`` replicates (None if 0), "sims"}``."""
    rng = np.random.default_rng(seed)
    v = (rng.normal(0, set_sd, (n_sims, n_sets, 1))
         + rng.normal(0, seed_sd, (n_sims, n_sets, n_seeds)))
    m = v.mean(2)                                                   # [sims, D]
    q = t_quantile(0.5 + level / 2.0, n_sets - 1)
    half = q * m.std(1, ddof=1) / math.sqrt(n_sets)
    t_cov = float(np.mean(np.abs(m.mean(1)) <= half))
    boot = None
    if n_boot:
        hits = [(lambda r: r["lo"] <= 0 <= r["hi"])(hierarchical_bootstrap(
            x, n_boot=n_boot, seed=i, level=level)) for i, x in enumerate(v)]
        boot = float(np.mean(hits))
    return {"t": t_cov, "bootstrap": boot, "sims": int(n_sims)}
