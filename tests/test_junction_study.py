"""The study on the junction world: its presets against the door study's, the premise rule on a
constructed model through the real instruments, the camera-free pipeline pieces, and the
``--world junction --quick`` study end to end (the CI smoke test)."""
import dataclasses
import functools
import json
import os
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import junction_expert, worlds
from envs.door import DOOR_TYPES
from envs.junction import JunctionEnv, batched_rollout_actions
from experiments import make_demos, reproduce
from fsrnn_jax import (
    closed_loop,
    config_compat,
    diagnostics,
    mechanism,
    models,
    pipeline,
    premise,
    study,
)
from fsrnn_jax import dataset as dataset_lib
from fsrnn_jax import foresight as foresight_lib
from fsrnn_jax.normalize import JointNormalizer

JUNCTION = worlds.WORLDS["junction"]


def flatten(d, prefix=""):
    """Dotted path -> leaf of a nested dict (lists and None are leaves)."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(flatten(v, prefix + k + "."))
        else:
            out[prefix + k] = v
    return out


# ----------------------------------------------------------------------------- presets

def test_junction_study_differs_from_the_door_study_only_in_its_declared_fields():
    door, junction = flatten(reproduce.FULL.to_json()), flatten(reproduce.JUNCTION_FULL.to_json())
    declared = [p for p, _ in reproduce.JUNCTION_CHANGES]

    def under(key):
        return any(key == p or key.startswith(p + ".") for p in declared)

    for key in set(door) | set(junction):
        if not under(key):
            assert door.get(key, "absent") == junction.get(key, "absent"), key
    for p in declared:  # every declared change is a change
        a = {k: v for k, v in door.items() if k == p or k.startswith(p + ".")}
        b = {k: v for k, v in junction.items() if k == p or k.startswith(p + ".")}
        assert a != b, p
    cfg = reproduce.JUNCTION_FULL
    assert cfg.world == "junction" and cfg.cae is None and cfg.mode == "full"
    assert cfg.demo_sets == reproduce.FULL.demo_sets == 8 and cfg.seeds == (0, 1, 2)
    # the door study's variants, the restricted statistic on the position instead of the arm
    labels = [v.label for v in cfg.variants]
    assert labels == [v.label.replace("arm-only", "position-only") for v in study.VARIANTS]
    restricted = next(v for v in cfg.variants if v.label == "fsrnn position-only statistic")
    assert restricted.foresight == (("dims", (0, 2)),)
    assert study.world_variants(study.DOOR_SPEC) == study.VARIANTS
    # one compiled evaluation program serves both distributions: equal batches
    e = cfg.evaluation
    assert e.episodes_per_type == cfg.per_type * e.demo_repeats
    assert e.steps == JUNCTION.config_class().eval_steps
    assert reproduce.preset("junction", "quick").mode == "quick"
    with pytest.raises(ValueError, match="no tiny preset for the junction world"):
        reproduce.preset("junction", "tiny")


def test_a_saved_study_config_without_a_world_reads_as_the_door_world():
    saved = reproduce.FULL.to_json()
    del saved["world"]
    assert config_compat.matches(reproduce.FULL, saved)
    assert not config_compat.matches(reproduce.JUNCTION_FULL, saved)


def test_worlds_name_what_the_library_is_given():
    door = worlds.world("door")
    assert door.types == tuple(DOOR_TYPES) and door.camera
    assert dict(door.groups) == diagnostics.GROUPS and door.motion_group == "arm"
    assert reproduce.world_spec(door) == study.DOOR_SPEC
    assert JUNCTION.types == ("left", "straight", "right") and not JUNCTION.camera
    assert dict(JUNCTION.groups) == {"position": (0, 2), "velocity": (2, 4)}
    assert JUNCTION.motion_group == "position"
    with pytest.raises(ValueError, match="unknown world 'moon'"):
        worlds.world("moon")
    with pytest.raises(ValueError, match="motion group 'arm' is not one of"):
        study.WorldSpec(JUNCTION.types, dict(JUNCTION.groups), "arm")


# ----------------------------------------------------------------------------- the premise rule

@functools.cache
def env() -> JunctionEnv:
    return JunctionEnv()


@functools.cache
def demos() -> dict:
    return junction_expert.make_demos(env(), jax.random.PRNGKey(0), 5)


@functools.cache
def replays() -> dict:
    """Every demo's actions replayed on every type from its reset key (the door world's
    closed-loop record layout, state after step t): own type = moving, other types = stalled
    at the junction."""
    d = demos()
    N = len(d["door_type"])
    keys = np.repeat(d["reset_keys"], 3, axis=0)
    types = np.tile(np.arange(3, dtype=np.int32), N)
    actions = np.repeat(d["actions"], 3, axis=0)
    out = jax.device_get(jax.jit(batched_rollout_actions(env()))(keys, types, actions))
    return {k: np.asarray(v) for k, v in out.items()}


def constructed_var(joints, peak: bool) -> np.ndarray:
    """A model's predicted variance [..., T, 4] of the next observation from observations
    joints [..., T, 4]: with ``peak``, 0.1 where the body is at the junction at rest (the
    branch state) and 1e-4 elsewhere; without, 1e-3 everywhere."""
    at_branch = np.all(np.abs(np.asarray(joints)) < 1e-6, axis=-1, keepdims=True)
    v = np.where(at_branch, 0.1, 1e-4) if peak else np.full(at_branch.shape, 1e-3)
    return np.broadcast_to(v, np.shape(joints)).astype(np.float64)


def constructed_results(peak: bool) -> dict:
    """A results dict built by the real instruments from the constructed model: the variance
    around the branch on the demos (``diagnostics.variance_split``) and the trigger on the
    replayed episodes (``diagnostics.trigger``, f from the foresight's own running map)."""
    d, rep = demos(), replays()
    world = reproduce.JUNCTION_SPEC
    mcfg = dataclasses.replace(reproduce.JUNCTION_FULL.model, input_dim=4, joint_dim=4)
    fc = mcfg.foresight
    var_demo = constructed_var(d["joints"], peak)                     # [N, T, 4]
    split = diagnostics.variance_split(var_demo, *mechanism.demo_events(d),
                                       mechanism.stat_groups(mcfg, world.groups))
    # the running map's bounds as training would set them: percentiles over the demos
    lo, hi = foresight_lib.batch_bounds(foresight_lib.variance_statistic(
        jnp.asarray(var_demo), fc), fc)
    fmap = {"log_lo": lo, "log_hi": hi, "batches": jnp.float32(1.0)}
    joints = rep["joints"]                                            # [B, T, 4] before step t
    var = constructed_var(joints, peak)                               # predicted at step t
    prior = np.broadcast_to(var[:, :1], var[:, :1].shape)             # o_0^var: the prior
    std = np.asarray(foresight_lib.noise_std(jnp.asarray(np.concatenate(
        [prior, var[:, :-1]], 1)), fc, fmap))                          # f at step t reads var[t-1]
    succ = np.maximum.accumulate(rep["opening"][:, 1:] >= 0.9, axis=-1).astype(np.float32)
    rec = {"grasped": rep["grasped"][None, :, 1:], "opening": rep["opening"][None, :, 1:],
           "success": succ[None], "var": var[None, :, :-1],
           "f": foresight_lib.scale_of_std(std[None, :, :-1], fc)}
    trig = diagnostics.trigger(rec, mechanism.stat_groups(mcfg, world.groups))
    return {"groups": dict(world.groups), "motion_group": world.motion_group,
            "diagnostics": [{"name": mechanism.NAMES["variance"] + "fsrnn", "data": split},
                            {"name": mechanism.NAMES["trigger"] + "fsrnn", "data": trig}]}


def test_premise_rule_holds_on_a_model_whose_variance_peaks_at_the_junction():
    m = premise.measure(constructed_results(peak=True))
    assert m["stat_ratio"] >= 10 and m["motion_ratio"] >= 10      # the branch window's share
    # by hand: every stalled state is the branch state, and the variance the model predicts
    # on reading it is the branch's (f at its top, 0.15); a moving state is on the exit, and
    # the variance predicted on reading it is the exit's (f 0.05): stalled / moving = 3
    assert m["f_stalled"] == pytest.approx(0.15) and m["f_moving"] == pytest.approx(0.05)
    assert m["f_ratio"] == pytest.approx(3.0)
    assert m["stall_rise"] == 0.0      # f was at its top before the stall: no rise after it
    assert m["motion_group"] == "position"
    assert premise.premise_verdict(m) == premise.HOLDS
    flat = premise.measure(constructed_results(peak=False))
    assert flat["stat_ratio"] == pytest.approx(1.0) and flat["f_ratio"] == pytest.approx(1.0)
    assert premise.premise_verdict(flat) == premise.NOT


# ----------------------------------------------------------------------------- no camera

def test_camera_free_policy_dataset_and_make_demos(tmp_path, capsys):
    e, d = env(), demos()
    norm = JointNormalizer.from_bounds(e.joint_low, e.joint_high)
    feats = pipeline.joint_features(d["joints"], d["door_type"], norm)
    assert feats.x.shape == (15, 32, 4) and feats.cae_cfg is None and feats.feature_dim == 0
    np.testing.assert_allclose(feats.x, norm.normalize(jnp.asarray(d["joints"])), atol=1e-6)
    np.testing.assert_allclose(feats.encode(None, d["joints"]), feats.x, atol=1e-6)
    cfg = pipeline.model_config(feats, models.ModelConfig(model="rnn", hidden=8))
    spec = closed_loop.PolicySpec(cfg, None, norm)
    x = closed_loop.policy_input(spec, None, None, jnp.asarray(d["joints"][0, 3]))
    np.testing.assert_allclose(x, feats.x[0, 3], atol=1e-6)
    with pytest.raises(ValueError, match="input_dim"):
        closed_loop.PolicySpec(dataclasses.replace(cfg, input_dim=16), None, norm)
    ev = closed_loop.make_evaluator(e, spec, 2, record_frames=True, devices=1)
    params = {"rnn": models.init_params(jax.random.PRNGKey(0), cfg), "cae": None}
    with pytest.raises(ValueError, match="record_frames needs a world with a camera"):
        jax.eval_shape(ev, params, jnp.zeros((1, 2), jnp.uint32), jnp.zeros(1, jnp.int32))
    # a dataset without images: its counts from the joints, its fingerprint over the rest
    assert make_demos.main(["--world", "junction", "--out", str(tmp_path / "j"),
                            "--per-type", "2"]) == 0
    assert "no camera" in capsys.readouterr().out
    ds = dataset_lib.load_dataset(str(tmp_path / "j"))
    assert ds.images is None and ds.meta["image_size"] is None
    assert (ds.num_demos, ds.num_steps, ds.num_joints) == (6, 32, 4)
    assert ds.door_types == JUNCTION.types
    assert os.path.getsize(tmp_path / "j" / "demos.gif") > 0
    fp = dataset_lib.fingerprint(ds)
    assert fp == dataset_lib.fingerprint({"joints": ds.joints, "door_type": ds.door_type})
    moved = ds.joints.copy()
    moved[0, 0, 0] += 1e-3
    assert fp != dataset_lib.fingerprint({"joints": moved, "door_type": ds.door_type})
    assert make_demos.main(["--world", "junction", "--out", str(tmp_path / "k"),
                            "--image-size", "32"]) == 2
    assert "has no camera" in capsys.readouterr().err


# ----------------------------------------------------------------------------- end to end

@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("junction_out")
    work = tmp_path_factory.mktemp("junction_work")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert reproduce.main(["--world", "junction", "--quick", "--out", str(out), "--work",
                               str(work), "--cache", "", "--no-progress"]) == 0
    # the evaluation's calls are those planned from the config (study.evaluation_specs)
    assert not [w for w in caught if "evaluation_specs" in str(w.message)]
    return out, work, json.loads((out / "results.json").read_text())


def test_junction_quick_study_end_to_end(quick):
    out, work, res = quick
    cfg = reproduce.JUNCTION_QUICK
    assert res["world"] == "junction" and res["door_types"] == list(JUNCTION.types)
    assert res["motion_group"] == "position" and set(res["groups"]) == {"position", "velocity"}
    G = cfg.demo_sets * len(cfg.seeds)
    curve = [v for v in cfg.variants if v.curve]
    n_ckpt = cfg.train.epochs // cfg.ckpt_every
    assert len(res["rows"]) == 3 * G * (len(curve) * (n_ckpt + 1)
                                        + (len(cfg.variants) - len(curve)) * 2)
    assert {r["door_type"] for r in res["rows"]} == set(JUNCTION.types)
    # no CAE anywhere: the design says so, no cae/ folder, the models read 4 dims
    assert "no camera" in res["design_text"] and not (work / "cae").exists()
    assert not (work / "models" / "set0" / "fsrnn" / "cae").exists()
    names = [d["name"] for d in res["diagnostics"]]
    for prefix in ("trigger (stalled", "predicted variance around", "what decides the argmin",
                   "candidate diversity", "door types the candidates imagine"):
        assert any(n.startswith(prefix) for n in names), prefix
    var = next(d["data"] for d in res["diagnostics"]
               if d["name"] == mechanism.NAMES["variance"] + "fsrnn")
    assert set(var) >= {"position", "velocity", "statistic"} and "arm" not in var
    p = res["premise"]
    assert p["verdicts"]["premise"] in (premise.HOLDS, premise.NOT, premise.NODATA)
    assert p["verdicts"]["helps"] in (premise.HELPS, premise.NO_HELP, premise.NODATA)
    assert p["measurements"]["stat_ratio"] is not None
    assert p["measurements"]["effects"]["random"]["selection"]["n_sets"] == cfg.demo_sets
    md = (out / "RESULTS.md").read_text()
    assert "## Premise and selection" in md and "The junction world" in md
    assert "position-only statistic: fsrnn position-only - fsrnn" in md
    for rel in res["figures"].values():
        assert (out / rel).exists(), rel
    assert res["figures"]["The demonstrations (set 0)"] == "figures/demos.png"


def test_evaluate_reads_the_junction_study_models(quick, capsys):
    from experiments import evaluate
    _, work, _ = quick
    run_dir = str(work / "models" / "set0" / "fsrnn")
    assert evaluate.main(["--run", run_dir, "--episodes-per-type", "1", "--steps", "24",
                          "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "left" in out and "straight" in out and "pooled" in out, out


def test_probe_and_the_side_by_side_table_read_the_study(quick, tmp_path):
    from experiments import junction_probe, worlds_table
    out, work, res = quick
    probe_out = tmp_path / "probe"
    assert junction_probe.main(["--quick", "--work", str(work), "--out", str(probe_out)]) == 0
    s = json.loads((probe_out / "probe.json").read_text())
    assert set(s["variants"]) == {"srnn", "fsrnn", "fsrnn n=1"}
    assert s["departure_step"] == junction_expert.departure_step()
    cl = s["variants"]["fsrnn"]["closed_loop"]
    assert cl["moving"]["steps"] == (cl["moving, onset..onset+3"]["steps"]
                                     + cl["moving, later"]["steps"])
    mo = s["variants"]["fsrnn"]["motion"]
    assert 0 <= mo["moving_progress_median"] <= 1
    assert mo["stalled_into_closed_exit"] is None or 0 <= mo["stalled_into_closed_exit"] <= 1
    assert (probe_out / "figures" / "premise_probe.png").exists()
    assert "stalled at the junction" in (probe_out / "PROBE.md").read_text()
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\nbefore\n{worlds_table.BEGIN}\nstale table\n"
                      f"{worlds_table.END}\nafter\n")
    assert worlds_table.main(["--door", str(tmp_path / "absent.json"), "--junction",
                              str(out / "results.json"), "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert "stale table" not in text
    assert text.startswith("# x\n\nbefore\n") and text.endswith("after\n")
    sel = res["premise"]["measurements"]["effects"]["random"]["selection"]
    row = next(line for line in text.splitlines() if line.startswith("| selection: fsrnn - "
                                                                     "fsrnn n=1 (random)"))
    assert row.endswith(f"| not measured | {results_fmt(sel)} |")
    assert f"**{res['premise']['verdicts']['premise']}**" in text
    readme.write_text("no markers\n")
    assert worlds_table.main(["--readme", str(readme)]) == 2


def results_fmt(cell):
    from fsrnn_jax import results
    return results.fmt_interval(cell, signed=True)
