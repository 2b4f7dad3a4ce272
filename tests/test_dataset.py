"""Dataset I/O: round trip, validation and clear errors for missing or corrupt files."""
import json
import os

import numpy as np
import pytest

from fsrnn_jax import dataset as dataset_lib

N, T, H, J = 4, 6, 8, 5


def _arrays(seed=0):
    rng = np.random.default_rng(seed)
    return dict(
        images=rng.integers(0, 256, (N, T, H, H, 3), dtype=np.uint8),
        joints=rng.normal(size=(N, T, J)).astype(np.float32),
        actions=rng.normal(size=(N, T, J)).astype(np.float32),
        door_type=np.array([0, 1, 2, 0], np.int32),
        reset_keys=rng.integers(0, 2**32, (N, 2), dtype=np.uint32),
        opening=rng.uniform(size=(N, T)).astype(np.float32),
    )


_META = dict(door_types=("push", "pull", "slide"), joint_names=tuple("abcde"),
             joint_low=-np.ones(J), joint_high=np.ones(J), control_dt=0.1,
             env_config={"image_size": H, "camera": {"pos": [0.0, 1.0, 2.0]}})


def _save(directory, **overrides):
    kw = {**_arrays(), **_META, **overrides}
    return dataset_lib.save_dataset(str(directory), **kw)


def test_roundtrip(tmp_path):
    path = _save(tmp_path)
    assert path == str(tmp_path / "demos.npz")
    ds = dataset_lib.load_dataset(str(tmp_path))
    ref = _arrays()
    for name, value in ref.items():
        np.testing.assert_array_equal(getattr(ds, name), value)
        assert getattr(ds, name).dtype == value.dtype
    assert (ds.num_demos, ds.num_steps, ds.num_joints) == (N, T, J)
    assert ds.door_types == ("push", "pull", "slide")
    np.testing.assert_array_equal(ds.joint_high, np.ones(J, np.float32))
    assert ds.meta["control_dt"] == 0.1 and ds.meta["image_size"] == H
    assert ds.meta["env_config"]["camera"]["pos"] == [0.0, 1.0, 2.0]
    human = json.load(open(tmp_path / "meta.json"))
    assert human["format_version"] == dataset_lib.FORMAT_VERSION and human["num_demos"] == N
    assert sorted(os.listdir(tmp_path)) == ["demos.npz", "meta.json"]  # no temp files left


def test_overwrite_is_atomic_replacement(tmp_path):
    _save(tmp_path)
    _save(tmp_path, door_type=np.array([2, 2, 2, 2], np.int32))
    assert np.all(dataset_lib.load_dataset(str(tmp_path)).door_type == 2)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="make_demos"):
        dataset_lib.load_dataset(str(tmp_path))
    with pytest.raises(FileNotFoundError):
        dataset_lib.load_dataset(str(tmp_path / "nope.npz"))


def test_truncated_file(tmp_path):
    path = _save(tmp_path)
    data = open(path, "rb").read()
    open(path, "wb").write(data[: len(data) // 2])
    with pytest.raises(ValueError, match="corrupt or truncated") as e:
        dataset_lib.load_dataset(path)
    assert "\n" not in str(e.value)


def test_garbage_file(tmp_path):
    (tmp_path / "demos.npz").write_bytes(b"not a zip file at all")
    with pytest.raises(ValueError, match="corrupt"):
        dataset_lib.load_dataset(str(tmp_path))


def test_inconsistent_arrays_rejected_on_save(tmp_path):
    with pytest.raises(ValueError, match="joints has shape"):
        _save(tmp_path, joints=np.zeros((N, T + 1, J), np.float32))
    with pytest.raises(ValueError, match="door_type outside"):
        _save(tmp_path, door_type=np.array([0, 1, 3, 0], np.int32))
    with pytest.raises(ValueError, match="non-finite"):
        bad = _arrays()["actions"]
        bad[0, 0, 0] = np.nan
        _save(tmp_path, actions=bad)
    assert not os.path.exists(tmp_path / "demos.npz")


def test_tampered_file_rejected_on_load(tmp_path):
    """A file written by something else with the wrong dtype or version is refused."""
    arrays = _arrays()
    meta = json.loads(json.dumps({**{k: list(v) if isinstance(v, (tuple, np.ndarray)) else v
                                     for k, v in _META.items()},
                                  "image_size": H, "format_version": 1}))
    path = tmp_path / "demos.npz"
    np.savez(path, meta=np.array(json.dumps(meta)), **{**arrays, "joints": arrays["joints"]
                                                       .astype(np.float64)})
    with pytest.raises(ValueError, match="joints must be float32"):
        dataset_lib.load_dataset(str(path))
    np.savez(path, meta=np.array(json.dumps({**meta, "format_version": 99})), **arrays)
    with pytest.raises(ValueError, match="format version"):
        dataset_lib.load_dataset(str(path))
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match="missing metadata"):
        dataset_lib.load_dataset(str(path))


def test_fingerprint_tells_same_shaped_datasets_apart(tmp_path):
    a, b = _arrays(0), _arrays(1)
    fa = dataset_lib.fingerprint(a)
    assert len(fa) == 64 and int(fa, 16) >= 0
    assert dataset_lib.fingerprint(b) != fa
    _save(tmp_path)
    assert dataset_lib.fingerprint(dataset_lib.load_dataset(str(tmp_path))) == fa
    # what training sees: float64 joints are cast to float32 as training casts them
    assert dataset_lib.fingerprint({**a, "joints": a["joints"].astype(np.float64)}) == fa
    one_pixel = a["images"].copy()
    one_pixel[0, 0, 0, 0, 0] ^= 1
    assert dataset_lib.fingerprint({**a, "images": one_pixel}) != fa
    assert dataset_lib.fingerprint({**a, "door_type": a["door_type"][::-1]}) != fa
    # the same bytes in another shape are other data
    flat = {**a, "joints": a["joints"].reshape(N, T * J, 1)}
    assert dataset_lib.fingerprint(flat) != fa
