"""Bad inputs to experiments.train and experiments.make_demos: exit code (2 bad usage, 1 failure
at run time), one line on stderr naming the file and what is wrong, and nothing lost."""
import hashlib
import json
import os
import shutil

import numpy as np
import pytest

from experiments import make_demos, train
from fsrnn_jax import checkpoint, cli
from fsrnn_jax import dataset as dataset_lib

N, TT, H, J = 3, 10, 16, 2
TINY = ["--model", "srnn", "--hidden", "8", "--feature-dim", "3", "--cae-epochs", "1",
        "--no-progress"]


def _arrays(seed):
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, TT)
    joints = np.stack([np.stack([np.sin(3 * t + i + seed), 2 * t - 1], -1) for i in range(N)])
    return dict(images=rng.integers(0, 256, (N, TT, H, H, 3), dtype=np.uint8),
                joints=joints.astype(np.float32), actions=joints.astype(np.float32),
                door_type=np.arange(N, dtype=np.int32) % 2,
                reset_keys=np.zeros((N, 2), np.uint32), opening=np.zeros((N, TT), np.float32))


def _save(d, seed=0):
    return dataset_lib.save_dataset(str(d), **_arrays(seed), door_types=("a", "b"),
                                    joint_names=("j0", "j1"), joint_low=[-1.5, -1.0],
                                    joint_high=[1.5, 1.0], control_dt=0.1, env_config={})


def _digest(root) -> dict:
    """{relative path: sha256} of every file below ``root`` (to show nothing changed)."""
    out = {}
    for r, _, files in os.walk(root):
        for f in files:
            p = os.path.join(r, f)
            out[os.path.relpath(p, root)] = hashlib.sha256(open(p, "rb").read()).hexdigest()
    return out


