"""experiments.evaluate end to end on a tiny run, and its one-line errors for bad arguments."""
import json

import numpy as np
import pytest

from envs.door import DOOR_TYPES, DoorConfig, DoorEnv
from experiments import evaluate
from fsrnn_jax import api
from fsrnn_jax import cae as C
from fsrnn_jax import foresight as fs
from fsrnn_jax import models as M
from fsrnn_jax import train as T

IMAGE = 16


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A real 2-epoch srnn run on random 16px images with the door world's joint bounds."""
    env = DoorEnv(DoorConfig(image_size=IMAGE))
    rng = np.random.default_rng(0)
    N, TT = 3, 8
    images = rng.integers(0, 256, (N, TT, IMAGE, IMAGE, 3), dtype=np.uint8)
    lo, hi = env.joint_low, env.joint_high
    joints = (lo + (hi - lo) * rng.uniform(0.3, 0.7, (N, TT, env.num_joints))).astype(np.float32)
    meta = {"joint_low": lo.tolist(), "joint_high": hi.tolist(), "door_types": list(DOOR_TYPES),
            "joint_names": list(env.joint_names), "control_dt": env.config.control_dt,
            "env_config": env.config.to_dict()}
    d = tmp_path_factory.mktemp("run")
    api.train_run(str(d), images, joints, meta,
                  M.ModelConfig(model="srnn", hidden=8, foresight=fs.ForesightConfig(n=2, horizon=2)),
                  T.TrainConfig(epochs=2), C.CAEConfig(feature_dim=3, channels=(4, 4)),
                  C.CAETrainConfig(epochs=1, batch_size=8), ckpt_every=1, progress=False)
    return str(d)


def test_all_steps_table_and_json(run_dir, tmp_path, capsys):
    out = tmp_path / "eval.json"
    rc = evaluate.main(["--run", run_dir, "--all-steps", "--episodes-per-type", "1", "--steps",
                        "3", "--out", str(out), "--no-progress"])
    assert rc == 0
    recs = json.loads(out.read_text())
    assert [r["step"] for r in recs] == api.list_steps(run_dir) == [0, 1, 2]
    for r in recs:
        assert r["model"] == "srnn" and r["episodes"]["all"] == 3
        assert set(r["success"]) == {"push", "pull", "slide", "all"}
        assert all(0.0 <= lo <= r["success"][k] <= hi <= 1.0 for k, (lo, hi) in r["ci95"].items())
    table = capsys.readouterr().out
    assert "push" in table and "slide" in table and "srnn" in table


@pytest.mark.parametrize("args, message", [
    (["--run", "/nonexistent/run"], "does not exist"),
    (["--step", "7"], "has no checkpoint 7"),
    (["--episodes-per-type", "0"], "must be positive"),
])
def test_bad_arguments_give_one_line_errors(run_dir, capsys, args, message):
    argv = args if args[0] == "--run" else ["--run", run_dir, *args]
    assert evaluate.main(argv + ["--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
