"""Run directories: resume equals an uninterrupted run, NaN stop, bad-config errors, restore."""
import dataclasses
import gc
import json
import os
from unittest import mock

import jax
import numpy as np
import pytest

from fsrnn_jax import api, checkpoint, foresight, jsonl, models
from fsrnn_jax import cae as cae_lib
from fsrnn_jax import dataset as dataset_lib
from fsrnn_jax import train as train_lib

N, TT, H, J = 3, 10, 16, 2
MODEL = models.ModelConfig(model="fsrnn", hidden=8,
                           foresight=foresight.ForesightConfig(n=3, horizon=2))
CAE = cae_lib.CAEConfig(feature_dim=3, channels=(4, 4, 4))
CAE_T = cae_lib.CAETrainConfig(epochs=2, batch_size=10)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (N, TT, H, H, 3), dtype=np.uint8)
    t = np.linspace(0, 1, TT)
    joints = np.stack([np.stack([np.sin(3 * t + i), 2 * t - 1], -1) for i in range(N)])
    meta = {"joint_low": [-1.5, -1.0], "joint_high": [1.5, 1.0], "door_types": ["a", "b"],
            "joint_names": ["j0", "j1"], "control_dt": 0.1}
    return images, joints.astype(np.float32), meta


def _run(d, data, epochs, model=MODEL, **kw):
    images, joints, meta = kw.pop("arrays", data)
    return api.train_run(str(d), images, joints, meta, model, train_lib.TrainConfig(epochs=epochs),
                         CAE, CAE_T, ckpt_every=2, progress=False, **kw)


def _assert_trees_equal(a, b, atol=1e-6):
    jax.tree_util.tree_map(lambda x, y: np.testing.assert_allclose(x, y, rtol=0, atol=atol), a, b)


def test_resume_equals_uninterrupted_run(tmp_path, data):
    full = _run(tmp_path / "full", data, 5)
    _run(tmp_path / "cut", data, 3)  # "killed" after epoch 3 ...
    with open(tmp_path / "cut" / "metrics.jsonl", "a") as f:  # ... mid-way through epoch 4
        f.write(json.dumps({"epoch": 4, "loss": -1.0}) + "\n")
    resumed = _run(tmp_path / "cut", data, 5)
    assert resumed.epoch == full.epoch == 5
    _assert_trees_equal(full.params, resumed.params)
    _assert_trees_equal(full.opt_state, resumed.opt_state)
    assert checkpoint.list_steps(tmp_path / "full") == [0, 2, 4, 5]
    assert checkpoint.list_steps(tmp_path / "cut") == [0, 2, 3, 4, 5]
    m_full = jsonl.read(tmp_path / "full" / "metrics.jsonl")
    m_cut = jsonl.read(tmp_path / "cut" / "metrics.jsonl")
    assert [r["epoch"] for r in m_cut] == [1, 2, 3, 4, 5]
    np.testing.assert_allclose([r["loss"] for r in m_cut], [r["loss"] for r in m_full], atol=1e-6)

    # the evaluator restores everything from the run directory alone
    run = api.load_run(str(tmp_path / "full"))
    assert run.model_cfg == checkpoint.read_config(str(tmp_path / "cut")).model
    assert run.model_cfg.input_dim == J + CAE.feature_dim
    _assert_trees_equal(api.restore(str(tmp_path / "full"), 5), full.params, atol=0)
    images, joints, _ = data
    x = api.make_input(run, images[:, 0], joints[:, 0])
    assert x.shape == (N, J + CAE.feature_dim) and float(abs(x).max()) <= 1.0
    carry = models.init_carry(run.model_cfg, (N,))
    carry, mean, var, aux = models.model_step(full.params, run.model_cfg, carry, x,
                                         jax.random.PRNGKey(0))
    q = api.joint_targets(run, mean)
    assert q.shape == (N, J)
    np.testing.assert_allclose(run.normalizer.normalize(run.normalizer.denormalize(mean[:, :J])),
                               mean[:, :J], atol=1e-6)


def test_nan_stops_with_last_checkpoint_intact(tmp_path, data):
    images, joints, meta = data
    bad = joints.copy()
    bad[1, 4, 0] = np.nan
    with pytest.raises(FloatingPointError, match=r"non-finite .* epoch 1.*step 0"):
        _run(tmp_path, data, 4, arrays=(images, bad, meta))
    assert checkpoint.list_steps(tmp_path) == [0]
    st = checkpoint.restore_state(str(tmp_path))
    assert st.epoch == 0
    assert all(np.isfinite(a).all() for a in jax.tree_util.tree_leaves(st.params))
    assert jsonl.read(tmp_path / "metrics.jsonl") == []


