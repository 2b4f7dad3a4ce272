"""Foresight vs a slow Python-loop reference; the noise-scale map (fixed and running); dims;
gradient path."""
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tolerances

from fsrnn_jax import foresight, models

# door-world layout: 4 arm joints, the gripper (dim 4), then image features
D, J = 9, 5


# a running map's state unlike the fixed map's bounds (log 1e-3, log 0.1)
FMAP = {"log_lo": jnp.float32(-6.0), "log_hi": jnp.float32(-1.5), "batches": jnp.float32(3.0)}


def _setup(cell, B=3, seed=0, fcfg=None):
    cfg = models.ModelConfig(model="fsrnn", input_dim=D, joint_dim=J, cell=cell, hidden=8,
                             hier_sizes=(6, 5, 4),
                             foresight=fcfg or foresight.ForesightConfig(n=6, horizon=4))
    k = jax.random.split(jax.random.PRNGKey(seed), 5)
    params = {**models.init_params(k[0], cfg), "fmap": FMAP}
    state = jax.tree_util.tree_map(
        lambda a: jax.random.normal(jax.random.fold_in(k[1], a.size), a.shape) * 0.5,
        models.init_state(cfg, (B,)))
    x = jax.random.uniform(k[2], (B, D), minval=-0.9, maxval=0.9)
    var = jnp.exp(jax.random.uniform(k[3], (B, D), minval=-8.0, maxval=0.0))
    return cfg, params, state, x, var, k[4]


def _stat(v, fc):
    """The statistic by hand on one numpy variance vector [D]."""
    v = np.asarray(v, np.float64)
    if fc.dims is not None:
        v = v[fc.dims[0]:fc.dims[1]]
    return float(v.max() if fc.statistic == "max" else v.mean())


def _perturb(state_b, noise, k, b, std):
    """Candidate ``k`` of batch element ``b``: ``H_t + std * eps_k`` leaf by leaf."""
    return jax.tree_util.tree_map(lambda a, z: a + std * np.asarray(z[k, b]), state_b, noise)


def _f_by_hand(v, fc, fmap):
    """The noise std of one variance vector [D] by the documented formula."""
    lo, hi = ((math.log(fc.var_lo), math.log(fc.var_hi)) if fc.f_map == "fixed" else
              (float(fmap["log_lo"]), float(fmap["log_hi"])))
    u = (math.log(_stat(v, fc)) - lo) / (hi - lo)
    f = fc.noise_min + min(max(u, 0.0), 1.0) * (fc.noise_max - fc.noise_min)
    return f if fc.as_std else math.sqrt(f)


def _reference(cfg, params, state, x, var, key):
    """Enumerate batch elements, candidates and foresight steps one by one."""
    fc = cfg.foresight
    z_all = foresight.unit_noise(key, state, fc.n, fc.parts)  # the documented draw
    out = {"std": [], "mean": [], "var": [], "stat": [], "chosen": [], "refined": []}
    for b in range(x.shape[0]):
        std = _f_by_hand(var[b], fc, params["fmap"])
        state_b = jax.tree_util.tree_map(lambda a, b=b: np.asarray(a[b]), state)
        means, variances, finals = [], [], []
        for k in range(fc.n):
            cand = _perturb(state_b, z_all, k, b, std)
            inp, m_k, v_k = x[b], [], []
            for _ in range(fc.horizon):
                cand, (mean, v) = models.cell(params, cfg, cand, inp)
                inp = mean
                m_k.append(np.asarray(mean))
                v_k.append(np.asarray(v))
            means.append(m_k)
            variances.append(v_k)
            finals.append(_stat(v_k[-1], fc))
        kstar = int(np.argmin(finals))
        out["std"].append(std)
        out["mean"].append(means)
        out["var"].append(variances)
        out["stat"].append(finals)
        out["chosen"].append(kstar)
        out["refined"].append(_perturb(state_b, z_all, kstar, b, std))
    # reference arrays [B, n, T, D] / [B, n] -> the documented layout [n, T, B, D] / [n, B]
    return {"std": np.array(out["std"]),
            "mean": np.array(out["mean"]).transpose(1, 2, 0, 3),
            "var": np.array(out["var"]).transpose(1, 2, 0, 3),
            "stat": np.array(out["stat"]).T, "chosen": np.array(out["chosen"]),
            "refined": out["refined"]}


def _cell_fn(cfg):
    return lambda p, s, inp: models.cell(p, cfg, s, inp)


