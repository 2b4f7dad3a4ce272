"""Shapes, dtypes, purity, no recompilation, config errors, and every model learns."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsrnn_jax import cae as C
from fsrnn_jax import foresight as fs
from fsrnn_jax import models as M
from fsrnn_jax.train import TrainConfig, fit, predict

SMALL_FS = fs.ForesightConfig(n=3, horizon=2)


def _cfg(model, cell="lstm"):
    return M.ModelConfig(model=model, input_dim=5, joint_dim=2, cell=cell, hidden=8,
                         hier_sizes=(6, 5, 4), foresight=SMALL_FS)


@pytest.mark.parametrize("cell", M.CELLS)
@pytest.mark.parametrize("model", M.MODELS)
def test_step_shapes_dtypes_purity(model, cell):
    cfg = _cfg(model, cell)
    params = M.init_params(jax.random.PRNGKey(0), cfg)
    carry = M.init_carry(cfg, (4,))
    x = jnp.linspace(-0.5, 0.5, 20, dtype=jnp.float32).reshape(4, 5)
    step = jax.jit(M.model_step, static_argnames="cfg")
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
    c0, m0, _, _ = M.model_step(params, cfg, M.init_carry(cfg), x[0], key)
    assert m0.shape == (5,)


def test_config_errors():
    with pytest.raises(ValueError, match="unknown model"):
        M.ModelConfig(model="transformer")
    with pytest.raises(ValueError, match="hier"):
        M.ModelConfig(cell="hier", input_dim=4, joint_dim=4)
    with pytest.raises(ValueError, match="statistic"):
        fs.ForesightConfig(statistic="median")
    with pytest.raises(ValueError, match="multiple"):
        C.CAEConfig(image_size=20)
    with pytest.raises(ValueError, match="mode"):
        cfg = _cfg("rnn")
        predict(M.init_params(jax.random.PRNGKey(0), cfg), cfg, jnp.zeros((1, 3, 5)), mode="x")


@pytest.mark.parametrize("model", M.MODELS)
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
    cfg = C.CAEConfig(image_size=size, feature_dim=4, channels=(8, 8, 8))
    rng = np.random.default_rng(0)
    # a blob whose position varies: learnable structure
    yy, xx = np.mgrid[:size, :size]
    cx = rng.uniform(4, size - 4, 64)
    imgs = (255 * np.exp(-((xx[None] - cx[:, None, None]) ** 2) / 8.0))[..., None].repeat(3, -1)
    imgs = imgs.astype(np.uint8)
    params, hist = C.train_cae(imgs, cfg, C.CAETrainConfig(epochs=15, batch_size=16, lr=3e-3),
                               progress=False)
    assert hist[-1]["recon_mse"] < 0.7 * hist[0]["recon_mse"]
    f = C.encode(params, cfg, imgs.reshape(4, 16, size, size, 3))
    assert f.shape == (4, 16, 4) and f.dtype == jnp.float32 and float(jnp.abs(f).max()) <= 1.0
    rec = C.decode(params, cfg, f)
    assert rec.shape == (4, 16, size, size, 3)