def test_bad_configs_raise_one_line_errors(tmp_path, data):
    images, joints, meta = data
    _run(tmp_path, data, 1)
    cases = [
        dict(model=models.ModelConfig(model="fsrnn", hidden=16, foresight=MODEL.foresight)),
        dict(model=models.ModelConfig(model="srnn", hidden=8)),
        dict(arrays=(images, joints[..., :1], {**meta, "joint_low": [-1.0],
                                               "joint_high": [1.0]})),
        dict(arrays=(np.zeros((N, TT, 8, 8, 3), np.uint8), joints, meta)),
        dict(arrays=(images, joints, {**meta, "joint_low": [0.0]})),
    ]
    for kw in cases:
        with pytest.raises(ValueError) as e:
            _run(tmp_path, data, 2, **kw)
        assert "\n" not in str(e.value), str(e.value)
    # a checkpoint whose config.json was swapped for another config
    cfg_path = tmp_path / "config.json"
    d = json.loads(cfg_path.read_text())
    d["model"]["hidden"] = 12
    cfg_path.write_text(json.dumps(d))
    leaked = []
    with mock.patch("sys.unraisablehook", leaked.append):
        with pytest.raises(ValueError, match=r"does not match.*stored as") as e:
            checkpoint.restore_state(str(tmp_path))
        gc.collect()
    assert "\n" not in str(e.value)
    # no half-finished orbax reads left to surface later as unraisable exceptions
    assert not leaked, [str(u.exc_value)[:200] for u in leaked]
    with pytest.raises(ValueError, match="not a run directory"):
        api.load_run(str(tmp_path / "nowhere"))
    with pytest.raises(ValueError, match="no checkpoint 7"):
        d["model"]["hidden"] = 8
        cfg_path.write_text(json.dumps(d))
        checkpoint.restore_state(str(tmp_path), 7)
    assert os.path.isdir(tmp_path / "cae")


