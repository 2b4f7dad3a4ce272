"""Gaussian NLL vs a hand formula and finite differences; srnn learns a known variance."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import enable_x64

from fsrnn_jax import losses
from fsrnn_jax.train import TrainConfig, fit, predict


def test_gaussian_nll_matches_formula_and_gradient():
    rng = np.random.default_rng(0)
    y, mu = rng.normal(size=(2, 5, 3)), rng.normal(size=(2, 5, 3))
    v = rng.uniform(1e-3, 2.0, size=(2, 5, 3))
    ref = np.mean([0.5 * math.log(2 * math.pi * vi) + (yi - mi) ** 2 / (2 * vi)
                   for yi, mi, vi in zip(y.ravel(), mu.ravel(), v.ravel(), strict=True)])
    with enable_x64():
        y64, mu64, v64 = (jnp.asarray(a, jnp.float64) for a in (y, mu, v))
        got = losses.gaussian_nll(y64, mu64, v64)
        assert got.dtype == jnp.float64
        np.testing.assert_allclose(float(got), ref, rtol=1e-12)

        g_mu, g_v = jax.grad(losses.gaussian_nll, argnums=(1, 2))(y64, mu64, v64)
        n = y.size
        np.testing.assert_allclose(g_mu, (mu - y) / v / n, rtol=1e-10)
        np.testing.assert_allclose(g_v, (0.5 / v - (y - mu) ** 2 / (2 * v ** 2)) / n, rtol=1e-10)

        # central finite differences on a few elements of v and mu
        eps = 1e-6
        for idx in [(0, 0, 0), (1, 4, 2), (0, 2, 1)]:
            for arr, g in ((v64, g_v), (mu64, g_mu)):
                d = jnp.zeros_like(arr).at[idx].set(eps)
                def f(a, arr=arr):
                    args = (a, v64) if arr is mu64 else (mu64, a)
                    return losses.gaussian_nll(y64, *args)
                fd = (f(arr + d) - f(arr - d)) / (2 * eps)
                np.testing.assert_allclose(float(fd), float(g[idx]), rtol=1e-6, atol=1e-12)


def test_beta_nll_weights_each_element_by_its_variance():
    """beta-NLL: loss = mean(stop_gradient(v)^beta * nll). The mean's gradient is
    v^beta (mu - y) / v / n (beta = 1: the MSE's (mu - y) / n, whatever v); the variance's
    gradient still vanishes at v = (y - mu)^2, so the optimum is the plain NLL's."""
    rng = np.random.default_rng(3)
    y, mu = rng.normal(size=(4, 3)), rng.normal(size=(4, 3))
    v = rng.uniform(1e-2, 2.0, size=(4, 3))
    n = y.size
    with enable_x64():
        y64, mu64, v64 = (jnp.asarray(a, jnp.float64) for a in (y, mu, v))
        for beta in (0.0, 0.5, 1.0):
            g_mu, g_v = jax.grad(losses.gaussian_nll, argnums=(1, 2))(y64, mu64, v64, beta)
            np.testing.assert_allclose(g_mu, v ** beta * (mu - y) / v / n, rtol=1e-10)
            at_opt = jax.grad(losses.gaussian_nll, argnums=2)(y64, mu64, (y64 - mu64) ** 2,
                                                             beta)
            np.testing.assert_allclose(at_opt, 0.0, atol=1e-10)
        np.testing.assert_allclose(jax.grad(losses.gaussian_nll, argnums=1)(y64, mu64, v64, 1.0),
                                   (mu - y) / n, rtol=1e-10)
        # the value is the NLL weighted by v^beta
        w = float(losses.gaussian_nll(y64, mu64, v64, 0.5))
        ref = np.mean(np.sqrt(v) * (0.5 * np.log(2 * np.pi * v) + (y - mu) ** 2 / (2 * v)))
        assert w == pytest.approx(ref, rel=1e-12)


def test_srnn_learns_time_varying_variance():
    """Dim 0 is a clean clock ramp; dim 1 = sine + noise whose std peaks mid-sequence.
    The srnn's predicted std on dim 1 must track the true std over time."""
    rng = np.random.default_rng(1)
    N, T = 64, 30
    t = np.arange(T)
    sigma = 0.03 + 0.2 * np.exp(-(((t - T / 2) / (T / 8)) ** 2))
    x = np.zeros((N, T, 2), np.float32)
    x[..., 0] = -0.8 + 1.6 * t / (T - 1)
    x[..., 1] = 0.4 * np.sin(2 * np.pi * t / T) + sigma * rng.normal(size=(N, T))
    res = fit(jnp.asarray(x), model="srnn", epochs=400, seed=0, hidden=24,
              tcfg=TrainConfig(lr=1e-2, teacher_forcing=1.0, input_noise_std=0.0))
    _, var, _ = predict(res.params, res.cfg, jnp.asarray(x), mode="open")
    pred_std = np.sqrt(np.mean(np.asarray(var)[:, :, 1], axis=0))  # index t predicts t+1
    true_std = sigma[1:]
    pred_std = pred_std[:-1]
    corr = np.corrcoef(pred_std, true_std)[0, 1]
    rel = np.abs(pred_std - true_std) / true_std
    assert corr > 0.9, corr
    assert np.median(rel) < 0.25, np.median(rel)