def _one_line_error(capsys, *parts):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for p in parts:
        assert str(p) in err, (p, err)
    return err


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Dataset A, dataset B (same shapes, other content) and a 3-epoch run on A."""
    root = tmp_path_factory.mktemp("cli")
    _save(root / "a", 0)
    _save(root / "b", 1)
    rc = train.main(["--data", str(root / "a"), "--out", str(root / "run"), "--epochs", "3",
                     "--ckpt-every", "2", *TINY])
    assert rc == 0
    assert checkpoint.list_steps(str(root / "run")) == [0, 2, 3]
    return root


def _copy_run(trained, tmp_path):
    shutil.copytree(trained / "run", tmp_path / "run")
    return tmp_path / "run"


def test_train_prints_what_it_did(trained, tmp_path, capsys):
    run = _copy_run(trained, tmp_path)
    assert train.main(["--data", str(trained / "a"), "--out", str(run), "--epochs", "4",
                       "--ckpt-every", "2", *TINY]) == 0
    out = capsys.readouterr().out
    assert f"training srnn (lstm, hidden 8, seed 0) to epoch 4 on {trained / 'a'}" in out
    assert f"-> {run}" in out and "resumed from epoch 3" in out
    loss = checkpoint.read_jsonl(run / "metrics.jsonl")[-1]["loss"]
    assert f"trained to epoch 4, final loss {loss:.4f}" in out
    assert "Failed to import" not in out


def test_other_data_of_the_same_shape_is_refused(trained, tmp_path, capsys):
    run = _copy_run(trained, tmp_path)
    before = _digest(run)
    assert train.main(["--data", str(trained / "b"), "--out", str(run), "--epochs", "5",
                       *TINY]) == 1
    _one_line_error(capsys, trained / "b", trained / "a", "not the dataset")
    assert _digest(run) == before
    fp = json.loads((run / "config.json").read_text())["data"]["fingerprint"]
    assert fp == dataset_lib.fingerprint(dataset_lib.load_dataset(str(trained / "a")))
    assert fp != dataset_lib.fingerprint(dataset_lib.load_dataset(str(trained / "b")))


# a failed tensorstore read leaves orbax's async callbacks to a closed event loop
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("damage", ["arrays", "item"])
def test_resume_on_a_damaged_checkpoint_writes_nothing(trained, tmp_path, capsys, damage):
    run = _copy_run(trained, tmp_path)
    item = run / "ckpt" / "3" / "default"
    if damage == "item":
        shutil.rmtree(item)
    else:
        for r, _, files in os.walk(item):
            for f in files:
                if os.path.basename(r) == "d":
                    os.remove(os.path.join(r, f))
    before = _digest(run)
    assert train.main(["--data", str(trained / "a"), "--out", str(run), "--epochs", "6",
                       *TINY]) == 1
    _one_line_error(capsys, "checkpoint 3", run / "ckpt" / "3", "earlier checkpoint")
    assert _digest(run) == before  # config.json still says 3 epochs


def _bad_dataset(d, kind):
    d.mkdir()
    path = _save(d)
    if kind == "truncated":
        data = open(path, "rb").read()
        open(path, "wb").write(data[: len(data) // 2])
        return "corrupt or truncated"
    arrays = _arrays(0)
    meta = json.loads(str(np.load(path)["meta"]))
    if kind == "shapes":
        arrays["joints"] = arrays["joints"][:, :-1]
        np.savez(path, meta=np.array(json.dumps(meta)), **arrays)
        return "joints has shape"
    np.savez(path, **arrays)
    return "missing metadata"


@pytest.mark.parametrize("kind", ["truncated", "shapes", "metadata"])
def test_train_on_a_bad_dataset(tmp_path, capsys, kind):
    message = _bad_dataset(tmp_path / "data", kind)
    assert train.main(["--data", str(tmp_path / "data"), "--out", str(tmp_path / "run"),
                       *TINY]) == 1
    _one_line_error(capsys, tmp_path / "data" / "demos.npz", message)
    assert not os.path.exists(tmp_path / "run")


@pytest.mark.parametrize("args, message", [
    (["--ckpt-every", "0"], "--ckpt-every must be >= 1, got 0"),
    (["--epochs", "0"], "--epochs must be >= 1"),
    (["--lr", "0"], "--lr must be positive"),
    (["--batch-size", "-1"], "--batch-size must be >= 0"),
    (["--cae-epochs", "0"], "--cae-epochs must be >= 1"),
])
def test_train_bad_arguments_before_any_work(trained, tmp_path, capsys, args, message):
    assert train.main(["--data", str(trained / "a"), "--out", str(tmp_path / "run"), *TINY,
                       *args]) == 2
    _one_line_error(capsys, message)
    assert not os.path.exists(tmp_path / "run")


def test_train_bad_paths(trained, tmp_path, capsys):
    assert train.main(["--data", str(tmp_path / "nodata"), "--out", str(tmp_path / "run"),
                       *TINY]) == 2
    _one_line_error(capsys, tmp_path / "nodata", "does not exist")
    (tmp_path / "empty").mkdir()
    assert train.main(["--data", str(tmp_path / "empty"), "--out", str(tmp_path / "run"),
                       *TINY]) == 2
    _one_line_error(capsys, tmp_path / "empty", "holds no demos.npz")
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    assert train.main(["--data", str(trained / "a"), "--out", str(tmp_path / "busy"),
                       *TINY]) == 2
    _one_line_error(capsys, tmp_path / "busy", "neither a run directory nor empty")
    assert os.listdir(tmp_path / "busy") == ["notes.txt"]
    assert not os.path.exists(tmp_path / "run")
    with pytest.raises(SystemExit) as e:
        train.main(["--data", "x", "--model", "lstm9", "--out", str(tmp_path / "r2")])
    assert e.value.code == 2
    _one_line_error(capsys, "lstm9")


def test_make_demos_keeps_an_existing_dataset(tmp_path, capsys):
    _save(tmp_path / "demos")
    before = _digest(tmp_path / "demos")
    assert make_demos.main(["--out", str(tmp_path / "demos"), "--per-type", "1",
                            "--image-size", "16"]) == 2
    _one_line_error(capsys, tmp_path / "demos", "already holds a dataset", "--force")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "x.txt").write_text("mine")
    assert make_demos.main(["--out", str(tmp_path / "other"), "--force"]) == 2
    _one_line_error(capsys, tmp_path / "other", "non-empty directory without a dataset")
    assert make_demos.main(["--out", str(tmp_path / "new"), "--per-type", "0"]) == 2
    _one_line_error(capsys, "--per-type must be >= 1")
    assert _digest(tmp_path / "demos") == before
    assert sorted(os.listdir(tmp_path)) == ["demos", "other"]


class _Env:
    """What write_dataset reads of a DoorEnv."""

    class config:  # noqa: N801
        control_dt = 0.1
        image_size = H

        @staticmethod
        def to_dict():
            return {"image_size": H}

    joint_names = ("j0", "j1")
    joint_low = np.array([-1.5, -1.0])
    joint_high = np.array([1.5, 1.0])


def _demos(seed):
    a = _arrays(seed)
    a["door_type"] = np.arange(N, dtype=np.int32)  # one of each type, for the media
    return a


def test_make_demos_replaces_only_a_complete_dataset(tmp_path, monkeypatch):
    out = tmp_path / "demos"
    make_demos.write_dataset(str(out), _demos(0), _Env)
    first = _digest(out)
    assert {"demos.npz", "meta.json", "demos.gif", "contact_sheet.png"} <= set(first)

    def broken(*args, **kw):
        raise OSError("disk full")
    monkeypatch.setattr(make_demos, "write_contact_sheet", broken)
    with pytest.raises(OSError, match="disk full"):
        make_demos.write_dataset(str(out), _demos(1), _Env)
    assert _digest(out) == first and os.listdir(tmp_path) == ["demos"]  # no temp dirs left
    monkeypatch.undo()
    make_demos.write_dataset(str(out), _demos(1), _Env)
    np.testing.assert_array_equal(dataset_lib.load_dataset(str(out)).images, _demos(1)["images"])
    assert os.listdir(tmp_path) == ["demos"]
    umask = os.umask(0)
    os.umask(umask)
    assert oct(os.stat(out).st_mode & 0o777) == oct(0o777 & ~umask)  # as os.mkdir makes it


def test_recorded_command_is_the_command_a_shell_takes_back():
    """Run records (RESULTS.md, BENCHMARKS.md) name the command: an argument with a space is
    quoted, so pasting the line runs the same thing."""
    import shlex
    argv = ["--label", "camera casters", "--batches", "1,16", "--out", "B.md"]
    line = cli.command_line("benchmarks", argv)
    assert line == "python -m benchmarks --label 'camera casters' --batches 1,16 --out B.md"
    assert shlex.split(line) == ["python", "-m", "benchmarks", *argv]
    assert cli.command_line("experiments.reproduce", []) == "python -m experiments.reproduce"
