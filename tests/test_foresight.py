"""Foresight vs a slow Python-loop reference; noise-scale map; gradient path."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsrnn_jax import foresight as fs
from fsrnn_jax import models as M


def _setup(cell, B=3, seed=0):
    cfg = M.ModelConfig(model="fsrnn", input_dim=5, joint_dim=2, cell=cell, hidden=8,
                        hier_sizes=(6, 5, 4),
                        foresight=fs.ForesightConfig(n=6, horizon=4))
    k = jax.random.split(jax.random.PRNGKey(seed), 5)
    params = M.init_params(k[0], cfg)
    state = jax.tree_util.tree_map(
        lambda a: jax.random.normal(jax.random.fold_in(k[1], a.size), a.shape) * 0.5,
        M.init_state(cfg, (B,)))
    x = jax.random.uniform(k[2], (B, 5), minval=-0.9, maxval=0.9)
    var = jnp.exp(jax.random.uniform(k[3], (B, 5), minval=-8.0, maxval=0.0))
    return cfg, params, state, x, var, k[4]


def _reference(cfg, params, state, x, var, key):
    """Enumerate batch elements, candidates and foresight steps one by one."""
    fc = cfg.foresight
    z_all = fs.unit_noise(key, state, fc.n, fc.parts)  # the documented draw: [n, B, H] leaves
    B = x.shape[0]
    chosen, refined, cand_stats = [], [], []
    for b in range(B):
        s = float(np.mean(np.asarray(var[b])))
        u = (math.log(s) - math.log(fc.var_lo)) / (math.log(fc.var_hi) - math.log(fc.var_lo))
        std = fc.noise_min + min(max(u, 0.0), 1.0) * (fc.noise_max - fc.noise_min)
        state_b = jax.tree_util.tree_map(lambda a: np.asarray(a[b]), state)
        finals = []
        for k in range(fc.n):
            cand = jax.tree_util.tree_map(lambda a, z: a + std * np.asarray(z[k, b]),
                                          state_b, z_all)
            inp = x[b]
            for _ in range(fc.horizon):
                cand, (mean, v) = M.cell(params, cfg, cand, inp)
                inp = mean
            finals.append(float(np.mean(np.asarray(v))))
        kstar = int(np.argmin(finals))
        chosen.append(kstar)
        cand_stats.append(finals)
        refined.append(jax.tree_util.tree_map(lambda a, z: a + std * np.asarray(z[kstar, b]),
                                              state_b, z_all))
    return np.array(chosen), refined, np.array(cand_stats)


@pytest.mark.parametrize("cell", ["lstm", "hier"])
def test_foresight_matches_python_loop_reference(cell):
    cfg, params, state, x, var, key = _setup(cell)
    cell_fn = lambda p, s, inp: M.cell(p, cfg, s, inp)  # noqa: E731
    refine = jax.jit(lambda p, s, x, v, k: fs.refine(cell_fn, p, s, x, v, k, cfg.foresight))
    got, aux = refine(params, state, x, var, key)
    chosen, refined, stats = _reference(cfg, params, state, x, var, key)
    np.testing.assert_array_equal(np.asarray(aux["chosen"]), chosen)
    np.testing.assert_allclose(np.asarray(aux["cand_var"]), stats, rtol=1e-5)
    for b in range(x.shape[0]):
        jax.tree_util.tree_map(
            lambda g, r: np.testing.assert_allclose(np.asarray(g[b]), r, rtol=1e-6, atol=1e-6),
            got, refined[b])
    # the search must actually matter on random params: not every element picks candidate 0
    assert len(set(stats.argmin(1).tolist())) > 1 or stats.std() > 0


def test_noise_std_map():
    fc = fs.ForesightConfig()
    v = jnp.array([[1e-5] * 3, [fc.var_lo] * 3, [math.sqrt(fc.var_lo * fc.var_hi)] * 3,
                   [fc.var_hi] * 3, [10.0] * 3])
    np.testing.assert_allclose(fs.noise_std(v, fc), [0.05, 0.05, 0.10, 0.15, 0.15], rtol=1e-5)
    fv = fs.ForesightConfig(as_std=False)
    np.testing.assert_allclose(fs.noise_std(v, fv), np.sqrt([0.05, 0.05, 0.10, 0.15, 0.15]),
                               rtol=1e-5)


def test_unperturbed_candidate_and_parts():
    cfg, params, state, x, var, key = _setup("lstm")
    cell_fn = lambda p, s, inp: M.cell(p, cfg, s, inp)  # noqa: E731
    fc = fs.ForesightConfig(n=4, horizon=3, include_unperturbed=True, parts="h")
    z = fs.unit_noise(key, state, fc.n, fc.parts)
    assert float(jnp.abs(z["c"]).max()) == 0.0 and float(jnp.abs(z["h"]).max()) > 0.0
    # with a single candidate that is the unperturbed one, refine is the identity
    out, aux = fs.refine(cell_fn, params, state, x, var, key,
                         fs.ForesightConfig(n=1, include_unperturbed=True))
    jax.tree_util.tree_map(np.testing.assert_array_equal, out, state)
    assert aux["cand_var"].shape == (3, 1)


def test_gradient_flows_through_chosen_candidate():
    cfg, params, state, x, var, key = _setup("lstm", B=2)
    fc = cfg.foresight
    carry = {"rnn": state, "var": var}

    def loss(p):
        _, mean, v, aux = M.model_step(p, cfg, carry, x, key)
        return jnp.sum(mean ** 2 + v), aux["chosen"]

    g, chosen = jax.grad(loss, has_aux=True)(params)
    z = fs.unit_noise(key, state, fc.n, fc.parts)
    std = fs.noise_std(var, fc)
    fixed = jax.tree_util.tree_map(
        lambda s, a: s + std[:, None] * a[chosen, jnp.arange(2)], state, z)

    def loss_fixed(p):
        _, (mean, v) = M.cell(p, cfg, fixed, x)
        return jnp.sum(mean ** 2 + v)

    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7),
                           g, jax.grad(loss_fixed)(params))