@pytest.mark.parametrize("cell", ["lstm", "hier"])
def test_search_matches_python_loop_reference(cell):
    cfg, params, state, x, var, key = _setup(cell)
    search = jax.jit(lambda p, s, x, v, k: foresight.search(_cell_fn(cfg), p, s, x, v, k,
                                                            cfg.foresight, p["fmap"]))
    with tolerances.full_float32():  # both sides full float32 on a GPU too
        got = search(params, state, x, var, key)
        ref = _reference(cfg, params, state, x, var, key)
    fc, B = cfg.foresight, x.shape[0]
    np.testing.assert_allclose(got["noise_std"], ref["std"], rtol=1e-5)
    assert got["mean"].shape == got["var"].shape == (fc.n, fc.horizon, B, D)
    np.testing.assert_allclose(got["mean"], ref["mean"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got["var"], ref["var"], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(got["stat"], ref["stat"], rtol=1e-5)
    np.testing.assert_array_equal(got["chosen"], ref["chosen"])
    assert got["chosen"].dtype == jnp.int32
    jax.tree_util.tree_map(lambda c, s, z: np.testing.assert_allclose(
        c, s + np.asarray(got["noise_std"])[:, None] * z, rtol=1e-6, atol=1e-6),
        got["candidates"], state, got["noise"])
    # the search must actually matter on random params: the candidates' statistics differ
    assert float(np.ptp(ref["stat"], axis=0).min()) > 0


@pytest.mark.parametrize("cell", ["lstm", "hier"])
def test_refine_is_search_plus_choice(cell):
    cfg, params, state, x, var, key = _setup(cell)
    refine = jax.jit(lambda p, s, x, v, k: foresight.refine(_cell_fn(cfg), p, s, x, v, k,
                                                            cfg.foresight, p["fmap"]))
    got, aux = refine(params, state, x, var, key)
    ref = _reference(cfg, params, state, x, var, key)
    np.testing.assert_array_equal(aux["chosen"], ref["chosen"])
    np.testing.assert_allclose(aux["cand_var"], ref["stat"].T, rtol=1e-5)
    np.testing.assert_allclose(aux["noise_std"], ref["std"], rtol=1e-5)
    for b in range(x.shape[0]):
        jax.tree_util.tree_map(
            lambda g, r, b=b: np.testing.assert_allclose(g[b], r, rtol=1e-6, atol=1e-6),
            got, ref["refined"][b])


@pytest.mark.parametrize("dims", [(0, 4), (J, D), (4, 5)])
@pytest.mark.parametrize("statistic", ["mean", "max"])
def test_dims_restrict_the_statistic(dims, statistic):
    fc = foresight.ForesightConfig(n=5, horizon=2, dims=dims, statistic=statistic)
    cfg, params, state, x, var, key = _setup("lstm", fcfg=fc)
    v = np.asarray(var)
    np.testing.assert_allclose(foresight.variance_statistic(var, fc),
                               [_stat(v[b], fc) for b in range(v.shape[0])],
                               **tolerances.tol(rtol=1e-6))
    with tolerances.full_float32():  # both sides full float32 on a GPU too
        got = foresight.search(_cell_fn(cfg), params, state, x, var, key, fc, FMAP)
        ref = _reference(cfg, params, state, x, var, key)
    np.testing.assert_allclose(got["stat"], ref["stat"], rtol=1e-5)
    np.testing.assert_array_equal(got["chosen"], ref["chosen"])
    # the restriction matters: the statistic over all dims differs
    assert not np.allclose(got["stat"], foresight.variance_statistic(
        got["var"][:, -1], dataclasses.replace(fc, dims=None)))


def test_dims_errors():
    with pytest.raises(ValueError, match="dims"):
        foresight.ForesightConfig(dims=(4, 4))
    with pytest.raises(ValueError, match="exceed"):
        foresight.variance_statistic(jnp.ones((2, D)), foresight.ForesightConfig(dims=(5, D + 1)))


@pytest.mark.parametrize("as_std", [False, True])
def test_noise_std_map(as_std):
    fc = foresight.ForesightConfig(f_map="fixed", as_std=as_std)
    v = jnp.array([[1e-5] * 3, [fc.var_lo] * 3, [math.sqrt(fc.var_lo * fc.var_hi)] * 3,
                   [fc.var_hi] * 3, [10.0] * 3])
    f = [0.05, 0.05, 0.10, 0.15, 0.15]
    np.testing.assert_allclose(foresight.noise_scale(v, fc), f, rtol=1e-5)
    np.testing.assert_allclose(foresight.noise_std(v, fc), f if as_std else np.sqrt(f),
                               rtol=1e-5)
    np.testing.assert_allclose(foresight.scale_of_std(foresight.noise_std(v, fc), fc), f,
                               rtol=1e-5)
    # the running map reads its bounds from the model's map state, not from var_lo/var_hi
    run = dataclasses.replace(fc, f_map="running")
    v = jnp.exp(jnp.array([[-7.0] * 3, [-6.0] * 3, [-3.75] * 3, [-1.5] * 3, [0.0] * 3]))
    np.testing.assert_allclose(foresight.noise_scale(v, run, FMAP), f, rtol=1e-5)
    with pytest.raises(ValueError, match="map state"):
        foresight.noise_scale(v, run)
    assert foresight.ForesightConfig().as_std is False      # the paper's N(0, f): f variance


def test_running_map_follows_the_training_batches():
    """The first batch sets the bounds to its 5th/95th percentiles of log s (linear
    interpolation, as numpy's); each later batch moves them by map_momentum; padding
    entries (valid False) are not counted."""
    fc = foresight.ForesightConfig(map_momentum=0.25)
    m0 = foresight.init_map(fc)
    assert (float(m0["log_lo"]), float(m0["log_hi"])) == pytest.approx(
        (math.log(fc.var_lo), math.log(fc.var_hi)))
    s1 = np.exp(np.linspace(-8.0, -2.0, 101)).reshape(1, 101)        # log s = -8 .. -2
    lo, hi = foresight.batch_bounds(jnp.asarray(s1), fc)
    assert (float(lo), float(hi)) == pytest.approx((-7.7, -2.3), abs=1e-5)
    np.testing.assert_allclose([lo, hi], np.percentile(np.log(s1), [5, 95]), rtol=1e-6)
    m1 = foresight.update_map(m0, lo, hi, fc)
    assert (float(m1["log_lo"]), float(m1["log_hi"]), float(m1["batches"])) == pytest.approx(
        (-7.7, -2.3, 1.0), abs=1e-5)
    padded = np.concatenate([s1, np.full((1, 101), 1e3)])            # a padding row
    valid = np.array([[True] * 101, [False] * 101])
    lo2, hi2 = foresight.batch_bounds(jnp.asarray(padded), fc, jnp.asarray(valid))
    assert (float(lo2), float(hi2)) == pytest.approx((-7.7, -2.3), abs=1e-5)
    m2 = foresight.update_map(m1, jnp.float32(-5.7), jnp.float32(-0.3), fc)
    assert (float(m2["log_lo"]), float(m2["log_hi"])) == pytest.approx(
        (0.75 * -7.7 + 0.25 * -5.7, 0.75 * -2.3 + 0.25 * -0.3), abs=1e-5)
    # f over the batch that set the bounds spans the range: 5% at noise_min, 5% at noise_max
    f = np.asarray(foresight.noise_scale(jnp.asarray(s1)[..., None], fc, m1))
    assert np.mean(f <= fc.noise_min + 1e-6) == pytest.approx(0.05, abs=0.011)
    assert np.mean(f >= fc.noise_max - 1e-6) == pytest.approx(0.05, abs=0.011)


def test_f_map_config_errors():
    with pytest.raises(ValueError, match="f_map"):
        foresight.ForesightConfig(f_map="calibrated")
    with pytest.raises(ValueError, match="lo_pct"):
        foresight.ForesightConfig(lo_pct=95.0, hi_pct=5.0)
    with pytest.raises(ValueError, match="momentum"):
        foresight.ForesightConfig(map_momentum=0.0)


def test_unperturbed_candidate_and_parts():
    cfg, params, state, x, var, key = _setup("lstm")
    fc = foresight.ForesightConfig(n=4, horizon=3, include_unperturbed=True, parts="h")
    z = foresight.candidate_noise(key, state, fc)
    assert float(jnp.abs(z["c"]).max()) == 0.0 and float(jnp.abs(z["h"]).max()) > 0.0
    assert float(jnp.abs(z["h"][0]).max()) == 0.0 and float(jnp.abs(z["h"][1:]).min()) > 0.0
    # with a single candidate that is the unperturbed one, refine is the identity
    out, aux = foresight.refine(_cell_fn(cfg), params, state, x, var, key,
                                foresight.ForesightConfig(n=1, include_unperturbed=True), FMAP)
    jax.tree_util.tree_map(np.testing.assert_array_equal, out, state)
    assert aux["cand_var"].shape == (3, 1)


def test_gradient_flows_through_chosen_candidate():
    cfg, params, state, x, var, key = _setup("lstm", B=2)
    fc = cfg.foresight
    carry = {"rnn": state, "var": var}

    def loss(p):
        _, mean, v, aux = models.model_step(p, cfg, carry, x, key)
        return jnp.sum(mean ** 2 + v), aux["chosen"]

    g, chosen = jax.grad(loss, has_aux=True)(params)
    z = foresight.unit_noise(key, state, fc.n, fc.parts)
    std = foresight.noise_std(var, fc, params["fmap"])
    fixed = jax.tree_util.tree_map(
        lambda s, a: s + std[:, None] * a[chosen, jnp.arange(2)], state, z)

    def loss_fixed(p):
        _, (mean, v) = models.cell(p, cfg, fixed, x)
        return jnp.sum(mean ** 2 + v)

    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7),
                           g, jax.grad(loss_fixed)(params))
    # and through H_t: d loss / d H_t is the cell's gradient at the chosen state (f, eps fixed)
    def loss_state(s):
        _, mean, v, _ = models.model_step(params, cfg, {"rnn": s, "var": var}, x, key)
        return jnp.sum(mean ** 2 + v)

    def loss_state_fixed(s):
        moved = jax.tree_util.tree_map(lambda a, f: a + (f - jax.lax.stop_gradient(a)), s, fixed)
        _, (mean, v) = models.cell(params, cfg, moved, x)
        return jnp.sum(mean ** 2 + v)

    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7),
                           jax.grad(loss_state)(state), jax.grad(loss_state_fixed)(state))
