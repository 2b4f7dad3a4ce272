"""Bad inputs to the command-line programs: exit code (2 bad usage, 1 failure at run time), one
line on stderr naming the file and what is wrong, and nothing lost: damaged checkpoints, torn
metrics lines, outputs that would overwrite inputs, --force that keeps other files."""
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys

import jax
import numpy as np
import pytest

from experiments import evaluate, make_demos, train
from fsrnn_jax import checkpoint, cli, jsonl
from fsrnn_jax import dataset as dataset_lib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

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
    loss = jsonl.read(run / "metrics.jsonl")[-1]["loss"]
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


def _flip_byte(path):
    with open(path, "r+b") as f:
        f.seek(os.path.getsize(path) // 2)
        b = f.read(1)
        f.seek(-1, os.SEEK_CUR)
        f.write(bytes([b[0] ^ 0xFF]))


def _largest_array_file(item):
    files = [os.path.join(r, f) for r, _, fs in os.walk(item) for f in fs
             if os.path.basename(r) == "d"]
    return max(files, key=os.path.getsize)


@pytest.mark.parametrize("damage", ["flip", "arrays", "item"])
def test_resume_on_a_damaged_checkpoint_writes_nothing(trained, tmp_path, capsys, damage):
    run = _copy_run(trained, tmp_path)
    item = run / "ckpt" / "3" / "default"
    if damage == "item":
        shutil.rmtree(item)
    elif damage == "flip":
        _flip_byte(_largest_array_file(item))
    else:
        for r, _, files in os.walk(item):
            for f in files:
                if os.path.basename(r) == "d":
                    os.remove(os.path.join(r, f))
    before = _digest(run)
    assert train.main(["--data", str(trained / "a"), "--out", str(run), "--epochs", "6",
                       *TINY]) == 1
    _one_line_error(capsys, "checkpoint 3", run / "ckpt" / "3",
                    "the last verified checkpoint is 2", "--resume-from 2")
    assert _digest(run) == before  # config.json still says 3 epochs


def _metrics(run):
    return [{k: v for k, v in r.items() if k != "time"}
            for r in jsonl.read(run / "metrics.jsonl")]


def _state_files(run, step):
    """The arrays of a checkpoint, as restored (bitwise comparison)."""
    st = checkpoint.restore_state(str(run), step)
    return [np.asarray(x) for x in jax.tree_util.tree_leaves((st.params, st.opt_state))]


@pytest.fixture(scope="module")
def uninterrupted(trained, tmp_path_factory):
    """The run trained to epoch 4 in one go, from scratch."""
    run = tmp_path_factory.mktemp("ref") / "run"
    assert train.main(["--data", str(trained / "a"), "--out", str(run), "--epochs", "4",
                       "--ckpt-every", "2", *TINY]) == 0
    assert checkpoint.list_steps(str(run)) == [0, 2, 4]
    return run


def _assert_same_run(run, ref):
    """Same metrics (but wall times) and a bitwise equal final checkpoint."""
    assert _metrics(run) == _metrics(ref)
    for a, b in zip(_state_files(run, 4), _state_files(ref, 4), strict=True):
        np.testing.assert_array_equal(a, b)


def test_resume_from_the_last_verified_checkpoint(trained, uninterrupted, tmp_path, capsys):
    run = _copy_run(trained, tmp_path)
    _flip_byte(_largest_array_file(run / "ckpt" / "3" / "default"))
    damaged = _digest(run / "ckpt" / "3")
    args = ["--data", str(trained / "a"), "--out", str(run), "--epochs", "4", "--ckpt-every",
            "2", *TINY]
    assert train.main(args) == 1
    capsys.readouterr()
    assert train.main(args + ["--resume-from", "3"]) == 1  # the damaged one itself: refused
    _one_line_error(capsys, "checkpoint 3", "damaged")
    assert train.main(args + ["--resume-from", "2"]) == 0
    out = capsys.readouterr().out
    aside = run / checkpoint.SET_ASIDE
    assert "resumed from epoch 2" in out and f"checkpoints [3] moved to {aside}" in out
    assert _digest(aside / "3") == damaged  # kept, not deleted
    assert checkpoint.list_steps(str(run)) == [0, 2, 4]
    _assert_same_run(run, uninterrupted)
    assert train.main(args + ["--resume-from", "7"]) == 2
    _one_line_error(capsys, "--resume-from 7", "has no such checkpoint")


def test_resume_after_a_writer_killed_mid_line(trained, uninterrupted, tmp_path, capsys):
    """A process appending to metrics.jsonl is killed with half a line written: the resume
    drops that line (saying so once) and ends where an uninterrupted run ends."""
    run = _copy_run(trained, tmp_path)
    line = json.dumps({"epoch": 4, "loss": 0.123456789, "time": 1.0}) + "\n"
    writer = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\n"
         "f = open(sys.argv[1], 'a')\n"
         "f.write(sys.argv[2][: len(sys.argv[2]) // 2]); f.flush()\n"
         "print('written', flush=True); time.sleep(60)\n",
         str(run / "metrics.jsonl"), line], stdout=subprocess.PIPE, text=True)
    assert writer.stdout.readline().strip() == "written"
    writer.send_signal(signal.SIGKILL)
    writer.wait()
    torn = (run / "metrics.jsonl").read_text()
    assert not torn.endswith("\n") and torn.endswith(line[: len(line) // 2])
    assert train.main(["--data", str(trained / "a"), "--out", str(run), "--epochs", "4",
                       "--ckpt-every", "2", *TINY]) == 0
    out = capsys.readouterr().out
    assert out.count("torn last line") == 1 and str(run / "metrics.jsonl") in out
    assert checkpoint.list_steps(str(run)) == [0, 2, 3, 4]
    _assert_same_run(run, uninterrupted)


def test_evaluate_refuses_a_damaged_checkpoint_in_one_line(trained, tmp_path):
    """In a fresh process, as a user runs it: exit 1, one line on stderr, no traceback (from
    the main thread or the checkpoint reader's), nothing on stdout."""
    run = _copy_run(trained, tmp_path)
    _flip_byte(_largest_array_file(run / "ckpt" / "3" / "default"))
    p = subprocess.run([sys.executable, "-m", "experiments.evaluate", "--run", str(run),
                        "--no-progress"], cwd=ROOT, capture_output=True, text=True,
                       env=dict(os.environ, JAX_PLATFORMS="cpu"))
    assert p.returncode == 1, p.stderr
    assert p.stdout == "" and len(p.stderr.strip().splitlines()) == 1, p.stderr
    for part in ("checkpoint 3", str(run / "ckpt" / "3"), "damaged", "--step 2"):
        assert part in p.stderr, (part, p.stderr)


@pytest.mark.parametrize("target, option", [
    ("config.json", "--out"), ("metrics.jsonl", "--out"), ("ckpt/3/x.json", "--out"),
    ("cae", "--video"), (".", "--out")])
def test_evaluate_refuses_an_output_that_is_a_run_file(trained, tmp_path, capsys, target,
                                                        option):
    run = _copy_run(trained, tmp_path)
    before = _digest(run)
    assert evaluate.main(["--run", str(run), option, str(run / target), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and option in err, err
    assert _digest(run) == before
    assert checkpoint.read_config(str(run)).train.epochs == 3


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


def test_make_demos_force_replaces_only_the_dataset_files(tmp_path):
    out = tmp_path / "demos"
    make_demos.write_dataset(str(out), _demos(0), _Env)
    (out / "notes.txt").write_text("mine")
    (out / "other_run").mkdir()
    (out / "other_run" / "results.json").write_text("{}")
    make_demos.check_out(str(out), force=True)  # a dataset plus other files: --force may
    make_demos.write_dataset(str(out), _demos(1), _Env)
    np.testing.assert_array_equal(dataset_lib.load_dataset(str(out)).images, _demos(1)["images"])
    assert (out / "notes.txt").read_text() == "mine"
    assert (out / "other_run" / "results.json").read_text() == "{}"
    assert sorted(os.listdir(out)) == sorted([*make_demos.DATASET_FILES, "notes.txt",
                                              "other_run"])
    assert os.listdir(tmp_path) == ["demos"]  # no temporary directory left


def test_premise_help_and_bad_conditions(capsys):
    from experiments import premise
    with pytest.raises(SystemExit) as e:
        premise.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: python -m experiments.premise")
    assert "(default: .jax_cache)" in " ".join(out.split())
    assert premise.main(["--conditions", "default,nope", "--out", "x", "--work", "y"]) == 2
    _one_line_error(capsys, "--conditions", "nope")
    assert not os.path.exists("x") and not os.path.exists("y")


def test_reproduce_refuses_results_inside_its_work_directory(tmp_path, capsys):
    from experiments import reproduce
    assert reproduce.main(["--tiny", "--out", str(tmp_path / "w" / "out"), "--work",
                           str(tmp_path / "w"), "--no-progress"]) == 2
    _one_line_error(capsys, "--out", "lies inside", tmp_path / "w")
    assert os.listdir(tmp_path) == []
    assert reproduce.main(["--tiny", "--out", str(tmp_path / "o"), "--work", str(tmp_path / "k"),
                           "--compile-workers", "-1", "--no-progress"]) == 2
    _one_line_error(capsys, "--compile-workers", ">= 0", "-1")
    assert os.listdir(tmp_path) == []


def test_check_outputs_by_hand(tmp_path):
    run = tmp_path / "run"
    (run / "ckpt").mkdir(parents=True)
    (run / "config.json").write_text("{}")
    (tmp_path / "link").symlink_to(run)
    inputs = [str(run / "config.json"), str(run / "ckpt")]
    ok = {"--out": [str(run / "eval.json"), str(tmp_path / "elsewhere" / "x.json"),
                    str(tmp_path / "run2" / "config.json")]}
    cli.check_outputs(ok, inputs)  # beside the inputs, not on them: fine
    for out, how in [(run / "config.json", "is an input"),
                     (tmp_path / "link" / "config.json", "is an input"),  # through a symlink
                     (run / "ckpt" / "3" / "x.json", "lies inside"),
                     (run, "would hold"), (tmp_path, "would hold")]:
        with pytest.raises(cli.UsageError, match=how) as e:
            cli.check_outputs({"--out": [str(out)]}, inputs)
        assert str(e.value).startswith(f"--out {out} ")


def test_comma_separated_names_by_hand():
    """One check for every command's comma-separated choices: empty items dropped, the names
    not allowed (or that none was given) in one line."""
    allowed = ("fused", "study", "repeat")
    assert cli.names("study,,fused,", allowed, "--sections") == ["study", "fused"]
    for text, message in (("study,fast,slow", "--sections: fast, slow; choose from fused, "
                           "study, repeat"), (",", "--sections: none given; choose from")):
        with pytest.raises(cli.UsageError) as e:
            cli.names(text, allowed, "--sections")
        assert str(e.value).startswith(message)


def test_recorded_command_is_the_command_a_shell_takes_back():
    """Run records (RESULTS.md, BENCHMARKS.md) name the command: an argument with a space is
    quoted, so pasting the line runs the same thing."""
    import shlex
    argv = ["--label", "camera casters", "--batches", "1,16", "--out", "B.md"]
    line = cli.command_line("benchmarks", argv)
    assert line == "python -m benchmarks --label 'camera casters' --batches 1,16 --out B.md"
    assert shlex.split(line) == ["python", "-m", "benchmarks", *argv]
    assert cli.command_line("experiments.reproduce", []) == "python -m experiments.reproduce"
