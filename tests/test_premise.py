"""The premise grid (round 2): its definition, decision rules and report writer (no training
but one small demonstration set)."""
import dataclasses
import json
import os

import numpy as np
import pytest

from experiments import premise as cli
from fsrnn_jax import premise, premise_report, study, study_report


def flatten(d, prefix=""):
    """Dotted path -> leaf of a nested dict (lists are leaves)."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flatten(v, prefix + k + "."))
        else:
            out[prefix + k] = v
    return out


@pytest.mark.parametrize("base", [cli.FULL, cli.QUICK], ids=["full", "quick"])
def test_every_condition_changes_exactly_its_declared_fields(base):
    ref = flatten(base.to_json())
    conds = premise.conditions(base)
    assert len({c.name for c in conds}) == len(conds)
    for c in conds:
        new = flatten(premise.apply(base, c).to_json())
        assert set(new) == set(ref)
        changed = {k for k in ref if new[k] != ref[k]}
        assert changed == set(c.fields), c.name
        assert len(set(c.fields)) == len(c.fields), c.name
    assert conds[0].name == "default" and conds[0].changes == ()


def test_condition_values_by_hand():
    by = {c.name: flatten(premise.apply(cli.FULL, c).to_json()) for c in
          premise.conditions(cli.FULL)}
    assert by["fixed_scene"]["door.placement_noise"] == by["fixed_scene"]["door.start_noise"] == 0
    assert by["sharp_onset"]["expert.opening_profile"] == "sharp"
    assert by["var_floor_1e-6"]["model.var_floor"] == 1e-6
    assert by["input_noise_0.005"]["train.input_noise_std"] == 0.005
    assert by["stat_arm"]["model.foresight.dims"] == [0, 4]
    # 4 arm joints + gripper, then the CAE's 12 features: dims 5..16
    assert by["stat_features"]["model.foresight.dims"] == [5, 17]
    assert by["cell_hier"]["model.cell"] == "hier"
    assert by["default"]["model.foresight.f_map"] == "running"
    assert by["f_map_fixed"]["model.foresight.f_map"] == "fixed"
    assert by["default"]["model.foresight.as_std"] is False
    assert by["f_reading"]["model.foresight.as_std"] is True
    noise_of = {v["label"]: v["noise_of"] for v in by["noise_matched"]["variants"]}
    assert noise_of[premise.MATCHED] == "fsrnn"
    assert {v["label"]: v["noise_of"] for v in by["default"]["variants"]}[premise.MATCHED] \
        == "fsrnn n=1"
    comb = by["combined"]
    for part in premise.COMBINED:
        for path, _ in next(c for c in premise.conditions(cli.FULL) if c.name == part).changes:
            assert comb[path] == by[part][path]
    assert [c.name for c in premise.conditions(cli.FULL)] == [
        "default", "fixed_scene", "sharp_onset", "var_floor_1e-6", "input_noise_0.005",
        "stat_arm", "stat_features", "cell_hier", "f_map_fixed", "f_reading", "noise_matched",
        "combined"]


def test_grid_variants_and_presets():
    v = {x.label: x for x in cli.FULL.variants}
    assert list(v) == ["srnn", "fsrnn", "fsrnn n=1", "noise_rnn matched",
                       "srnn + foresight at evaluation"]
    assert v["srnn + foresight at evaluation"].params_of == "srnn"
    assert v["fsrnn n=1"].foresight == (("n", 1),)
    assert v["noise_rnn matched"].model == "noise_rnn"
    assert cli.FULL.ckpt_every == cli.FULL.train.epochs
    # the powered design: >= 8 demonstration sets x 3 seeds
    assert cli.FULL.demo_sets >= 8 and len(cli.FULL.seeds) >= 3
    names = [c.name for c in premise.conditions(cli.QUICK)]
    assert set(premise.QUICK_CONDITIONS) <= set(names)


def test_fixed_scene_demos_succeed_and_share_placement_and_start_pose():
    from envs import expert
    from envs.door import DoorEnv
    cfg = premise.apply(cli.QUICK, next(c for c in premise.conditions(cli.QUICK)
                                        if c.name == "fixed_scene"))
    env = DoorEnv(dataclasses.replace(cfg.door, image_size=16))
    demos = expert.make_demos(env, premise.study.demo_key(cfg, 0), 2, cfg.expert)
    assert (demos["success"] == 1).all()
    start = demos["joints"][:, 0]
    assert np.ptp(start, axis=0).max() < 1e-6          # one start pose for every demo
    assert (np.ptp(demos["images"][:, 0].astype(int), axis=0) == 0).all()   # one placement
    # the phase timing still differs between demonstrations: the grasp steps are not all one
    assert len(set(np.argmax(demos["grasped"], axis=1).tolist())) > 1


def test_apply_and_select_refuse_bad_input():
    bad = premise.Condition("bad", (("model.no_such_field", 1),), "")
    with pytest.raises(ValueError, match="no field 'no_such_field'"):
        premise.apply(cli.FULL, bad)
    with pytest.raises(ValueError, match="unknown conditions"):
        premise.select(premise.conditions(cli.FULL), ["nope"])


def m_(stat, f, lo):
    return {"stat_ratio": stat, "f_ratio": f,
            "effects": {"random": {"selection": None if lo is None else
                                   {"mean": lo + 0.1, "lo": lo, "hi": lo + 0.2}}}}


def test_rules_on_hand_made_numbers():
    assert premise.premise_verdict(m_(2.0, 1.3, 0)) == premise.HOLDS      # thresholds included
    assert premise.premise_verdict(m_(1.99, 5.0, 0)) == premise.NOT
    assert premise.premise_verdict(m_(5.0, 1.29, 0)) == premise.NOT
    assert premise.premise_verdict(m_(None, 2.0, 0)) == premise.NODATA
    assert premise.premise_verdict(m_(3.0, None, 0)) == premise.NODATA
    assert premise.helps_verdict(m_(1, 1, 0.01)) == premise.HELPS
    assert premise.helps_verdict(m_(1, 1, 0.0)) == premise.NO_HELP         # lo must be > 0
    assert premise.helps_verdict(m_(1, 1, None)) == premise.NODATA
    h = premise.headline({"a": {"premise": "holds", "helps": "helps"},
                          "b": {"premise": "holds", "helps": "does not help"},
                          "c": {"premise": "does not hold", "helps": "helps"}})
    assert "holds in 2 of the 3" in h and "helps in 1 of them (a)" in h
    assert "above 0 in 2 of the 3 (a, c)" in h
    h = premise.headline({"a": {"premise": "does not hold", "helps": "does not help"}})
    assert "holds in none of the 1" in h and "above 0 in none of the 1" in h
    # each count over the conditions with data for its rule
    h = premise.headline({"a": {"premise": "no data", "helps": "helps"},
                          "b": {"premise": "does not hold", "helps": "helps"},
                          "c": {"premise": "does not hold", "helps": "no data"}})
    assert "holds in none of the 2 measured" in h and "above 0 in 2 of the 2 (a, b)" in h
    h = premise.headline({"a": {"premise": "no data", "helps": "does not help"}})
    assert "no data in any condition" in h and "above 0 in none of the 1" in h
    assert premise.headline({"a": {"premise": "no data", "helps": "no data"}}) == \
        "No condition has been measured yet."
    assert premise.headline({}) == "No condition has been measured yet."


def test_design_text_names_the_cell_that_runs():
    by = {c.name: premise.apply(cli.FULL, c) for c in premise.conditions(cli.FULL)}
    text = lambda n: study_report.design_text(by[n], study.DOOR_SPEC, {})  # noqa: E731
    assert "lstm cell, 64 units" in text("default")
    assert "hier cell, 32/32/32 units (joint/image/union)" in text("cell_hier")
    assert "64 units" not in text("cell_hier")


def fake_results(cfg, arm, f, sel_lo, per_member):
    """A results dict with the keys premise.measure reads. ``per_member``: {label: [[D x S]]}
    final success; the 'training' effect is left to be computed from these rows."""
    names = premise.mechanism.NAMES
    diag = [{"name": names["variance"] + "fsrnn",
             "data": {"statistic": {"branch_over_approach": arm, "branch_over_after": 1.0},
                      "arm": {"branch_over_approach": 0.5 * arm}}},
            {"name": names["trigger"] + "fsrnn",
             "data": {"f": {"stalled": 0.1 * f, "moving": 0.1, "stalled_over_moving": f},
                      "var": {"statistic": {"stalled_over_moving": 1.1}}, "stall_rise": 0.2}},
            {"name": names["diversity"] + "fsrnn", "data": {"centroid": {"branch": 0.004}}},
            {"name": names["futures"] + "fsrnn", "data": {"distinct_mean": 1.5}},
            {"name": names["training"], "data": {"fsrnn": {"noise_std": 0.31},
                                                 "fsrnn n=1": {"noise_std": 0.32}}},
            {"name": names["argmin"] + "fsrnn",
             "data": {"variance": {"arm": 0.1, "gripper": 0.5, "features": 0.4}}}]
    rows = [{"model": m, "dist": "random", "set": d, "seed": s, "epoch": 10, "door_type": "push",
             "episodes": 4, "success": v[d][i], "grasped": 1.0}
            for m, v in per_member.items() for d in range(2) for i, s in enumerate(cfg.seeds)]
    cell = lambda x: {"mean": x, "lo": x - 0.1, "hi": x + 0.1, "n_sets": 2, "n_seeds": 2}  # noqa
    sel = {"mean": sel_lo + 0.05, "lo": sel_lo, "hi": sel_lo + 0.1, "a": "fsrnn", "b": "fsrnn n=1"}
    return {"config": cfg.to_json(), "mode": "quick", "design_text": "two sets", "rows": rows,
            "wall_s": {"total": 12.0}, "diagnostics": diag,
            "tables": {"final_epoch": {m: 10 for m in per_member},
                       "final": {"random": {m: {"all": {"success": cell(0.5)}}
                                            for m in per_member}}},
            "effects": {"random": {"selection: fsrnn - fsrnn n=1": sel}}}


def test_report_writer_on_synthetic_results(tmp_path):
    base = dataclasses.replace(cli.QUICK, seeds=(3, 7))
    conds = premise.conditions(base)
    pm = {"fsrnn": [[0.5, 0.7], [0.6, 0.8]], "srnn + foresight at evaluation": [[0.4, 0.5],
                                                                                [0.6, 0.6]]}
    outcomes = {"default": fake_results(base, 1.2, 1.0, -0.1, pm),
                "sharp_onset": {**fake_results(base, 2.5, 1.5, 0.02, pm), "earlier_runs": [
                    {"started": "2026-12-23T16:06:48.1", "wall_s": {"demos": 40.0, "cae": 60.0},
                     "total": 100.0}]},
                "cell_hier": "failed: demo set 0: demonstrations [1] did not open the door"}
    summary = premise.summarise("quick", conds, outcomes)
    s = premise_report.write_report(str(tmp_path), summary, "cmd")
    by = {r["name"]: r for r in s["conditions"]}
    assert by["default"]["verdicts"] == {"premise": "does not hold", "helps": "does not help"}
    assert by["sharp_onset"]["verdicts"] == {"premise": "holds", "helps": "helps"}
    assert by["cell_hier"]["status"].startswith("failed")
    assert by["stat_arm"]["status"] == "not run"
    tr = by["default"]["measurements"]["effects"]["random"]["training"]
    assert tr["mean"] == pytest.approx((0.1 + 0.2 + 0.0 + 0.2) / 4)   # from the rows
    assert by["default"]["measurements"]["effects"]["random"]["foresight"] is None
    assert by["default"]["measurements"]["stall_rise"] == 0.2
    assert by["default"]["measurements"]["train_noise"] == {"fsrnn": 0.31, "fsrnn n=1": 0.32}
    assert by["default"]["measurements"]["motion_ratio"] == pytest.approx(0.6)
    assert "holds in 1 of the 2 measured conditions (sharp_onset)" in s["headline"]
    md = (tmp_path / "REPORT.md").read_text()
    for c in conds:
        assert f"| {c.name} |" in md
    assert s["headline"] in md and "Reduced-scale" in md
    assert "fsrnn / fsrnn n=1 (noise_rnn matched trains at fsrnn n=1's, in noise_matched at " \
           "fsrnn's): default 0.3100 / 0.3200; sharp_onset 0.3100 / 0.3200." in md
    # a resumed condition's earlier runs are not lost from the runs table
    assert "| sharp_onset | 12 s (resumed; earlier runs finished phases of 100 s: 2026-12-23 " \
           "16:06 demos..cae) |" in md and "| default | 12 s |" in md
    assert os.path.getsize(tmp_path / s["figure"]) > 0
    assert set(s["figure_left_out"]) == {c.name for c in conds} - {"default", "sharp_onset"}
    assert json.loads((tmp_path / "premise.json").read_text())["headline"] == s["headline"]
    assert "Round 1" not in md                                      # none beside it here
    # round 1's section, read back from the committed round's folder
    s = premise_report.write_report(str(tmp_path), summary, "cmd",
                                    round1_dir="results/premise/round1")
    md = (tmp_path / "REPORT.md").read_text()
    assert md.index("## Headline (round 2)") < md.index("## Round 1") and "| default |" in md
    assert len(set(premise_report.marker_styles(110))) == 110      # no two conditions look alike
    bad = tmp_path / "round1_bad"                            # a heading without its table
    bad.mkdir()
    (bad / "premise.json").write_text("{}")
    (bad / "REPORT.md").write_text("# x\n\n## Conditions x measurements x outcomes\n\ntext\n")
    with pytest.raises(ValueError, match="no table under its conditions heading"):
        premise_report.round1_section(str(bad), str(tmp_path))
    r1 = md[md.index("## Round 1"):]
    assert "arm var branch/approach" in r1
    # only round 1's conditions table: its REPORT.md's later tables (replication, runs) stay out
    assert "| variant | success study |" not in r1 and "| condition | seconds |" not in r1
    assert sum(x.startswith("| ") and not x.startswith("| ---") for x in r1.splitlines()) == 10


def test_cli_reads_back_finished_conditions_and_shares_data(tmp_path, monkeypatch):
    out, work = tmp_path / "out", tmp_path / "work"
    conds = {c.name: c for c in premise.conditions(cli.QUICK)}
    cfg = premise.apply(cli.QUICK, conds["default"])
    res = fake_results(cfg, 3.0, 2.0, 0.05, {"fsrnn": [[1, 1], [1, 1]]})
    os.makedirs(out / "default")
    (out / "default" / "results.json").write_text(json.dumps(res))
    for d in ("demos", "cae/set0"):
        os.makedirs(work / "default" / d)
    (work / "default" / "demos" / "set0.npz").write_bytes(b"x")

    def no_training(*a, **k):
        raise AssertionError("a finished condition was rerun")
    monkeypatch.setattr(cli.reproduce, "run", no_training)
    s = cli.run(cli.QUICK, ["default"], str(out), str(work), "quick", grid_names=["default"])
    assert s["conditions"][0]["verdicts"]["premise"] == "holds"
    assert cli.main(["--round", "1"]) == 0                   # the committed round 1 read back
    finished = {"default": cfg}
    floor = premise.apply(cli.QUICK, conds["var_floor_1e-6"])
    sharp = premise.apply(cli.QUICK, conds["sharp_onset"])
    assert cli.share_data(str(work), str(out), "sharp_onset", sharp, finished) is None
    assert cli.share_data(str(work), str(out), "floor", floor, finished) == "default"
    assert (work / "floor" / "demos" / "set0.npz").read_bytes() == b"x"
    assert (work / "floor" / "cae" / "set0").is_dir()
    with pytest.raises(ValueError, match="another config"):
        cli.load_finished(str(out / "default"), floor)


def test_a_failing_condition_is_recorded_and_the_grid_goes_on(tmp_path, monkeypatch):
    """A condition whose training diverges (FloatingPointError) is recorded as failed and the
    next condition still runs."""
    cfg = premise.apply(cli.QUICK, premise.conditions(cli.QUICK)[0])
    res = fake_results(cfg, 3.0, 2.0, 0.05, {"fsrnn": [[1, 1], [1, 1]]})
    ran = []

    def diverges(cfg, cout, *a, **k):
        ran.append(os.path.basename(cout))
        if len(ran) == 1:
            raise FloatingPointError("fsrnn: non-finite loss for member 0 (seed 0) at epoch 3")
        return res
    monkeypatch.setattr(cli.reproduce, "run", diverges)
    s = cli.run(cli.QUICK, ["default", "combined"], str(tmp_path / "o2"), str(tmp_path / "w2"),
                "quick")
    assert ran == ["default", "combined"]
    st = {r["name"]: r["status"] for r in s["conditions"] if r["name"] in ran}
    assert st == {"default": "failed: fsrnn: non-finite loss for member 0 (seed 0) at epoch 3",
                  "combined": "done"}


def test_report_compares_the_default_condition_with_the_study(tmp_path):
    cfg = premise.apply(cli.QUICK, premise.conditions(cli.QUICK)[0])
    default = fake_results(cfg, 1.0, 1.0, 0.0, {"srnn": [[0.2, 0.4], [0.6, 0.8]],
                                                "fsrnn": [[0.4, 0.4], [0.8, 0.8]]})
    study = json.loads(json.dumps({**default, "config": {**default["config"],
                                                         "ckpt_every": 1, "variants": []}}))
    path = tmp_path / "results.json"
    path.write_text(json.dumps(study))
    lines = cli.replication_section(default, str(path), cfg)
    md = "\n".join(lines)
    assert "| srnn | 0.50 | 0.50 | 1.00 | 0.00 | 4 |" in md and "| fsrnn - srnn |" in md
    assert cli.replication_section(default, str(tmp_path / "absent.json"), cfg) == []
    assert cli.replication_section(None, str(path), cfg) == []
    path.write_text(json.dumps({**study, "config": {**study["config"], "seeds": [9, 9]}}))
    assert "differ in seeds" in cli.replication_section(default, str(path), cfg)[0]
