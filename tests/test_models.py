"""Shapes, dtypes, purity, no recompilation, the recorded cell input, config errors, and every
model learns."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tolerances

from fsrnn_jax import cae, foresight, models
from fsrnn_jax.train import TrainConfig, fit, predict

SMALL_FS = foresight.ForesightConfig(n=3, horizon=2)


def _cfg(model, cell="lstm"):
    return models.ModelConfig(model=model, input_dim=5, joint_dim=2, cell=cell, hidden=8,
                         hier_sizes=(6, 5, 4), foresight=SMALL_FS)


@pytest.mark.parametrize("cell", models.CELLS)
@pytest.mark.parametrize("model", models.MODELS)
def test_step_shapes_dtypes_purity(model, cell):
    cfg = _cfg(model, cell)
    params = models.init_params(jax.random.PRNGKey(0), cfg)
    carry = models.init_carry(cfg, (4,), params)
    x = jnp.linspace(-0.5, 0.5, 20, dtype=jnp.float32).reshape(4, 5)
    step = jax.jit(models.model_step, static_argnames="cfg")
    key = jax.random.PRNGKey(1)
    c1, mean, var, aux = step(params, cfg, carry, x, key)
    n_compiled = step._cache_size()
    assert mean.shape == var.shape == (4, 5) and mean.dtype == var.dtype == jnp.float32
    assert aux["cand_var"].shape == (4, 3) and aux["chosen"].dtype == jnp.int32
    assert float(var.min()) >= cfg.var_floor
    if not cfg.stochastic:
        np.testing.assert_array_equal(var, cfg.const_var)
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_array_equal(a, b), c1["rnn"],
                           step(params, cfg, carry, x, key)[0]["rnn"])
    _, mean2, _, _ = step(params, cfg, c1, x, jax.random.PRNGKey(2))
    assert step._cache_size() == n_compiled  # new carry/key values: no recompilation
    m_other = step(params, cfg, carry, x, jax.random.PRNGKey(7))[1]
    if model in ("noise_rnn", "fsrnn"):
        assert not np.allclose(m_other, mean)  # the key drives the noise
    else:
        np.testing.assert_array_equal(m_other, mean)
    # unbatched call works too
    c0, m0, _, _ = models.model_step(params, cfg, models.init_carry(cfg, (), params), x[0], key)
    assert m0.shape == (5,)


@pytest.mark.parametrize("cell", models.CELLS)
@pytest.mark.parametrize("model", models.MODELS)
def test_aux_records_the_state_fed_to_the_cell(model, cell):
    cfg = _cfg(model, cell)
    params = models.init_params(jax.random.PRNGKey(0), cfg)
    k_state, k_var, key = jax.random.split(jax.random.PRNGKey(3), 3)
    state = jax.tree_util.tree_map(
        lambda a: jax.random.normal(jax.random.fold_in(k_state, a.size), a.shape) * 0.5,
        models.init_state(cfg, (4,)))
    var = jnp.exp(jax.random.uniform(k_var, (4, 5), minval=-8.0, maxval=0.0))
    carry = {"rnn": state, "var": var}
    x = jnp.linspace(-0.5, 0.5, 20, dtype=jnp.float32).reshape(4, 5)
    step = jax.jit(models.model_step, static_argnames="cfg")
    tol = tolerances.tol(rtol=1e-6, atol=1e-6)
    with tolerances.full_float32():  # the step and the cell full float32 on a GPU too
        new, mean, var_out, aux = step(params, cfg, carry, x, key)
        fed, (m2, v2) = models.cell(params, cfg, aux["cell_state"], x)
    assert (jax.tree_util.tree_structure(aux)
            == jax.tree_util.tree_structure(models.empty_aux(cfg, (4,))))
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, **tol),
                           new["rnn"], fed)
    np.testing.assert_allclose(mean, m2, **tol)
    np.testing.assert_allclose(var_out, v2, **tol)
    moved = max(jax.tree_util.tree_leaves(jax.tree_util.tree_map(
        lambda a, b: float(jnp.abs(a - b).max()), aux["cell_state"], state)))
    if model in ("rnn", "srnn"):
        assert moved == 0.0  # H~_t = H_t
        return
    assert moved > 0.0
    if model == "fsrnn":
        cell_fn = lambda p, s, inp: models.cell(p, cfg, s, inp)  # noqa: E731
        with tolerances.full_float32():
            found = foresight.search(cell_fn, params, state, x, var, key, cfg.foresight,
                                     params["fmap"])
        chosen = foresight.apply_choice(state, found["noise"], found["chosen"],
                                        found["noise_std"])
        np.testing.assert_array_equal(aux["chosen"], found["chosen"])
        jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, **tol),
                               aux["cell_state"], chosen)


def test_config_errors():
    with pytest.raises(ValueError, match="unknown model"):
        models.ModelConfig(model="transformer")
    with pytest.raises(ValueError, match="hier"):
        models.ModelConfig(cell="hier", input_dim=4, joint_dim=4)
    with pytest.raises(ValueError, match="statistic"):
        foresight.ForesightConfig(statistic="median")
    with pytest.raises(ValueError, match="multiple"):
        cae.CAEConfig(image_size=20)
    with pytest.raises(ValueError, match="mode"):
        cfg = _cfg("rnn")
        predict(models.init_params(jax.random.PRNGKey(0), cfg), cfg, jnp.zeros((1, 3, 5)), mode="x")


@pytest.mark.parametrize("model", models.MODELS)
def test_models_loss_falls(model):
    t = np.arange(20)
    x = np.stack([0.7 * np.sin(2 * np.pi * t / 20 + p) for p in (0.0, 1.0, 2.0)], -1)
    x = jnp.asarray(np.stack([x, x[:, ::-1], -x]), jnp.float32)  # [3, 20, 3]
    res = fit(x, model=model, epochs=60, seed=0, joint_dim=1, hidden=16, foresight=SMALL_FS,
              tcfg=TrainConfig(lr=1e-2))
    first, last = res.history[0], res.history[-1]
    assert last["mse"] < 0.5 * first["mse"], (first, last)
    assert last["loss"] < first["loss"]
    mean, var, hid = predict(res.params, res.cfg, x, mode="closed", key=jax.random.PRNGKey(0))
    assert mean.shape == var.shape == x.shape and hid.shape == (3, 20, 16)


@pytest.mark.parametrize("size", [16, 24])
def test_cae_shapes_and_learning(size):
    cfg = cae.CAEConfig(image_size=size, feature_dim=4, channels=(8, 8, 8))
    rng = np.random.default_rng(0)
    # a blob whose position varies: learnable structure
    yy, xx = np.mgrid[:size, :size]
    cx = rng.uniform(4, size - 4, 64)
    imgs = (255 * np.exp(-((xx[None] - cx[:, None, None]) ** 2) / 8.0))[..., None].repeat(3, -1)
    imgs = imgs.astype(np.uint8)
    params, hist = cae.train_cae(imgs, cfg, cae.CAETrainConfig(epochs=15, batch_size=16, lr=3e-3),
                               progress=False)
    assert hist[-1]["recon_mse"] < 0.7 * hist[0]["recon_mse"]
    f = cae.encode(params, cfg, imgs.reshape(4, 16, size, size, 3))
    assert f.shape == (4, 16, 4) and f.dtype == jnp.float32 and float(jnp.abs(f).max()) <= 1.0
    rec = cae.decode(params, cfg, f)
    assert rec.shape == (4, 16, size, size, 3)


@pytest.mark.parametrize("cell", models.CELLS)
def test_the_first_step_reads_the_prior_variance(cell):
    """Before any prediction the carry holds the variance the heads give at the zero state:
    softplus(b_v) + var_floor per output (W_v h = 0 at h = 0), not the rnn's constant 1
    (which put the first step's noise scale at its maximum)."""
    cfg = _cfg("fsrnn", cell)
    params = models.init_params(jax.random.PRNGKey(3), cfg)
    heads = [params["head"]] if cell == "lstm" else [params["joint_head"], params["image_head"]]
    want = np.concatenate([np.log1p(np.exp(np.asarray(h["bv"], np.float64))) for h in heads])
    want += cfg.var_floor
    v0 = models.initial_var(params, cfg, (3,))
    np.testing.assert_allclose(v0, np.broadcast_to(want, (3, 5)), rtol=1e-6)
    np.testing.assert_allclose(models.init_carry(cfg, (3,), params)["var"], v0)
    np.testing.assert_array_equal(models.init_carry(cfg, (3,))["var"], cfg.const_var)
    rnn = _cfg("rnn", cell)
    np.testing.assert_array_equal(models.initial_var(models.init_params(
        jax.random.PRNGKey(3), rnn), rnn), rnn.const_var)
