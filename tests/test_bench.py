"""The benchmark's reference camera (MuJoCo C mj_multiRay + shared shading) against the JAX
camera, and the plumbing of the benchmarks package: config, derived rows, merged runs, tables
(timed only where a section's programs must run, at the smallest sizes)."""
import json
import os
import re
import types

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import tolerances
from conftest_env import expert_demos, small_env
from mujoco import mjx

from envs import camera as camera_lib


def test_mujoco_c_camera_equals_jax_camera():
    """Same rays cast by MuJoCo C (float64) on C's own state, same `shade`: the image equals
    the in-jit camera's within a few pixel values (float32 vs float64 ray distances)."""
    env = small_env()
    cfg = env.config.camera_config
    demos = expert_demos()
    m = env.mj_model
    render = jax.jit(lambda d: camera_lib.render(env.mjx_model, d, cfg))
    shade = jax.jit(lambda dist, gid: camera_lib.shade(
        dist, gid, camera_lib.geom_colors(m), camera_lib.plane_geoms(m), cfg))
    data0 = jax.jit(env.initial_data)(jnp.asarray(demos["reset_keys"][0]), jnp.int32(0))
    static_hits = jax.jit(env.static_hits)(data0)
    render_split = jax.jit(lambda d, h: camera_lib.render_split(env.mjx_model, d, h, cfg))
    cast = jax.jit(lambda dd: camera_lib.cast(env.mjx_model, dd, cfg))
    kinematics = jax.jit(lambda dd: mjx.kinematics(env.world_model(dd), dd))
    assert set(camera_lib.static_bodies(m)) == {0, env.frame_body}   # world, door frame
    d = mujoco.MjData(m)
    d.mocap_pos[:] = np.asarray(data0.mocap_pos)
    # Poses along a demo: start, arm extended, door grasped and opening.
    n_checked = 0
    for t in (0, demos["joints"].shape[1] // 2, -1):
        qpos = np.asarray(data0.qpos).copy()
        qpos[env.arm_qadr] = demos["joints"][0, t]
        qpos[env.door_qadr[0]] = demos["opening"][0, t] * env.door_travel[0]
        d.qpos[:] = qpos
        mujoco.mj_kinematics(m, d)
        dist, gid = camera_lib.cast_mujoco(m, d, cfg)
        ref = np.asarray(shade(dist.astype(np.float32), gid)).astype(int)
        dk = kinematics(data0.replace(qpos=jnp.asarray(qpos, jnp.float32)))
        got = np.asarray(render(dk))
        diff = np.abs(ref - got.astype(int))
        assert diff.max() <= 8 and (diff > 2).mean() < 0.01, (t, diff.max(), (diff > 2).mean())
        _, jg = cast(dk)
        assert (np.asarray(jg) != gid).mean() < 0.01
        # the env's split camera (episode-static geoms cast at reset, moving ones per step)
        # gives exactly the one-pass image
        np.testing.assert_array_equal(np.asarray(render_split(dk, static_hits)), got)
        n_checked += 1
    assert n_checked == 3


def _rows():
    return [
        dict(section="physics (MJX)", batch=1, rate=1, unit="physics steps/s", extra="",
             compile_s=0, ms_per_control_step=2.0),
        dict(section="fused closed loop (fsrnn)", batch=1, rate=1, unit="control steps/s",
             extra="", compile_s=0, ms_per_control_step=4.0, episodes_per_s=2.0, model="fsrnn"),
        dict(section="stage: encoder (CAE)", batch=1, rate=0.5, unit="ms/control step",
             extra="", compile_s=0, ms_per_control_step=0.5),
        dict(section="reference: MuJoCo C loop + jitted policy (fsrnn)", batch=1, rate=1,
             unit="control steps/s", extra="", compile_s=0, episodes_per_s=0.01,
             model="fsrnn"),
        dict(section="control-step latency (srnn)", batch=1, rate=1.0, unit="ms median",
             extra="p95 1.500 ms over 30 steps", compile_s=0, model="srnn"),
        dict(section="control-step latency (fsrnn)", batch=1, rate=1.2, unit="ms median",
             extra="p95 1.700 ms over 30 steps", compile_s=0, model="fsrnn"),
        dict(section="control-step latency, packed state (srnn)", batch=1, rate=0.5,
             unit="ms median", extra="", compile_s=0, model="srnn"),
        dict(section="control-step latency, packed state (fsrnn)", batch=1, rate=0.7,
             unit="ms median", extra="", compile_s=0, model="fsrnn"),
    ]


def test_ratio_and_breakdown_rows_and_merged_runs():
    from benchmarks import breakdown, report
    rows = _rows()
    ratios = {r["section"]: r["rate"] for r in report.ratio_rows(rows)}
    assert abs(ratios["ratio: fused / reference episodes/s (fsrnn)"] - 200) < 1e-9
    assert abs(ratios["ratio: full loop (fsrnn) / physics-only steps/s"] - 50) < 1e-9
    assert abs(ratios["ratio: fsrnn / srnn control-step latency"] - 1.2) < 1e-9
    assert abs(ratios["ratio: fsrnn / srnn control-step latency, packed state"]
               - 1.4) < 1e-9  # each kind matched exactly, not by prefix
    derived = report.with_derived_rows(rows)
    assert len(report.with_derived_rows(derived)) == len(derived) > len(rows)  # derived afresh
    assert {r["section"] for r in derived} >= set(ratios) | {"breakdown: encoder (CAE)"}
    br = {r["section"]: r for r in breakdown.derived_rows(rows, [1])}
    assert br["breakdown: encoder (CAE)"]["extra"].startswith("12%")
    assert br["breakdown: physics only (MJX)"]["extra"].startswith("50%")
    meta = dict(device="gpu", date="d", command="c", versions="v", notes=["n", "shared"])
    newer = [dict(rows[0], ms_per_control_step=1.0)]  # a later run re-measured physics only
    merged, mmeta = report.merge_runs([dict(meta=meta, rows=derived),
                                       dict(meta=dict(meta, notes=["shared"]), rows=newer)])
    mr = {r["section"]: r["rate"] for r in merged}
    assert abs(mr["ratio: full loop (fsrnn) / physics-only steps/s"] - 25) < 1e-9  # re-derived
    assert len(merged) == len(derived)
    assert "(run 1) n" in mmeta["notes"] and mmeta["notes"].count("shared") == 1
    assert any(n.startswith("run 2: d, `c`; rows: physics") for n in mmeta["notes"])
    with pytest.raises(ValueError, match="different devices"):
        report.merge_runs([dict(meta=meta, rows=rows), dict(meta=dict(meta, device="cpu"),
                                                            rows=rows)])


def test_breakdown_stages_run_the_foresight_with_its_noise_map():
    """The stage rows time the encoder, the cell and the foresight of a random fsrnn (whose
    running noise map needs the model's map state) at the smallest and largest batch."""
    from benchmarks import breakdown, config
    cfg = config.preset(quick=True, gpu=False, door=small_env().config, batches=(1, 2), reps=1)
    rows = breakdown.bench(cfg, lambda _: None, steps=2)
    assert [(r["section"].split(" ")[1], r["batch"]) for r in rows] == [
        ("encoder", 1), ("cell", 1), ("foresight", 1), ("encoder", 2), ("cell", 2),
        ("foresight", 2)]
    assert all(r["rate"] > 0 and r["unit"] == "ms/control step" for r in rows)


def test_table_has_a_column_per_batch_and_blocks_are_replaced(tmp_path):
    from benchmarks import report
    rows = _rows() + [dict(_rows()[0], batch=64, rate=2000.0, compile_s=3.0)]
    lines = report.format_table(rows).splitlines()
    assert lines[0] == "| section | unit | batch 1 | batch 64 | detail | compile s |"
    assert "| physics (MJX) | physics steps/s | 1 | 2,000 |  | 0.0-3.0 |" in lines
    assert "| control-step latency (srnn) | ms median | 1.000 (p95 1.500 ms) |  |  | 0.0 |" \
        in lines
    assert len(lines) == 2 + len(_rows())  # one line per section
    out = tmp_path / "B.md"
    out.write_text("# Benchmarks\n\nhand-written page\n")
    meta = {"platform": "cpu", "device": "test", "date": "d", "command": "c", "versions": "v",
            "notes": []}
    report.write_markdown(str(out), rows, meta)
    report.write_markdown(str(out), rows, meta)  # replaces, does not append
    report.write_markdown(str(out), rows, {**meta, "device": "other card"})  # side by side
    report.write_markdown(str(out), rows, meta, label="5 substeps")  # a second table, labelled
    text = out.read_text()
    assert text.startswith("# Benchmarks\n\nhand-written page\n")
    assert text.count("<!-- bench:cpu:test -->") == 2
    assert text.count("<!-- bench:cpu:other-card -->") == 2
    assert text.count("<!-- bench:cpu:test:5-substeps -->") == 2
    assert "## CPU: test, 5 substeps" in text


def test_bench_config_validates_and_presets(monkeypatch):
    from benchmarks import config
    from benchmarks import run as bench_run
    assert config.preset(quick=True, gpu=False).batches == (1, 16)
    assert config.preset(quick=False, gpu=True).batches[-1] == 4096
    assert config.preset(quick=True, gpu=False).scale_batches == (1, 4)
    assert config.preset(quick=False, gpu=True).scale_batches[-1] == 65536
    assert "scale" in config.SECTIONS and "scale" not in config.DEFAULT_SECTIONS  # by name only
    cfg = config.preset(quick=False, gpu=False, batches=(2,))
    assert cfg.batches == (2,) and cfg.eval_steps == cfg.door.eval_steps
    assert config.door_config(cfg, render=False).render is False and cfg.door.render
    with pytest.raises(ValueError, match="BenchConfig.reps must be an int >= 1"):
        config.BenchConfig(reps=0)
    with pytest.raises(ValueError, match="batches must be ints >= 1"):
        config.BenchConfig(batches=())
    with pytest.raises(ValueError, match="encoder_dtype must be one of"):
        config.BenchConfig(encoder_dtype="float16")
    p, args, _ = bench_run.parse_args(["--encoder-dtype", "bfloat16"])
    assert bench_run.build_config(p, args).encoder_dtype == "bfloat16"
    p, args, _ = bench_run.parse_args(["--models", "fsrnn"])
    one = bench_run.build_config(p, args)
    assert one.models == ("fsrnn",) and "fused and scale sections: fsrnn only" in (
        bench_run.notes_for(one))
    assert not any("fused and scale sections" in n
                   for n in bench_run.notes_for(config.BenchConfig()))
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_autotune_level=0")
    assert "XLA_FLAGS=--xla_gpu_autotune_level=0" in bench_run.notes_for(config.BenchConfig())
    monkeypatch.delenv("XLA_FLAGS")
    assert not any(n.startswith("XLA_FLAGS") for n in bench_run.notes_for(config.BenchConfig()))
    for bad in (["--sections", "physics,gpu"], ["--substeps", "0"], ["--batches", "0"],
                ["--scale-batches", "0"], ["--caster", "warp"], ["--encoder-dtype", "int8"],
                ["--models", "rnn,lstm"], ["--models", ""]):
        with pytest.raises(SystemExit):
            p, args, _ = bench_run.parse_args(bad)
            bench_run.build_config(p, args)


def test_latency_probe_rejects_unknown_variants_and_summarises_rows(capsys):
    from benchmarks import latency_probe as lp
    with pytest.raises(SystemExit):
        lp.main(["--variants", "default,nope"])
    assert "--variants: nope; choose from default," in capsys.readouterr().err
    res = dict(variant="unroll10", xla_flags="", substep_unroll=10, solver_loop="while",
               linalg="library", rc=0, wall_s=12.0, error="", rows=[
                   dict(section="physics (MJX)", ms_per_control_step=2.5, compile_s=13.0),
                   dict(section="policy-only latency (fsrnn)", rate=0.35,
                        extra="p95 0.370 ms over 100 steps")])
    line = lp.summary_line(res)
    assert "physics 2.50 ms/ctrl" in line and "policy-only fsrnn 0.35 ms (p95 0.370 ms)" in line
    table = lp.markdown_table([res]).splitlines()
    assert len(table) == 3 and table[2].startswith("| unroll10 | - | 10 | while | library | 2.50 |")
    assert table[2].endswith("| n/a | 0.35 | 0 |")


def test_profile_step_summarises_device_events_per_control_step(tmp_path, capsys):
    """Counts and busy time from a synthetic device trace: 2 calls x 2 steps; overlapping kernels
    count once in the busy time; D2H copies are told apart from other copies."""
    from benchmarks import profile_step as ps
    events = [("fusion_1", 0, 10), ("fusion_2", 5, 10), ("MemcpyDtoH", 20, 5),
              ("Memcpy HtoD", 30, 5), ("fusion_1", 100, 10), ("MemcpyD2H", 120, 2)]
    res = ps.summarize(events, calls=2, steps=2)
    assert res["kernels_per_step"] == 3 / 4 and res["d2h_copies_per_step"] == 2 / 4
    assert res["copies_per_step"] == 3 / 4
    assert res["busy_ms_per_step"] == (15 + 5 + 5 + 10 + 2) / 4 / 1e6
    assert res["top_kernels"][0]["name"] == "fusion_1" and res["top_kernels"][0]["per_step"] == 0.5
    row = dict(device="gpu", batch=1, steps=2, solver_loop="fixed", linalg="unrolled",
               substep_unroll=1, xla_flags="", compile_s=3.0, wall_ms_per_step=1.0, **res)
    f, g = tmp_path / "p.jsonl", tmp_path / "q.jsonl"
    f.write_text(json.dumps(row) + "\n")
    g.write_text(json.dumps({**row, "batch": 64}) + "\n"
                 + json.dumps({**row, "target": "camera", "caster": "primitives_fold"}) + "\n"
                 + json.dumps({**row, "target": "camera", "caster": "primitives_kernel",
                               "shader": "kernel"}) + "\n")
    out = tmp_path / "B.md"
    ps.main(["--table", str(f), str(g), "--out", str(out)])
    table = capsys.readouterr().out.strip().splitlines()
    assert len(table) == 6 and "| gpu | physics | 64 | 10 | fixed | unrolled |" in table[3]
    assert "| gpu | camera (primitives_fold caster) | 1 |" in table[4]
    assert "| gpu | camera (primitives_kernel caster) (kernel shader) | 1 |" in table[5]
    assert out.read_text().count("<!-- bench:profile -->") == 2


def test_emit_rows_keeps_each_row_before_the_next_is_measured(tmp_path, capsys, monkeypatch):
    """A measuring command stopped part way (here: the third row's measurement raises) has
    already appended and printed the first two rows; the printed lines are the table's."""
    from benchmarks import report
    monkeypatch.setenv("COMMIT", "abc1234")

    def table(rows):
        return "| x |\n| ---: |\n" + "\n".join(f"| {r['x']} |" for r in rows)

    def rows():
        yield {"x": 1}
        yield {"x": 2}
        raise RuntimeError("the third row's compile failed")

    out = tmp_path / "rows.jsonl"
    with pytest.raises(RuntimeError, match="third row"):
        report.emit_rows(rows(), table, str(out))
    saved = [json.loads(line) for line in out.read_text().splitlines()]
    assert [(r["x"], r["commit"]) for r in saved] == [(1, "abc1234"), (2, "abc1234")]
    assert capsys.readouterr().out == table(saved) + "\n"


def test_source_commit_names_the_code_that_runs(monkeypatch):
    """$COMMIT where set, even in a checkout whose .git says another (a copied tree's may be
    stale); else git's short hash of this checkout ('+' when its Python files differ from it),
    else 'unknown'; and a run's versions carry it."""
    import subprocess

    from benchmarks import report
    monkeypatch.setenv("COMMIT", "abc1234")
    assert report.source_commit() == "abc1234"
    assert report.run_meta("c", [])["versions"].endswith(", commit abc1234")
    assert report.row_meta()["commit"] == "abc1234"
    monkeypatch.delenv("COMMIT")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    top = subprocess.run(["git", "-C", root, "rev-parse", "--show-toplevel"],
                         capture_output=True, text=True)
    if top.returncode == 0 and os.path.realpath(top.stdout.strip()) == os.path.realpath(root):
        head = subprocess.run(["git", "-C", root, "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, check=True).stdout.strip()
        assert report.source_commit() in (head, head + "+")
    else:  # this copy of the tree has no .git of its own
        assert report.source_commit() == "unknown"

    def no_git(*args, **kwargs):
        raise FileNotFoundError("git")

    monkeypatch.setattr(report.subprocess, "run", no_git)
    assert report.source_commit() == "unknown"


def test_profile_step_camera_target_renders_the_per_step_camera():
    """`--target camera` runs the camera section's per-step program on reset states."""
    import dataclasses

    from benchmarks import profile_step as ps
    from benchmarks import workloads
    from envs.door import DoorEnv
    cfg = small_env().config
    env = DoorEnv(dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera,
                                                                      caster="primitives")))
    run, compile_s = ps.program("camera", env, 2, 2, "fsrnn")
    st = workloads.reset_batch(env, 2)
    want = 0
    for t in range(2):  # the program's checksum: the sum of every frame's pixels
        d = st.data.replace(geom_xpos=st.data.geom_xpos + 1e-4 * t)
        img = jax.vmap(lambda dd, h: camera_lib.render_split(env.mjx_model, dd, h,
                                                             env.config.camera_config))(
            d, st.info["static_hits"])
        want = want + np.asarray(img, np.int32).sum(axis=(1, 2, 3))
    # two programs may round a pixel apart; one pixel's checksum would miss by ~100x this
    np.testing.assert_allclose(np.asarray(run()), want, rtol=0, atol=want.min() / 100)
    assert compile_s > 0


def test_profile_step_encoder_target_encodes_the_reset_images():
    """`--target encoder` runs the breakdown's encoder stage on rendered reset images: per
    episode, the sum of the features of the reset image brightened by t = 0, 1."""
    import dataclasses

    from benchmarks import profile_step as ps
    from benchmarks import workloads
    from envs.door import DoorEnv
    from fsrnn_jax import cae
    # the env as the command builds it for this target
    env = DoorEnv(dataclasses.replace(small_env().config, render="encoder" in ps.RENDERING))
    run, compile_s = ps.program("encoder", env, 2, 2, "fsrnn")
    spec, params = workloads.random_policy(env, "fsrnn")
    image = np.asarray(workloads.reset_batch(env, 2).obs["image"], np.int32)
    assert image.max() > 0  # a camera image, not the blank of an env that does not render
    want = sum(np.asarray(cae.encode(params["cae"], spec.cae, (image + t).astype(np.uint8)))
               .sum(-1) for t in range(2))
    np.testing.assert_allclose(np.asarray(run()), want, rtol=1e-5, atol=1e-5)
    assert compile_s > 0


def test_profile_step_stepper_target_is_one_episode():
    """The stepper target replays the latency row's per-call loop, which has no batch axis."""
    from benchmarks import profile_step as ps
    with pytest.raises(ValueError, match="--batch must be 1"):
        ps.program("stepper", small_env(), 2, 3, "srnn")


def test_from_json_renders_merged_runs_with_notes(tmp_path):
    """`python -m benchmarks --from-json A --from-json B --note ...` measures nothing: it writes
    the merged table of the saved runs, with the extra note, into --out."""
    from benchmarks import run as bench_run
    meta = dict(device="card", platform="gpu", date="d", command="c", versions="v", notes=[])
    row = dict(section="physics (MJX)", batch=1, rate=10.0, unit="physics steps/s", extra="",
               compile_s=0.0, ms_per_control_step=2.0)
    paths = []
    for i, rate in enumerate((10.0, 20.0)):
        paths += ["--from-json", str(tmp_path / f"{i}.json")]
        saved = dict(meta=meta, rows=[dict(row, rate=rate)])
        (tmp_path / f"{i}.json").write_text(json.dumps(saved))
    out = tmp_path / "B.md"
    bench_run.main(paths + ["--out", str(out), "--note", "run 1 was cut short"])
    text = out.read_text()
    assert "- run 1 was cut short" in text
    assert "| physics (MJX) | physics steps/s | 20 |" in text  # the later run's row replaced it
    assert "| physics (MJX) | physics steps/s | 10 |" not in text


def test_compare_puts_runs_side_by_side_each_with_its_own_derived_rows(tmp_path, capsys):
    """`python -m benchmarks.report A B --compare a,b --label L`: a column per run, blank where
    a run lacks a row, shares derived within each run, compile seconds of the fused rows; bad
    names, a missing label and a run without rows are refused, the page left as it was."""
    from benchmarks import report
    meta = dict(device="card", platform="gpu", date="d", command="c", versions="v",
                notes=["shared", "caster mjx"])
    fused_row, enc_row = _rows()[1:3]
    fast = [dict(fused_row, rate=2, ms_per_control_step=2.0, compile_s=7.0),
            dict(enc_row, rate=0.75, ms_per_control_step=0.75)]  # no physics row
    paths = [tmp_path / "a.json", tmp_path / "b.json"]
    paths[0].write_text(json.dumps(dict(meta=meta, rows=_rows())))
    paths[1].write_text(json.dumps(dict(meta=dict(meta, notes=["shared", "caster primitives"]),
                                        rows=fast)))
    out = tmp_path / "B.md"
    args = [str(p) for p in paths] + ["--out", str(out)]
    report.main(args + ["--compare", "mjx,primitives", "--label", "casters"])
    text = out.read_text()
    assert "## GPU: card, casters" in text and text.count("<!-- bench:gpu:card:casters -->") == 2
    assert "- **primitives**: d, `c`; caster primitives" in text and "- shared" in text
    assert "- v" in text  # one versions line where the runs agree
    lines = text.splitlines()
    assert "| section | batch | unit | mjx | primitives |" in lines
    assert "| physics (MJX) | 1 | physics steps/s | 1 |  |" in lines
    # the encoder's share of each run's own fused step: 0.5 / 4 and 0.75 / 2
    assert "| breakdown: encoder (CAE) | 1 | ms/control step | 0.500 (12%) | 0.750 (38%) |" \
        in lines
    assert "| control-step latency (srnn) | 1 | ms median | 1.000 (p95 1.500 ms) |  |" in lines
    assert "| ratio: full loop (fsrnn) / physics-only steps/s | 1 | % | 50.0 |  |" in lines
    assert "| fused closed loop (fsrnn): compile | 1 | s | 0.0 | 7.0 |" in lines
    # a column merged from two runs: the second's physics row gives it its own ratio
    phys = tmp_path / "phys.json"
    phys.write_text(json.dumps(dict(meta=meta, rows=_rows()[:1])))
    report.main([str(paths[0]), f"{paths[1]}+{phys}", "--out", str(out),
                 "--compare", "mjx,primitives", "--label", "casters"])
    text = out.read_text()
    lines = text.splitlines()
    assert "| physics (MJX) | 1 | physics steps/s | 1 | 1 |" in lines
    assert "| ratio: full loop (fsrnn) / physics-only steps/s | 1 | % | 50.0 | 100.0 |" in lines
    assert "- **primitives**: d, `c; c`; caster primitives" in lines  # caster mjx: shared
    for bad in (f"{paths[1]}+", f"{paths[1]}+{out}"):  # an empty part; the page as an input
        with pytest.raises(SystemExit):
            report.main([str(paths[0]), bad, "--out", str(out), "--compare", "a,b",
                         "--label", "casters"])
    assert out.read_text() == text
    capsys.readouterr()
    empty = tmp_path / "empty.json"
    empty.write_text(json.dumps(dict(meta=meta, rows=[])))
    for bad, says in (
            (["--compare", "one", "--label", "x"], "gives 1 names for 2 runs"),
            (["--compare", "a,b"], "needs --label"),
            (["--compare", "a,a", "--label", "x"], "non-empty, distinct"),
            (["--compare", "a,", "--label", "x"], "non-empty, distinct")):
        with pytest.raises(SystemExit):
            report.main(args + bad)
        err = capsys.readouterr().err.strip().splitlines()
        assert says in err[-1], err
    with pytest.raises(SystemExit):
        report.main([str(paths[0]), str(empty), "--out", str(out), "--compare", "a,b",
                     "--label", "casters"])
    assert "no rows in the run of column 'b'" in capsys.readouterr().err
    assert out.read_text() == text  # nothing refused was written
    with pytest.raises(ValueError, match="different devices"):
        report.compare_table([("a", dict(meta=meta, rows=_rows())),
                              ("b", dict(meta=dict(meta, device="other"), rows=_rows()))])
    two = report.write_compare(str(out), [("a", dict(meta=meta, rows=_rows())),
                                          ("b", dict(meta=dict(meta, versions="w"),
                                                     rows=_rows()))], "versions")
    assert "- **b**: d, `c`; w" in out.read_text() and two.startswith("| section |")


def test_profile_step_replay_steps_the_policys_own_episode():
    """`--target replay` times physics alone on the fused loop's actions: stepping them from
    the episodes' start states with the camera off gives the fused episodes' qpos."""
    import dataclasses

    from benchmarks import profile_step as ps
    from benchmarks import workloads
    from envs.door import DoorEnv
    from fsrnn_jax import closed_loop
    env = small_env()
    spec, params = workloads.random_policy(env, "srnn")
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    types = jnp.arange(2, dtype=jnp.int32)
    steps = 3
    fused = closed_loop.make_evaluator(env, spec, steps, record_state=True, devices=1)(
        params, keys, types)
    blind = DoorEnv(dataclasses.replace(env.config, render=False))
    qpos = ps.replay_rollout(blind)(keys, types, fused["action"])
    np.testing.assert_allclose(np.asarray(qpos), np.asarray(fused["qpos"][:, -1]), atol=1e-5)
    assert np.abs(np.asarray(fused["qpos"][:, -1] - fused["qpos"][:, 0])).max() > 1e-4  # moved


class _FakeProgram:
    """Stands in for a compiled evaluator: returns at once, reports fixed buffer sizes."""

    num_devices = 1

    def __init__(self, batch):
        self.batch = batch

    def __call__(self, *args):
        return jnp.zeros(self.batch)

    def memory_analysis(self):
        from types import SimpleNamespace
        return SimpleNamespace(argument_size_in_bytes=1000, output_size_in_bytes=10 * self.batch,
                               temp_size_in_bytes=100 * self.batch, alias_size_in_bytes=0,
                               generated_code_size_in_bytes=0)


def test_scale_rows_memory_and_plot(tmp_path):
    """The scale section on the real fused program (16x16 images, 2-step episodes, batch 1
    and 2): two rows per batch with the fields, memory per episode positive and finite, no
    allocator statistics on the CPU (on a GPU: the peak where this program raised it); the
    plot and the table block with its link are written."""
    import math

    from benchmarks import config, report, scale
    cfg = config.BenchConfig(door=small_env().config, scale_batches=(2, 1), eval_steps=2,
                             reps=1)
    emitted = []
    rows = scale.bench(cfg, emitted.extend, models=("rnn",))
    assert rows == emitted and [r["batch"] for r in rows] == [1, 1, 2, 2]  # smallest first
    assert [r["section"] for r in rows[:2]] == ["scale: fused closed loop (rnn)",
                                                "scale: device memory per episode (rnn)"]
    for r in rows:
        assert set(scale.FIELDS) <= set(r)
        assert r["fits"] and r["model"] == "rnn" and r["compile_s"] > 0
        if tolerances.ON_CPU:  # CPU only: its allocator keeps no statistics
            assert r["peak_bytes_in_use"] is None and r["peak_bytes_per_episode"] is None
        elif r["peak_bytes_in_use"] is not None:  # None: an earlier program's peak was higher
            assert r["peak_bytes_in_use"] > 0 and r["peak_bytes_per_episode"] == (
                r["peak_bytes_in_use"] * r["devices"] / r["batch"])
        mem = r["program_bytes"]
        assert mem["total"] == mem["argument"] + mem["output"] + mem["temp"] - mem["alias"]
        assert math.isfinite(r["bytes_per_episode"]) and r["bytes_per_episode"] > 0
        assert r["devices"] == 1 and r["bytes_per_episode"] == mem["total"] / r["batch"]
    for speed, memory in (rows[:2], rows[2:]):  # the pair of one batch shares its fields
        assert memory["control_steps_per_s"] == speed["control_steps_per_s"] == speed["rate"]
    speed, memory = rows[2], rows[3]
    assert speed["unit"] == "control steps/s" and speed["rate"] > 0
    assert speed["rate"] == pytest.approx(2 * 1e3 / speed["ms_per_control_step"])
    assert memory["unit"] == "KiB/episode" and memory["rate"] == memory["bytes_per_episode"] / 1024
    assert rows[3]["program_bytes"]["temp"] > rows[1]["program_bytes"]["temp"]  # grows with B
    png = scale.plot(rows, str(tmp_path / "run_scale.png"))
    assert open(png, "rb").read(4) == b"\x89PNG" and (tmp_path / "run_scale.png").stat().st_size
    out = tmp_path / "B.md"
    meta = {"platform": "cpu", "device": "test", "date": "d", "command": "c", "versions": "v",
            "notes": []}
    report.write_markdown(str(out), rows, meta, figure=png)
    text = out.read_text()
    assert "](run_scale.png)" in text and "| scale: fused closed loop (rnn) | control" in text


def test_scale_records_out_of_memory_as_does_not_fit(monkeypatch, tmp_path):
    """A batch whose compile raises XLA's RESOURCE_EXHAUSTED gets 'does not fit' rows, ends that
    model's climb (larger batches are not tried) and the next model goes on; other errors are
    raised. The saved run renders the cell as 'does not fit' and the plot beside the JSON."""
    from benchmarks import config, fused, report, scale
    tried = []

    def compile_job(env, spec, params, batch, steps):
        def job():
            tried.append((spec.model.model, batch))
            if spec.model.model == "srnn" and batch >= 2:
                raise jax.errors.JaxRuntimeError(
                    "RESOURCE_EXHAUSTED: Out of memory while trying to allocate 123 bytes.")
            return _FakeProgram(batch)
        return job, ()

    monkeypatch.setattr(fused, "compile_job", compile_job)
    cfg = config.BenchConfig(door=small_env().config, scale_batches=(1, 2, 4), eval_steps=2,
                             reps=1)
    rows = scale.bench(cfg, lambda _: None, models=("srnn", "fsrnn"))
    assert tried == [("srnn", 1), ("srnn", 2), ("fsrnn", 1), ("fsrnn", 2), ("fsrnn", 4)]
    missing = [r for r in rows if not r["fits"]]
    assert [(r["model"], r["batch"]) for r in missing] == [("srnn", 2)] * 2
    assert all(r["rate"] is None and r["extra"].startswith("does not fit: RESOURCE_EXHAUSTED")
               and r["bytes_per_episode"] is None and set(scale.FIELDS) <= set(r)
               for r in missing)
    fits = {(r["section"], r["batch"]): r for r in rows if r["fits"]}
    assert fits[("scale: device memory per episode (fsrnn)", 4)]["bytes_per_episode"] == \
        (1000 + 110 * 4) / 4
    # the allocator's peak is per process: reported only where this program raised it
    peaks = iter([None, None, 500, 800, 800, 800])       # (before, after) per measurement

    monkeypatch.setattr(scale, "peak_bytes_in_use", lambda: next(peaks))
    spec = types.SimpleNamespace(model=types.SimpleNamespace(model="fsrnn"))
    got = [scale.measure("fsrnn", 2, 2, 1, compile_job(None, spec, None, 2, 2)[0], ())[1][
        "peak_bytes_in_use"] for _ in range(3)]
    assert got == [None, 800, None]
    monkeypatch.setattr(scale, "peak_bytes_in_use", lambda: None)
    assert scale.out_of_memory(RuntimeError("RESOURCE_EXHAUSTED: Out of memory"))
    assert not scale.out_of_memory(ValueError("RESOURCE_EXHAUSTED"))
    assert not scale.out_of_memory(RuntimeError("INVALID_ARGUMENT: bad shape"))
    # an autotuner's failure whose candidates ran out of memory: the row keeps why
    tuned = RuntimeError("NOT_FOUND: All configs failed during profiling.\nFailures (2):\n"
                         "EXECUTION FAILED: RESOURCE_EXHAUSTED: Out of memory while trying to "
                         "allocate 45.02GiB\nEXECUTION FAILED: RESOURCE_EXHAUSTED: again")
    assert scale.out_of_memory(tuned)
    assert scale.oom_reason(tuned) == ("NOT_FOUND: All configs failed during profiling.; "
                                       "EXECUTION FAILED: RESOURCE_EXHAUSTED: Out of memory "
                                       "while trying to allocate 45.02GiB")
    assert scale.oom_reason(RuntimeError("RESOURCE_EXHAUSTED: x\nmore")) == "RESOURCE_EXHAUSTED: x"

    def broken(env, spec, params, batch, steps):
        def job():
            raise jax.errors.JaxRuntimeError("INTERNAL: something else")
        return job, ()
    monkeypatch.setattr(fused, "compile_job", broken)
    with pytest.raises(RuntimeError, match="INTERNAL"):
        scale.bench(cfg, lambda _: None, models=("rnn",))

    saved = tmp_path / "run.json"
    meta = dict(device="card", platform="gpu", date="d", command="c", versions="v", notes=[])
    saved.write_text(json.dumps(dict(meta=meta, rows=rows)))
    out = tmp_path / "B.md"
    report.render([str(saved)], str(out))
    text = out.read_text()
    assert "| scale: fused closed loop (srnn) | control steps/s | " in text
    assert "| does not fit |  |" in text and "](run_scale.png)" in text
    assert (tmp_path / "run_scale.png").read_bytes()[:4] == b"\x89PNG"


def test_bfloat16_encoder_features_equal_float32_within_the_input_noise_on_demos():
    """The encoder the benchmark can time in bfloat16 (``cae.CAEConfig.dtype``): on every demo
    frame, with a CAE trained on them, its features are those of float32 within 0.02, the std
    of the training input noise the RNNs are trained to ignore; and bfloat16 is in effect."""
    import dataclasses

    from fsrnn_jax import cae
    images = expert_demos()["images"]
    images = images.reshape((-1,) + images.shape[-3:])
    cfg = cae.CAEConfig(image_size=images.shape[1])
    params, _ = cae.train_cae(images, cfg, cae.CAETrainConfig(epochs=5), progress=False)
    f32 = np.asarray(cae.encode(params, cfg, images))
    bf16 = cae.encode(params, dataclasses.replace(cfg, dtype="bfloat16"), images)
    assert bf16.dtype == jnp.float32 and bf16.shape == f32.shape
    err = np.abs(np.asarray(bf16) - f32)
    assert 0 < err.max() <= 0.02, err.max()
    with pytest.raises(ValueError, match="dtype 'float16' must be one of"):
        cae.CAEConfig(dtype="float16")


def test_kernel_blocks_times_each_block_beside_xla_and_refuses_bad_ones(tmp_path, capsys):
    """`python -m benchmarks.kernel_blocks`: XLA's fold with XLA's shading, then both kernels
    at each (items, warps) of the swept kernel, the other at its default; rows appended to
    --jsonl and rendered by --table; a block that is not a power of two, or an unknown
    kernel, is refused in one line before any work."""
    from benchmarks import kernel_blocks as kb
    rows_file, out = tmp_path / "k.jsonl", tmp_path / "B.md"
    kb.main(["--kernel", "shade", "--items", "64,256", "--warps", "1", "--batch", "2",
             "--steps", "1", "--reps", "1", "--jsonl", str(rows_file)])
    rows = [json.loads(line) for line in rows_file.read_text().splitlines()]
    assert [(r["kernel"], r["items"], r["warps"]) for r in rows] == [
        (kb.REFERENCE, None, None), ("shade", 64, 1), ("shade", 256, 1)]
    assert [r["shade_block"] for r in rows[1:]] == [[64, 1], [256, 1]]
    assert all(r["cast_block"] == [256, 4] and r["ms_per_frame"] > 0 and r["commit"]
               for r in rows)
    capsys.readouterr()
    kb.main(["--table", str(rows_file), "--out", str(out)])
    table = capsys.readouterr().out
    assert f"| {kb.REFERENCE} |  |  | 2 |" in table and "| shade | 64 | 1 | 2 |" in table
    assert out.read_text().count("<!-- bench:kernel-blocks -->") == 2
    for bad, msg in ((["--items", "96"], "must be .items per program, warps"),
                     (["--items", "8192"], "at most the frame's 4096 pixels"),
                     (["--warps", "x"], "invalid literal"),
                     (["--kernel", "encoder"], "invalid choice")):
        with pytest.raises(SystemExit):
            kb.main(bad + ["--jsonl", str(tmp_path / "never.jsonl")])
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and re.search(msg, err[0]), err
    assert not (tmp_path / "never.jsonl").exists()


def test_profile_step_rows_name_the_camera_where_it_decides_the_work(tmp_path, monkeypatch,
                                                                     capsys):
    """The row of each target (its program stubbed: this checks the row, not the timing): the
    caster and shader are recorded for the camera's targets and for replay (the camera decides
    the actions it steps), not for physics alone."""
    from benchmarks import profile_step as ps
    monkeypatch.setattr(ps, "program", lambda *args: ((lambda: None), 0.0))
    out = tmp_path / "p.jsonl"
    flags = ["--caster", "primitives_kernel", "--shader", "kernel", "--steps", "1", "--calls",
             "1", "--jsonl", str(out)]
    for target in ("replay", "physics", "camera"):
        ps.main(["--target", target] + flags)
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [(r["target"], r["model"], r["caster"], r["shader"]) for r in rows] == [
        ("replay", "fsrnn", "primitives_kernel", "kernel"), ("physics", None, None, None),
        ("camera", None, "primitives_kernel", "kernel")]
    capsys.readouterr()
