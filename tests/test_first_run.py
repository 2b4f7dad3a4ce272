"""experiments.first_run on the notebooks' tiny sizes, and the quickstart helpers it prints with.

The table is checked against Wilson intervals worked out by hand, the episode choice against
hand-made records; the tiny run checks the printed lines, the files and their agreement.
"""
from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import pytest
from PIL import Image, ImageSequence

from envs.door import DOOR_TYPES
from experiments import first_run
from fsrnn_jax import cli, closed_loop, quickstart

TINY = quickstart.TINY  # the quickstart notebook's config: its programs are shared


def _record(success, door_type):
    success = np.asarray(success, np.float32)
    return {"final_success": success, "door_type": np.asarray(door_type, np.int32),
            "opening": np.stack([np.zeros_like(success), success], 1)}


def test_success_table_cells_are_hand_computed_wilson_intervals():
    # push 1/2, pull 0/2, slide 2/2 -> all 3/6; Wilson 95% by hand (z = 1.95996):
    # 0/2 -> [0, z^2/(2+z^2)] = [0, 0.6576]; 1/2 -> 0.5 -/+ 0.4055; 2/2 -> [0.3424, 1];
    # 3/6 -> 0.5 -/+ 0.3124
    rec = _record([1, 0, 0, 0, 1, 1], [0, 0, 1, 1, 2, 2])
    table = quickstart.success_table({"fsrnn": closed_loop.summarize(rec, DOOR_TYPES)})
    head, cols, row = table.splitlines()
    assert "Wilson 95% interval" in head and "successes/episodes" in head
    assert cols.split() == ["model", "push", "pull", "slide", "all"]
    assert row.split("  ")[0] == "fsrnn"
    cells = [c.strip() for c in row[len("fsrnn"):].split("  ") if c.strip()]
    assert cells == ["0.50 (1/2) [0.09, 0.91]", "0.00 (0/2) [0.00, 0.66]",
                     "1.00 (2/2) [0.34, 1.00]", "0.50 (3/6) [0.19, 0.81]"]


def test_pick_prefers_a_failure_on_the_successful_door_type():
    outs = {"fsrnn": _record([0, 0, 0, 1, 0, 1], [0, 0, 1, 1, 2, 2]),
            "rnn": _record([1, 1, 1, 1, 1, 1], [0, 0, 1, 1, 2, 2])}
    # fsrnn comes first and has a success (episode 3, pull); its pull failure is episode 2
    assert quickstart.pick_success_and_failure(outs) == [("fsrnn", 3), ("fsrnn", 2)]


def test_pick_falls_back_to_another_type_then_another_model():
    # rnn's only success is on slide, where it never fails: its first failure (push) instead
    outs = {"rnn": _record([0, 0, 0, 0, 1, 1], [0, 0, 1, 1, 2, 2]),
            "fsrnn": _record([1, 1, 1, 1, 1, 0], [0, 0, 1, 1, 2, 2])}
    assert quickstart.pick_success_and_failure(outs) == [("rnn", 4), ("rnn", 0)]
    # a model that never fails is paired with the next model's first failure
    outs = {"fsrnn": _record([1, 1, 1, 1, 1, 1], [0, 0, 1, 1, 2, 2]),
            "rnn": _record([1, 1, 0, 1, 1, 1], [0, 0, 1, 1, 2, 2])}
    assert quickstart.pick_success_and_failure(outs) == [("fsrnn", 0), ("rnn", 2)]
    # no success anywhere: the first episode of each model
    outs = {"rnn": _record([0, 0, 0], [0, 1, 2]), "fsrnn": _record([0, 0, 0], [0, 1, 2])}
    assert quickstart.pick_success_and_failure(outs) == [("rnn", 0), ("fsrnn", 0)]


def test_with_seed_sets_every_random_draw():
    cfg = first_run.with_seed(TINY, 7)
    assert (cfg.demo_seed, cfg.eval_seed, cfg.cae_train.seed, cfg.train.seed) == (7, 7, 7, 7)
    assert dataclasses.replace(cfg, demo_seed=0, eval_seed=0, cae_train=TINY.cae_train,
                               train=TINY.train) == TINY