def test_cli_end_to_end(tmp_path, data, capsys):
    from experiments.train import main

    images, joints, meta = data
    dataset_lib.save_dataset(
        str(tmp_path / "demos"), images=images, joints=joints, actions=joints,
        door_type=np.arange(N) % 2, reset_keys=np.zeros((N, 2), np.uint32),
        opening=np.zeros((N, TT), np.float32), door_types=meta["door_types"],
        joint_names=meta["joint_names"], joint_low=meta["joint_low"],
        joint_high=meta["joint_high"], control_dt=0.1, env_config={})
    args = ["--data", str(tmp_path / "demos"), "--model", "srnn", "--out", str(tmp_path / "run"),
            "--feature-dim", "3", "--cae-epochs", "1", "--no-progress"]
    assert main(args + ["--hidden", "8", "--epochs", "3", "--ckpt-every", "2"]) == 0
    assert checkpoint.list_steps(tmp_path / "run") == [0, 2, 3]
    assert len(jsonl.read(tmp_path / "run" / "metrics.jsonl")) == 3
    info = checkpoint.read_config(str(tmp_path / "run")).data
    assert info["path"] == str(tmp_path / "demos")
    assert info["fingerprint"] == dataset_lib.fingerprint(
        dataset_lib.load_dataset(str(tmp_path / "demos")))
    # same --out with another model config: refused with a one-line message
    assert main(args + ["--hidden", "16", "--epochs", "4"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and "model.hidden" in err
    with pytest.raises(SystemExit):
        main(["--data", "x", "--model", "lstm9", "--out", str(tmp_path / "r2")])


def test_running_noise_map_is_training_state_restored_bit_identical(tmp_path, data):
    """The foresight's running map is computed from the training batches alone (the EMA of
    the logged per-batch percentile bounds, one batch an epoch here), saved with the
    checkpoint and restored bit-identical; evaluating does not move it."""
    run = _run(tmp_path / "r", data, 5)
    fc = MODEL.foresight
    hist = jsonl.read(tmp_path / "r" / "metrics.jsonl")
    lo, hi = hist[0]["map_lo"], hist[0]["map_hi"]
    for h in hist[1:]:
        lo = (1 - fc.map_momentum) * lo + fc.map_momentum * h["map_lo"]
        hi = (1 - fc.map_momentum) * hi + fc.map_momentum * h["map_hi"]
    fmap = run.params["fmap"]
    assert (float(fmap["log_lo"]), float(fmap["log_hi"])) == pytest.approx((lo, hi), abs=1e-5)
    assert float(fmap["batches"]) == 5 and float(fmap["log_lo"]) < float(fmap["log_hi"])
    restored = api.restore(str(tmp_path / "r"), 5)
    jax.tree_util.tree_map(np.testing.assert_array_equal, restored["fmap"], fmap)
    x = np.zeros((2, TT, J + CAE.feature_dim), np.float32)
    train_lib.predict(restored, api.load_run(str(tmp_path / "r")).model_cfg, x, "closed")
    jax.tree_util.tree_map(np.testing.assert_array_equal, restored["fmap"], fmap)
    # the epoch-0 checkpoint holds the map before any batch: the fixed map's bounds
    jax.tree_util.tree_map(np.testing.assert_allclose, api.restore(str(tmp_path / "r"), 0)[
        "fmap"], foresight.init_map(fc))


def test_f_spans_its_range_where_the_fixed_map_is_pinned():
    """A stochastic model of data whose noise std moves from 0.03 to 0.23 mid-sequence (as in
    test_losses, where the srnn learns that std): a fixed map whose bounds lie above the
    model's variance scale (var_lo 0.1) gives noise_min on every step; the model's own running
    range covers most of [noise_min, noise_max], high where the data are noisy."""
    rng = np.random.default_rng(1)
    N, T = 64, 30
    t = np.arange(T)
    sigma = 0.03 + 0.2 * np.exp(-(((t - T / 2) / (T / 8)) ** 2))
    x = np.zeros((N, T, 2), np.float32)
    x[..., 0] = -0.8 + 1.6 * t / (T - 1)
    x[..., 1] = 0.4 * np.sin(2 * np.pi * t / T) + sigma * rng.normal(size=(N, T))
    res = train_lib.fit(x, model="srnn", epochs=400, seed=0, hidden=24,
                        tcfg=train_lib.TrainConfig(lr=1e-2, teacher_forcing=1.0,
                                                   input_noise_std=0.0))
    _, var, _ = train_lib.predict(res.params, res.cfg, x, mode="open")
    var = np.asarray(var)[:, :-1]                         # o_t^var of steps 1 .. T-1
    fc = res.cfg.foresight
    f = np.asarray(foresight.noise_scale(var, fc, res.params["fmap"]))
    fixed = np.asarray(foresight.noise_scale(var, dataclasses.replace(
        fc, f_map="fixed", var_lo=0.1, var_hi=1.0)))
    assert fixed.max() == pytest.approx(fc.noise_min)
    p5, p95 = np.percentile(f, [5, 95])
    assert (p95 - p5) / (fc.noise_max - fc.noise_min) > 0.8, (p5, p95)
    # high where the data are noisy (steps predicting the middle), low on the quiet flanks
    step = t[1:]
    mid, flank = np.abs(step - T / 2) <= 2, (step >= 5) & (np.abs(step - T / 2) >= 9)
    assert f[:, mid].mean() > f[:, flank].mean() + 0.06


def test_the_running_map_leaves_out_the_start_up_transient():
    """The batch's percentile bounds are numpy's over log s of every prediction past the
    first map_skip of each sequence: the transient's large first variances do not set l_hi."""
    rng = np.random.default_rng(4)
    x = rng.uniform(-0.8, 0.8, (3, 12, 4)).astype(np.float32)
    cfg = models.ModelConfig(model="srnn", input_dim=4, joint_dim=2, hidden=8,
                             foresight=foresight.ForesightConfig(map_skip=5))
    params = models.init_params(jax.random.PRNGKey(0), cfg)
    params["head"]["bv"] = params["head"]["bv"] + 0.5      # var depends on the state
    tcfg = train_lib.TrainConfig(input_noise_std=0.0, teacher_forcing=1.0)
    key = jax.random.PRNGKey(1)
    _, m = train_lib.sequence_loss(params, cfg, tcfg, x, key)
    _, var, _, _ = train_lib.unroll(params, cfg, x[:, :-1], key, 1.0, 0.0)
    logs = np.log(np.asarray(foresight.variance_statistic(var, cfg.foresight)))   # [3, 11]
    np.testing.assert_allclose([m["map_lo"], m["map_hi"]],
                               np.percentile(logs[:, 5:], [5, 95]), rtol=1e-5)
    assert not np.allclose(m["map_hi"], np.percentile(logs, 95))   # the skip matters here
