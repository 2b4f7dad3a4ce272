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
    carry = models.init_carry(cfg, (4,))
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
    # the key drives the noise (the fsrnn's from its second step: the first has no foresight)
    m_other = step(params, cfg, c1, x, jax.random.PRNGKey(7))[1]
    if model in ("noise_rnn", "fsrnn"):
        assert not np.allclose(m_other, mean2)
    else:
        np.testing.assert_array_equal(m_other, mean2)
    # unbatched call works too
    c0, m0, _, _ = models.model_step(params, cfg, models.init_carry(cfg), x[0], key)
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
def test_the_first_step_runs_without_the_foresight(cell):
    """Before any variance has been predicted the fsrnn's step is the srnn's: no noise, the
    cell reads H_0 (noise std 0 recorded); from the second step on the foresight runs. A carry
    made by hand (no 'first') runs it at once."""
    cfg = _cfg("fsrnn", cell)
    params = models.init_params(jax.random.PRNGKey(3), cfg)
    x = jnp.linspace(-0.5, 0.5, 15, dtype=jnp.float32).reshape(3, 5)
    carry = models.init_carry(cfg, (3,))
    assert carry["first"].shape == (3,) and bool(carry["first"].all())
    c1, mean, var, aux = models.model_step(params, cfg, carry, x, jax.random.PRNGKey(0))
    srnn = _cfg("srnn", cell)
    c_ref, m_ref, v_ref, _ = models.model_step(params, srnn, models.init_carry(srnn, (3,)), x,
                                               jax.random.PRNGKey(0))
    np.testing.assert_array_equal(mean, m_ref)
    np.testing.assert_array_equal(aux["noise_std"], 0.0)
    jax.tree_util.tree_map(np.testing.assert_array_equal, aux["cell_state"],
                           models.init_state(cfg, (3,)))
    assert not bool(c1["first"].any())
    _, m2, _, aux2 = models.model_step(params, cfg, c1, x, jax.random.PRNGKey(1))
    assert float(aux2["noise_std"].min()) > 0.0                    # the foresight runs now
    hand = {"rnn": carry["rnn"], "var": carry["var"]}
    assert float(models.model_step(params, cfg, hand, x, jax.random.PRNGKey(0))[3][
        "noise_std"].min()) > 0.0


def test_noise_std_is_an_argument_of_training_and_prediction():
    """noise_rnn's std reaches training (``train.train``, ``multiseed.train_seeds``) and
    ``train.predict`` as an argument: a second std compiles nothing, and each result equals
    the program with that std compiled in (``train_epoch``'s and a plain loop of
    ``model_step``'s default, the config's std)."""
    from fsrnn_jax import compile_time, multiseed, train
    t = np.arange(8)
    x = jnp.asarray(np.stack([0.5 * np.sin(t / 3 + p) for p in (0.0, 1.0)], -1)[None]
                    .repeat(3, 0) * np.array([1.0, -1.0, 0.5])[:, None, None], jnp.float32)
    tcfg = TrainConfig(epochs=2, batch_size=0)
    key = jax.random.PRNGKey(3)
    outs = []
    for i, std in enumerate((0.3, 0.05)):
        cfg = models.ModelConfig(model="noise_rnn", input_dim=2, joint_dim=1, hidden=8,
                                 hidden_noise_std=std)
        with compile_time.measure() as c:
            state, _ = train.train(x, cfg, tcfg, progress=False)
            params, _, _ = multiseed.train_seeds(x, cfg, tcfg, [0, 1], ckpt_every=2)
            mean, _, _ = predict(state.params, cfg, x, key=key)
        if i == 1:
            assert c.programs == 0, c                      # every program served both stds
        ref = train.init_train_state(cfg, tcfg)
        p, o = ref.params, ref.opt_state
        for e in range(tcfg.epochs):                      # the std compiled in
            p, o, _ = train.train_epoch(p, o, x, train.epoch_key(tcfg, e), cfg, tcfg)
        for a, b in zip(jax.tree_util.tree_leaves(state.params), jax.tree_util.tree_leaves(p),
                        strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
        for a, b in zip(jax.tree_util.tree_leaves(params),
                        jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda a: a[None], p)),
                        strict=True):
            np.testing.assert_allclose(a[:1], b, rtol=1e-4, atol=1e-5)  # seed 0 under vmap
        carry, ks, ref_mean = models.init_carry(cfg, (3,)), jax.random.split(key, 8), []
        for s in range(8):                                # predict's open loop, by hand
            carry, m, _, _ = models.model_step(state.params, cfg, carry, x[:, s], ks[s])
            ref_mean.append(m)
        np.testing.assert_allclose(mean, jnp.stack(ref_mean, 1), rtol=1e-5, atol=1e-6)
        outs.append(mean)
    assert np.abs(outs[0] - outs[1]).max() > 1e-3          # the std reaches the program