def test_non_empty_out_is_refused_before_any_work(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "mine.txt").write_text("keep me")
    assert first_run.main(["--out", str(out), "--no-progress"]) == cli.EXIT_USAGE
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(out) in err and "--force" in err
    assert os.listdir(out) == ["mine.txt"] and (out / "mine.txt").read_text() == "keep me"
    first_run.check_out(str(out), force=True)  # --force lets it through
    a_file = tmp_path / "file"
    a_file.write_text("x")
    assert first_run.main(["--out", str(a_file)]) == cli.EXIT_USAGE
    assert "is a file" in capsys.readouterr().err and a_file.read_text() == "x"


def test_tiny_run_prints_and_writes_the_table_results_and_gif(tmp_path, capsys):
    out = str(tmp_path / "first")
    record = first_run.run(TINY, out, seed=0, progress=False)
    printed = capsys.readouterr().out
    assert sorted(os.listdir(out)) == sorted(first_run.FILES.values())

    # what was trained, in the printed summary
    assert "demos: 6 (2 per door type) x 64 steps, all opened" in printed
    assert "CAE: 4 image features, 2 epochs, reconstruction MSE" in printed
    assert "rnn: LSTM 16 units, 20 epochs, final training loss" in printed
    assert "fsrnn: LSTM 16 units, foresight n=4 T=3, 20 epochs" in printed
    assert "3 episodes per model (1 per door type, 40 control steps each" in printed

    # the table: printed as written, one row per model, counts agree with results.json
    with open(os.path.join(out, "success.txt")) as f:
        table = f.read().rstrip("\n")
    assert table in printed
    with open(os.path.join(out, "results.json")) as f:
        saved = json.load(f)
    assert saved["success"] == json.loads(json.dumps(record["success"]))
    rows = table.splitlines()[2:]
    assert [r.split()[0] for r in rows] == ["rnn", "fsrnn"]
    for row, m in zip(rows, ["rnn", "fsrnn"], strict=True):
        s = saved["success"][m]
        assert s["episodes"] == {"push": 1, "pull": 1, "slide": 1, "all": 3}
        ks = [round(s["success"][d]) for d in DOOR_TYPES]
        assert round(s["success"]["all"] * 3) == sum(ks)
        counts = [c.strip("()") for c in row.split() if c.startswith("(")]
        assert counts == [f"{k}/1" for k in ks] + [f"{sum(ks)}/3"]
    assert saved["config"]["train"]["epochs"] == 20 and saved["seed"] == 0

    # the GIF: two episodes side by side, a control step (0.1 s) a frame (the writer merges
    # repeated frames into one of longer duration), named in the output
    gif = os.path.join(out, "success_and_failure.gif")
    with Image.open(gif) as im:
        durations = [f.info["duration"] for f in ImageSequence.Iterator(im)]
        width, height = im.size
    assert sum(durations) == pytest.approx(TINY.eval_steps * 100)
    assert width > 2 * height - 2 * 20  # two square panels under their captions
    shown = saved["gif_episodes"]
    assert len(shown) == 2 and {e["model"] for e in shown} <= {"rnn", "fsrnn"}
    assert f"GIF: {gif} (left: {shown[0]['model']} {shown[0]['door_type']} " \
           f"#{shown[0]['episode']}: {shown[0]['outcome']}" in printed
    assert "wall time" in printed.splitlines()[-1]

    # a second run into the same directory is refused, the files kept
    before = {n: os.path.getmtime(os.path.join(out, n)) for n in os.listdir(out)}
    with pytest.raises(cli.UsageError, match="--force"):
        first_run.run(TINY, out, seed=0, progress=False)
    assert {n: os.path.getmtime(os.path.join(out, n)) for n in os.listdir(out)} == before


# ----------------------------------------------------------------------------- the spread command

