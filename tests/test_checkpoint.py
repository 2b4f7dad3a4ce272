"""Run directories written through the public checkpoint functions: single and stacked runs,
version-1 configs, checksums checked with hashlib, checkpoints of earlier versions written with
orbax's CheckpointManager, one-line errors for damaged or missing files."""
import dataclasses
import hashlib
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


def _flip_byte(path, at=0.5):
    with open(path, "r+b") as f:
        f.seek(int(os.path.getsize(path) * at))
        b = f.read(1)
        f.seek(-1, os.SEEK_CUR)
        f.write(bytes([b[0] ^ 0xFF]))


@pytest.mark.parametrize("damage", ["flip", "truncate", "delete_arrays", "delete_item", "sums"])
def test_damaged_checkpoint_is_refused_before_any_read(tmp_path, damage):
    _write_stacked(tmp_path)
    step_dir = tmp_path / "ckpt" / "2"
    item = step_dir / "default"
    files = sorted((p for p in _array_files(item) if os.path.getsize(p) > 0),
                   key=os.path.getsize)
    assert files, sorted(os.listdir(item))
    if damage == "flip":  # one byte of the largest array file
        _flip_byte(files[-1])
    elif damage == "delete_item":
        shutil.rmtree(item)
    elif damage == "sums":
        (step_dir / checkpoint.CHECKSUMS).write_text("not a list of sums\n")
    else:
        for p in files:
            if damage == "truncate":
                with open(p, "r+b") as f:
                    f.truncate(os.path.getsize(p) // 2)
            else:
                os.remove(p)
    with pytest.raises(checkpoint.DamagedCheckpoint) as e:
        checkpoint.restore_state(str(tmp_path))
    msg = str(e.value)
    assert "\n" not in msg and "checkpoint 2" in msg and str(step_dir) in msg, msg
    assert ("incomplete" if damage == "delete_item" else "damaged") in msg, msg
    assert msg.endswith("the last verified checkpoint is 0"), msg
    assert (e.value.step, e.value.last_verified) == (2, 0)
    assert checkpoint.last_verified(str(tmp_path)) == 0
    _equal(checkpoint.restore(str(tmp_path), 0), _stacked_state(SEEDS, 0)[0].params)


def test_damaged_cae_is_refused(tmp_path):
    _write_stacked(tmp_path)
    _flip_byte(max(_array_files(tmp_path / "cae"), key=os.path.getsize))
    with pytest.raises(checkpoint.DamagedCheckpoint, match="CAE checkpoint of .* is damaged"):
        checkpoint.restore_cae(str(tmp_path), CAE)


def test_checksums_are_sha256_of_every_file(tmp_path):
    """SHA256SUMS reads back with hashlib (and ``sha256sum -c``): every file of the
    checkpoint folder but itself, once."""
    _write_stacked(tmp_path, steps=(2,))
    for root in (tmp_path / "ckpt" / "2", tmp_path / "cae"):
        listed = {}
        for line in (root / checkpoint.CHECKSUMS).read_text().splitlines():
            digest, rel = line.split("  ", 1)
            listed[rel] = digest
        on_disk = {os.path.relpath(os.path.join(r, f), root) for r, _, fs in os.walk(root)
                   for f in fs} - {checkpoint.CHECKSUMS}
        assert set(listed) == on_disk and any(p.startswith("default/") for p in listed) == (
            root.name == "2")
        for rel, digest in listed.items():
            assert hashlib.sha256((root / rel).read_bytes()).hexdigest() == digest


def test_a_save_cut_short_leaves_no_checkpoint(tmp_path):
    """What a kill during a save leaves (a hidden folder being written) is no checkpoint; the
    next save of that step removes it and commits the complete one."""
    _write_stacked(tmp_path, steps=(0,))
    partial = tmp_path / "ckpt" / ".2.tmp"
    shutil.copytree(tmp_path / "ckpt" / "0", partial)
    os.remove(partial / checkpoint.CHECKSUMS)
    assert checkpoint.list_steps(str(tmp_path)) == [0]
    state, _ = _stacked_state(SEEDS, 2)
    checkpoint.save_state(str(tmp_path), state)
    assert sorted(os.listdir(tmp_path / "ckpt")) == ["0", "2"]
    assert checkpoint.verify_step(str(tmp_path), 2)
    _equal(checkpoint.restore_state(str(tmp_path)).opt_state, state.opt_state)


def test_checkpoints_of_earlier_versions_read_unverified(tmp_path):
    """A run written by orbax's CheckpointManager, as before checksums existed (ckpt/<step>/
    default, no SHA256SUMS), restores as it did."""
    import orbax.checkpoint as ocp
    checkpoint.write_config(str(tmp_path), _config(SEEDS))
    state, _ = _stacked_state(SEEDS, 2)
    opts = ocp.CheckpointManagerOptions(max_to_keep=None, create=True,
                                        enable_async_checkpointing=False)
    with ocp.CheckpointManager(str(tmp_path / "ckpt"), options=opts,
                               item_handlers=ocp.StandardCheckpointHandler()) as mgr:
        mgr.save(2, args=ocp.args.StandardSave({"params": state.params,
                                                "opt_state": state.opt_state}))
        mgr.wait_until_finished()
    assert checkpoint.list_steps(str(tmp_path)) == [2]
    assert checkpoint.verify_step(str(tmp_path), 2) is False
    _equal(checkpoint.restore_state(str(tmp_path)).params, state.params)


def test_set_aside_moves_checkpoints_out_of_the_run(tmp_path):
    _write_stacked(tmp_path, steps=(0, 2))
    moved = checkpoint.set_aside(str(tmp_path), [2])
    assert moved == [str(tmp_path / checkpoint.SET_ASIDE / "2")]
    assert checkpoint.list_steps(str(tmp_path)) == [0]
    checkpoint.save_state(str(tmp_path), _stacked_state(SEEDS, 2)[0])
    assert checkpoint.set_aside(str(tmp_path), [2]) == [
        str(tmp_path / checkpoint.SET_ASIDE / "2.1")]
    assert checkpoint.verify(moved[0], "set aside")


@pytest.mark.parametrize("content", ["[1, 2]\n", "\x00\xff", ""])
def test_a_config_that_is_not_a_run_config_is_one_line(tmp_path, content):
    _write_stacked(tmp_path, steps=(0,))
    (tmp_path / "config.json").write_bytes(content.encode("latin-1"))
    with pytest.raises(ValueError) as e:
        checkpoint.read_config(str(tmp_path))
    assert str(tmp_path / "config.json") in str(e.value) and "\n" not in str(e.value)
