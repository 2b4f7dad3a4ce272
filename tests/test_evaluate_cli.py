"""experiments.evaluate end to end: a trained run, a stacked run written with the public
checkpoint functions (as the reproduction writes them), directory search, and the one-line
errors and exit codes for bad arguments and damaged files."""
import dataclasses
import json
import os
import shutil

import jax
import numpy as np
import pytest
from conftest_env import IMAGE_SIZE, small_env

from envs.door import DOOR_TYPES
from experiments import evaluate
from fsrnn_jax import api, checkpoint, foresight, models
from fsrnn_jax import cae as cae_lib
from fsrnn_jax import train as train_lib
from fsrnn_jax.normalize import JointNormalizer

MODEL = models.ModelConfig(model="srnn", hidden=8, foresight=foresight.ForesightConfig(n=2,
                                                                                     horizon=2))
CAE = cae_lib.CAEConfig(feature_dim=3, channels=(4, 4))
SEEDS = (0, 3)
FAST = ["--episodes-per-type", "1", "--steps", "3", "--no-progress"]


def _meta(env):
    return {"joint_low": env.joint_low.tolist(), "joint_high": env.joint_high.tolist(),
            "door_types": list(DOOR_TYPES), "joint_names": list(env.joint_names),
            "control_dt": env.config.control_dt, "env_config": env.config.to_dict()}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A real 2-epoch srnn run on random 16px images with the door world's joint bounds."""
    env = small_env()
    rng = np.random.default_rng(0)
    n, t = 3, 8
    images = rng.integers(0, 256, (n, t, IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
    lo, hi = env.joint_low, env.joint_high
    joints = (lo + (hi - lo) * rng.uniform(0.3, 0.7, (n, t, env.num_joints))).astype(np.float32)
    d = tmp_path_factory.mktemp("run")
    api.train_run(str(d), images, joints, _meta(env), MODEL, train_lib.TrainConfig(epochs=2),
                  CAE, cae_lib.CAETrainConfig(epochs=1, batch_size=8), ckpt_every=1,
                  progress=False)
    return str(d)


def _member_states(rc, seeds):
    return [train_lib.init_train_state(rc.model, dataclasses.replace(rc.train, seed=s))
            for s in seeds]


@pytest.fixture(scope="module")
def work_dir(tmp_path_factory):
    """WORK/models/set0/srnn: 2 members stacked (seeds 0 and 3), written with write_config,
    save_cae and save_state only; WORK/models/set0/single: member 1's params as a single run."""
    env = small_env()
    work = tmp_path_factory.mktemp("work")
    cae_cfg = dataclasses.replace(CAE, image_size=IMAGE_SIZE)
    rc = checkpoint.RunConfig(
        dataclasses.replace(MODEL, input_dim=env.num_joints + CAE.feature_dim,
                            joint_dim=env.num_joints),
        train_lib.TrainConfig(epochs=1), cae_cfg, cae_lib.CAETrainConfig(epochs=1),
        JointNormalizer.from_bounds(env.joint_low, env.joint_high),
        {"joint_dim": env.num_joints, "image_size": IMAGE_SIZE,
         "feature_dim": CAE.feature_dim, "env_config": env.config.to_dict()}, SEEDS)
    cae_params = cae_lib.init_params(jax.random.PRNGKey(5), cae_cfg)
    members = _member_states(rc, SEEDS)
    stacked = train_lib.TrainState(
        jax.tree_util.tree_map(lambda *xs: np.stack(xs), *[m.params for m in members]),
        jax.tree_util.tree_map(lambda *xs: np.stack(xs), *[m.opt_state for m in members]), 1)
    stacked_dir = str(work / "models" / "set0" / "srnn")
    checkpoint.write_config(stacked_dir, rc)
    checkpoint.save_cae(stacked_dir, cae_params)
    checkpoint.save_state(stacked_dir, stacked)
    single_dir = str(work / "models" / "set0" / "single")
    checkpoint.write_config(single_dir, dataclasses.replace(
        rc, seeds=None, train=dataclasses.replace(rc.train, seed=SEEDS[1])))
    checkpoint.save_cae(single_dir, cae_params)
    checkpoint.save_state(single_dir, dataclasses.replace(members[1], epoch=1))
    return work


def test_all_steps_table_and_json(run_dir, tmp_path, capsys):
    out = tmp_path / "eval.json"
    rc = evaluate.main(["--run", run_dir, "--all-steps", "--out", str(out), *FAST])
    assert rc == 0
    recs = json.loads(out.read_text())
    assert [r["step"] for r in recs] == api.list_steps(run_dir) == [0, 1, 2]
    for r in recs:
        assert r["model"] == "srnn" and r["episodes"]["all"] == 3 and r["member"] == 0
        assert set(r["success"]) == {"push", "pull", "slide", "all"}
        assert all(0.0 <= lo <= r["success"][k] <= hi <= 1.0 for k, (lo, hi) in r["ci95"].items())
    table = capsys.readouterr().out
    assert "push" in table and "slide" in table and "srnn" in table
    assert "Wilson 95% interval" in table
    assert "Failed to import" not in table


def _rows(table):
    return [line.split() for line in table.splitlines()[2:] if line.startswith("models/set0/")]


def test_stacked_run_rows_per_member_and_pooled(work_dir, tmp_path, capsys):
    out = tmp_path / "eval.json"
    assert evaluate.main(["--run", str(work_dir), "--out", str(out), *FAST]) == 0
    table = capsys.readouterr().out
    recs = json.loads(out.read_text())
    srnn = [r for r in recs if r["run"] == "models/set0/srnn"]
    single = [r for r in recs if r["run"] == "models/set0/single"]
    assert [(r["member"], r["train_seed"]) for r in srnn] == [(0, 0), (1, 3), ("pooled", None)]
    assert [(r["member"], r["train_seed"]) for r in single] == [(0, 3)]
    # member 1 of the stack is the very model of the single run: same episodes, same actions
    _, raw = evaluate.evaluate_run(os.path.join(work_dir, "models", "set0", "srnn"), None, 1,
                                   0, 3, False, keep=("action",))
    _, raw1 = evaluate.evaluate_run(os.path.join(work_dir, "models", "set0", "single"), None,
                                    1, 0, 3, False, keep=("action",))
    assert sorted(raw) == [(1, 0), (1, 1)] and sorted(raw1) == [(1, 0)]
    np.testing.assert_array_equal(raw[(1, 1)]["action"], raw1[(1, 0)]["action"])
    assert np.abs(raw[(1, 0)]["action"] - raw[(1, 1)]["action"]).max() > 1e-4
    # pooled = both members' episodes together (hand-computed from the member rows)
    pooled = srnn[2]
    for k in ("push", "pull", "slide", "all"):
        assert pooled["episodes"][k] == srnn[0]["episodes"][k] + srnn[1]["episodes"][k]
        assert pooled["success"][k] == pytest.approx(
            (srnn[0]["success"][k] + srnn[1]["success"][k]) / 2)
        assert pooled["final_opening"][k] == pytest.approx(
            (srnn[0]["final_opening"][k] + srnn[1]["final_opening"][k]) / 2)
    rows = _rows(table)
    assert [(r[0], r[2]) for r in rows] == [
        ("models/set0/single", "3"), ("models/set0/srnn", "0"), ("models/set0/srnn", "3"),
        ("models/set0/srnn", "pooled")]
    # the run directory itself, and --select from the parent
    assert evaluate.main(["--run", os.path.join(work_dir, "models", "set0", "srnn"), *FAST]) == 0
    assert len([ln for ln in capsys.readouterr().out.splitlines() if " srnn " in ln]) == 3
    assert evaluate.main(["--run", str(work_dir), "--select", "*/srnn", *FAST]) == 0
    assert [r[2] for r in _rows(capsys.readouterr().out)] == ["0", "3", "pooled"]


def test_video_of_a_member_shows_progress(work_dir, tmp_path, capsys):
    run = os.path.join(work_dir, "models", "set0", "srnn")
    rc = evaluate.main(["--run", run, "--episodes-per-type", "1", "--steps", "3", "--video",
                        str(tmp_path / "gifs"), "--videos-per-type", "1", "--video-member", "1"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "videos: running 3 recorded episodes" in out and "wrote 3 GIFs" in out
    assert sorted(os.listdir(tmp_path / "gifs")) == [
        f"srnn_seed3_step1_{t}_0.gif" for t in sorted(DOOR_TYPES)]


@pytest.mark.parametrize("args, message", [
    (["--run", "/nonexistent/run"], "--run /nonexistent/run does not exist"),
    (["--step", "7"], "has no checkpoint 7"),
    (["--episodes-per-type", "0"], "must be positive"),
    (["--steps", "-1"], "--steps must be positive"),
    (["--select", "nothing*"], "is a run directory itself"),
    (["--video", "v", "--video-member", "2"], "has 1 member"),
])
def test_bad_arguments_give_one_line_errors(run_dir, capsys, args, message):
    argv = args if args[0] == "--run" else ["--run", run_dir, *args]
    assert evaluate.main(argv + ["--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err


def test_directory_without_runs_and_unknown_option(work_dir, tmp_path, capsys):
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    assert evaluate.main(["--run", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err.strip()
    assert "holds none" in err and len(err.splitlines()) == 1
    assert evaluate.main(["--run", str(work_dir), "--select", "nothing*"]) == 2
    err = capsys.readouterr().err.strip()
    assert "no run below" in err and "matches --select nothing*" in err
    with pytest.raises(SystemExit) as e:
        evaluate.main(["--run", str(tmp_path), "--bogus"])
    assert e.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


# a failed tensorstore read leaves orbax's async callbacks to a closed event loop
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("damage", ["arrays", "item", "cae"])
def test_damaged_checkpoint_fails_with_one_line(work_dir, tmp_path, capsys, damage):
    run = tmp_path / "srnn"
    shutil.copytree(os.path.join(work_dir, "models", "set0", "srnn"), run)
    target = {"arrays": run / "ckpt" / "1" / "default", "item": run / "ckpt" / "1" / "default",
              "cae": run / "cae"}[damage]
    if damage == "item":
        shutil.rmtree(target)
    else:
        for root, _, files in os.walk(target):
            for f in files:
                if os.path.basename(root) == "d":
                    os.remove(os.path.join(root, f))
    before = sorted(os.listdir(run))
    assert evaluate.main(["--run", str(run), *FAST]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(run) in err, err
    assert ("CAE checkpoint" if damage == "cae" else "checkpoint 1") in err
    assert sorted(os.listdir(run)) == before


def test_camera_free_world_trains_and_evaluates_from_the_command_line(tmp_path, capsys):
    """make_demos --world junction -> train (no CAE: the joints alone) -> evaluate in the
    junction world, each from its command line."""
    from experiments import make_demos, train
    data, run = tmp_path / "demos", tmp_path / "run"
    assert make_demos.main(["--world", "junction", "--out", str(data), "--per-type", "2"]) == 0
    assert train.main(["--data", str(data), "--model", "srnn", "--out", str(run), "--epochs",
                       "3", "--hidden", "8", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "no camera, joints only" in out
    rc = checkpoint.read_config(str(run))
    assert rc.cae is None and rc.model.input_dim == rc.model.joint_dim == 4
    assert rc.data["world"] == "junction" and not os.path.exists(run / "cae")
    assert evaluate.main(["--run", str(run)] + FAST) == 0
    table = capsys.readouterr().out
    assert all(t in table for t in ("left", "straight", "right")), table
    # a rerun resumes the camera-free run as it does a door world's
    assert train.main(["--data", str(data), "--model", "srnn", "--out", str(run), "--epochs",
                       "4", "--hidden", "8", "--no-progress"]) == 0
    assert "resumed from epoch 3" in capsys.readouterr().out
    # a camera-free run that names no world is refused in one line, not run in the door world
    cfg = json.loads((run / "config.json").read_text())
    del cfg["data"]["world"]
    (run / "config.json").write_text(json.dumps(cfg))
    assert evaluate.main(["--run", str(run)] + FAST) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "names no world" in err[0], err