def _fake_first_run(calls):
    """Stands in for first_run.run: rnn opens seed s's first s doors of 6 (push, push, pull,
    pull, slide, slide), fsrnn opens all but one; writes results.json as first_run does."""
    def fake(cfg, out, seed, progress=True, force=False, command=""):
        calls.append(seed)
        types = [0, 0, 1, 1, 2, 2]
        rnn = [1.0 if i < seed else 0.0 for i in range(6)]
        fsrnn = [0.0] + [1.0] * 5
        rec = {"seed": seed, "models": ["rnn", "fsrnn"],
               "config": dataclasses.asdict(first_run.with_seed(cfg, seed)),
               "success": {m: closed_loop.summarize(_record(v, types), DOOR_TYPES)
                           for m, v in (("rnn", rnn), ("fsrnn", fsrnn))}}
        os.makedirs(out, exist_ok=True)
        with open(os.path.join(out, "results.json"), "w") as f:
            json.dump(rec, f, default=str)
        return json.loads(json.dumps(rec, default=str))
    return fake


def test_spread_table_resume_and_readme_block(tmp_path, monkeypatch, capsys):
    from experiments import first_run_spread as spread
    calls = []
    monkeypatch.setattr(first_run, "run", _fake_first_run(calls))
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{spread.BEGIN}\nold table\n{spread.END}\nrest\n")
    out, work = tmp_path / "out", tmp_path / "work"
    res = spread.run(TINY, [0, 2, 3], str(out), str(work), str(readme), progress=False)
    assert calls == [0, 2, 3]
    # rnn over all door types: 0/6, 2/6, 3/6 -> median 2/6, range 0-0.5; fsrnn 5/6 each
    assert res["models"]["rnn"]["all"] == pytest.approx({"median": 2 / 6, "min": 0.0,
                                                         "max": 0.5})
    assert res["models"]["fsrnn"]["all"] == pytest.approx({"median": 5 / 6, "min": 5 / 6,
                                                           "max": 5 / 6})
    table = (out / "SPREAD.md").read_text()
    assert "| 2 | rnn | 1.00 | 0.00 | 0.00 | **0.33** (2/6) [0.10, 0.70] |" in table
    assert "| 3 | fsrnn | 0.50 | 1.00 | 1.00 | **0.83** (5/6) [0.44, 0.97] |" in table
    assert "across seeds 0, 2, 3 (3 seeds): rnn median 0.33, range 0.00-0.50; fsrnn " \
           "median 0.83, range 0.83-0.83" in table
    text = readme.read_text()
    assert text.startswith(f"intro\n{spread.BEGIN}\n| seed | model |")
    assert text.endswith(f"![The spread over seeds](out/spread.png)\n{spread.END}\nrest\n")
    assert "old table" not in text
    assert (out / "spread.png").stat().st_size > 0
    assert json.loads((out / "spread.json").read_text())["seeds"] == [0, 2, 3]

    # a rerun reads every seed back; another config runs again
    spread.run(TINY, [0, 2, 3], str(out), str(work), progress=False)
    assert calls == [0, 2, 3]
    other = dataclasses.replace(TINY, episodes_per_type=2)
    spread.run(other, [0, 2], str(out), str(work), progress=False)
    assert calls == [0, 2, 3, 0, 2]


@pytest.mark.parametrize("args, message", [
    (["--seeds", "3"], "at least 2 seeds"),
    (["--seeds", "0-2,1"], "repeated"),
    (["--seeds", "a-b"], "expected e.g. 0-4"),
    (["--readme", "NOPE.md"], "is not a file"),
])
def test_spread_bad_arguments_before_any_run(args, message, tmp_path, monkeypatch, capsys):
    from experiments import first_run_spread as spread
    calls = []
    monkeypatch.setattr(first_run, "run", _fake_first_run(calls))
    monkeypatch.chdir(tmp_path)
    assert spread.main(args) == cli.EXIT_USAGE
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert calls == [] and os.listdir(tmp_path) == []


def test_spread_refuses_a_readme_without_its_markers(tmp_path, monkeypatch, capsys):
    from experiments import first_run_spread as spread
    calls = []
    monkeypatch.setattr(first_run, "run", _fake_first_run(calls))
    (tmp_path / "README.md").write_text("no markers here\n")
    assert spread.main(["--readme", str(tmp_path / "README.md"), "--out",
                        str(tmp_path / "o"), "--work", str(tmp_path / "w")]) == cli.EXIT_USAGE
    assert "first_run_spread: begin" in capsys.readouterr().err
    assert calls == [] and (tmp_path / "README.md").read_text() == "no markers here\n"
