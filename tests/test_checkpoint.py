"""Run directories written through the public checkpoint functions: single and stacked runs,
version-1 configs, and one-line errors for damaged or missing checkpoint files."""
import dataclasses
import json
import os
import shutil

import jax
import numpy as np
import pytest

from fsrnn_jax import api, checkpoint, foresight, models
from fsrnn_jax import cae as cae_lib
from fsrnn_jax import train as train_lib
from fsrnn_jax.normalize import JointNormalizer

MODEL = models.ModelConfig(model="fsrnn", hidden=4, input_dim=5, joint_dim=2,
                           foresight=foresight.ForesightConfig(n=2, horizon=2))
CAE = cae_lib.CAEConfig(feature_dim=3, channels=(4, 4), image_size=16)
SEEDS = (0, 3)


def _config(seeds=SEEDS, **data):
    return checkpoint.RunConfig(MODEL, train_lib.TrainConfig(epochs=2), CAE,
                                cae_lib.CAETrainConfig(epochs=1),
                                JointNormalizer((-1.0, -2.0), (1.0, 2.0)),
                                {"joint_dim": 2, "image_size": 16, "feature_dim": 3, **data},
                                seeds)


def _stacked_state(seeds, epoch):
    """Members built one by one, stacked with numpy (independent of multiseed.stack)."""
    states = [train_lib.init_train_state(MODEL, dataclasses.replace(
        train_lib.TrainConfig(epochs=2), seed=s)) for s in seeds]
    stack = lambda *xs: np.stack([np.asarray(x) for x in xs])  # noqa: E731
    return (train_lib.TrainState(jax.tree_util.tree_map(stack, *[s.params for s in states]),
                                 jax.tree_util.tree_map(stack, *[s.opt_state for s in states]),
                                 epoch), states)


def _write_stacked(d, seeds=SEEDS, steps=(0, 2)):
    checkpoint.write_config(str(d), _config(seeds))
    checkpoint.save_cae(str(d), cae_lib.init_params(jax.random.PRNGKey(1), CAE))
    for s in steps:
        state, members = _stacked_state(seeds, s)
        checkpoint.save_state(str(d), state)
    return members


def _equal(a, b):
    jax.tree_util.tree_map(lambda x, y: np.testing.assert_array_equal(x, y), a, b)


def test_stacked_run_round_trip(tmp_path):
    members = _write_stacked(tmp_path)
    assert checkpoint.read_config(str(tmp_path)).seeds == SEEDS
    assert json.loads((tmp_path / "config.json").read_text())["seeds"] == list(SEEDS)
    assert checkpoint.list_steps(str(tmp_path)) == [0, 2]
    state = checkpoint.restore_state(str(tmp_path))
    assert state.epoch == 2
    for leaf in jax.tree_util.tree_leaves(state.params):
        assert leaf.shape[0] == len(SEEDS)
    run = api.load_run(str(tmp_path))
    assert run.seeds == run.members == SEEDS
    for i, m in enumerate(members):
        _equal(api.member(state.params, i), m.params)
        _equal(api.member(state.opt_state, i), m.opt_state)
    _equal(checkpoint.restore(str(tmp_path), 0), state.params)


def test_single_run_and_version_1_config(tmp_path):
    checkpoint.write_config(str(tmp_path), _config(None))
    st = train_lib.init_train_state(MODEL, train_lib.TrainConfig(epochs=2))
    checkpoint.save_state(str(tmp_path), st)
    d = json.loads((tmp_path / "config.json").read_text())
    d["version"] = 1
    del d["seeds"]  # as written before stacked runs existed
    (tmp_path / "config.json").write_text(json.dumps(d))
    rc = checkpoint.read_config(str(tmp_path))
    assert rc.seeds is None and rc.model == MODEL
    _equal(checkpoint.restore(str(tmp_path)), st.params)
    d["version"] = 7
    (tmp_path / "config.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match="version 7"):
        checkpoint.read_config(str(tmp_path))


def test_member_count_must_match(tmp_path):
    _write_stacked(tmp_path)
    checkpoint.write_config(str(tmp_path), _config((0, 3, 4)))
    with pytest.raises(ValueError, match="does not match its config") as e:
        checkpoint.restore_state(str(tmp_path))
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="distinct"):
        _config((1, 1))


def test_resume_refuses_other_seeds_or_data(tmp_path):
    old = _config(SEEDS, fingerprint="a" * 64, path="demos/a")
    with pytest.raises(ValueError, match="seeds"):
        checkpoint.check_compatible(old, _config((0, 1), fingerprint="a" * 64), "R")
    with pytest.raises(ValueError, match=r"demos/b .*not the dataset run R.*demos/a") as e:
        checkpoint.check_compatible(old, _config(SEEDS, fingerprint="b" * 64, path="demos/b"),
                                    "R")
    assert "\n" not in str(e.value)
    checkpoint.check_compatible(old, _config(SEEDS, fingerprint="a" * 64, path="moved"), "R")


def _array_files(root):
    """The data files of an orbax item (ocdbt keeps them in ``d/`` folders)."""
    return [os.path.join(r, f) for r, _, fs in os.walk(root) for f in fs
            if os.path.basename(r) == "d"]


# a failed tensorstore read leaves orbax's async callbacks to a closed event loop
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("damage", ["truncate", "delete_arrays", "delete_item"])
def test_damaged_checkpoint_is_one_line(tmp_path, damage):
    _write_stacked(tmp_path)
    step_dir = tmp_path / "ckpt" / "2"
    item = step_dir / "default"
    if damage == "delete_item":
        shutil.rmtree(item)
    else:
        files = [p for p in _array_files(item) if os.path.getsize(p) > 0]
        assert files, sorted(os.listdir(item))
        for p in files:
            if damage == "truncate":
                with open(p, "r+b") as f:
                    f.truncate(os.path.getsize(p) // 2)
            else:
                os.remove(p)
    with pytest.raises(ValueError) as e:
        checkpoint.restore_state(str(tmp_path))
    msg = str(e.value)
    assert "\n" not in msg and "checkpoint 2" in msg and str(step_dir) in msg, msg
    assert "earlier checkpoint" in msg
    _equal(checkpoint.restore(str(tmp_path), 0), _stacked_state(SEEDS, 0)[0].params)
