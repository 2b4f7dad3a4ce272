"""The precision policy (fsrnn_jax/precision.py), the tests' backend-aware comparisons
(tests/tolerances.py), the camera's pinned precision, the repeat comparison and tables of
benchmarks/precision.py, and the suite's record (tests/suite_record.py)."""
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import suite_record
import tolerances

from benchmarks import precision as bench_precision
from fsrnn_jax import precision

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_settings_from_the_environment():
    assert precision.POLICY in precision.PRECISIONS
    assert precision.matmul_precision({}) == precision.POLICY
    assert precision.matmul_precision({"FSRNN_MATMUL_PRECISION": " Highest "}) == "highest"
    # JAX's own variable is kept where ours is unset, and ours wins over it
    assert precision.matmul_precision({"JAX_DEFAULT_MATMUL_PRECISION": "float32"}) == "float32"
    assert precision.matmul_precision({"JAX_DEFAULT_MATMUL_PRECISION": "float32",
                                       "FSRNN_MATMUL_PRECISION": "default"}) == "default"
    with pytest.raises(ValueError, match="FSRNN_MATMUL_PRECISION='fast'"):
        precision.matmul_precision({"FSRNN_MATMUL_PRECISION": "fast"})
    assert precision.deterministic_ops({"FSRNN_DETERMINISTIC_OPS": "1"})
    assert not precision.deterministic_ops({"FSRNN_DETERMINISTIC_OPS": "0"})
    assert not precision.deterministic_ops({})
    with pytest.raises(ValueError, match="FSRNN_DETERMINISTIC_OPS"):
        precision.deterministic_ops({"FSRNN_DETERMINISTIC_OPS": "maybe"})


def test_xla_flags_add_the_flag_once_and_keep_a_set_value():
    flag = precision.DETERMINISTIC_FLAG
    assert precision.xla_flags("", True) == flag
    assert precision.xla_flags("--a=1", True) == f"--a=1 {flag}"
    assert precision.xla_flags(f"--a=1 {flag}", True) == f"--a=1 {flag}"
    assert precision.xla_flags("--xla_gpu_deterministic_ops=false", True) == \
        "--xla_gpu_deterministic_ops=false"
    assert precision.xla_flags("--a=1", False) == "--a=1"


def test_deterministic_ops_refused_once_the_backend_runs(monkeypatch):
    jax.devices()  # the backend has started
    monkeypatch.setenv("XLA_FLAGS", "")
    before = jax.config.jax_default_matmul_precision
    with pytest.raises(ValueError, match="already started"):
        precision.apply({"FSRNN_DETERMINISTIC_OPS": "1"})
    assert os.environ["XLA_FLAGS"] == "" and jax.config.jax_default_matmul_precision == before


def test_apply_in_a_fresh_process_sets_both_and_cli_applies_it():
    """Importing fsrnn_jax.cli applies the environment's choice before any computation: the
    flag lands in XLA_FLAGS, a matmul's jaxpr carries HIGHEST; a bad value exits 2 with one
    line."""
    code = ("import os, jax, jax.numpy as jnp\n"
            "from fsrnn_jax import cli, precision\n"
            "print(precision.in_force(), os.environ['XLA_FLAGS'])\n"
            "print(jax.make_jaxpr(lambda a: a @ a)(jnp.ones((2, 2))))\n")
    env = {**os.environ, "FSRNN_MATMUL_PRECISION": "highest", "FSRNN_DETERMINISTIC_OPS": "1",
           "XLA_FLAGS": "", "JAX_PLATFORMS": "cpu"}
    r = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr
    assert "{'matmul_precision': 'highest', 'deterministic_ops': True}" in r.stdout
    assert precision.DETERMINISTIC_FLAG in r.stdout and "HIGHEST" in r.stdout
    env["FSRNN_MATMUL_PRECISION"] = "fast"
    r = subprocess.run([sys.executable, "-c", "import fsrnn_jax.cli"], env=env, cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        "error: FSRNN_MATMUL_PRECISION='fast': choose one of default, highest"]


def test_describe_and_in_force():
    state = precision.in_force()
    assert set(state) == {"matmul_precision", "deterministic_ops"}
    assert precision.describe({"matmul_precision": "highest", "deterministic_ops": True}) == \
        "float32 matmuls: highest (full float32); XLA deterministic ops: on"
    with jax.default_matmul_precision("highest"):
        assert precision.in_force()["matmul_precision"] == "highest"


def _dot_precisions(jaxpr) -> list:
    """The precision of every dot_general in a jaxpr, sub-jaxprs (scan, cond, pjit) included."""
    out = []
    for e in jaxpr.eqns:
        if e.primitive.name == "dot_general":
            out.append(e.params["precision"])
        for p in e.params.values():
            for sub in (p if isinstance(p, (list, tuple)) else [p]):
                if isinstance(sub, jax.extend.core.ClosedJaxpr):
                    out += _dot_precisions(sub.jaxpr)
                elif isinstance(sub, jax.extend.core.Jaxpr):
                    out += _dot_precisions(sub)
    return out


@pytest.mark.parametrize("caster", ["mjx", "primitives"])
def test_camera_casts_in_full_float32_whatever_the_policy(caster):
    """envs/camera.py pins its rays' changes of frame to HIGHEST even under the default
    precision (at TF32 the same state rendered differently in a batched and an unbatched
    program); a matmul outside it keeps the precision in force. The primitives caster has no
    dot at all: its changes of frame are multiply-adds, which XLA fuses into the cast
    (envs/raycast.py), and which no matmul precision rounds."""
    import dataclasses

    from conftest_env import small_env

    from envs import camera
    env = small_env()
    cfg = dataclasses.replace(env.config.camera_config, caster=caster)
    data = jax.eval_shape(env.initial_data, jax.random.PRNGKey(0), jnp.int32(0))
    with jax.default_matmul_precision(None):
        jaxpr = jax.make_jaxpr(lambda d: camera.cast(env.mjx_model, d, cfg))(data).jaxpr
        plain = jax.make_jaxpr(lambda a: a @ a)(jnp.ones((2, 2))).jaxpr
    highest = (jax.lax.Precision.HIGHEST, jax.lax.Precision.HIGHEST)
    found = _dot_precisions(jaxpr)
    assert all(p == highest for p in found), set(map(str, found))
    assert bool(found) == (caster == "mjx"), set(map(str, found))
    assert _dot_precisions(plain) == [None]


def test_full_float32_and_tol_follow_the_backend(monkeypatch):
    with tolerances.full_float32():
        expected = None if tolerances.ON_CPU else "highest"
        assert jax.config.jax_default_matmul_precision in (expected, "highest")
    monkeypatch.setattr(tolerances, "ON_CPU", True)
    assert tolerances.tol(1e-6, 1e-7) == {"rtol": 1e-6, "atol": 1e-7}
    assert tolerances.edge_allowance(10**6) == 0
    monkeypatch.setattr(tolerances, "ON_CPU", False)
    assert tolerances.tol(1e-6, 1e-7) == {"rtol": tolerances.GPU_FLOAT32_RTOL, "atol": 1e-7}
    assert tolerances.tol(1e-3) == {"rtol": 1e-3, "atol": 0.0}
    assert tolerances.edge_allowance(100) == tolerances.GPU_EDGE_PIXELS_MIN
    assert tolerances.edge_allowance(10**5) == 100
    with tolerances.full_float32():
        assert jax.config.jax_default_matmul_precision == "highest"
        x = jnp.ones((2, 2))
        assert "HIGHEST" in str(jax.make_jaxpr(lambda a: a @ a)(x))


def test_assert_images_match_edges_and_the_rest(monkeypatch):
    rng = np.random.default_rng(0)
    want = rng.integers(0, 256, (2, 16, 16, 3)).astype(np.uint8)
    got = want.copy()
    got[0, 3, 4] = 255 - got[0, 3, 4]  # one edge pixel, by a lot
    monkeypatch.setattr(tolerances, "ON_CPU", True)
    tolerances.assert_images_match(want, want)
    with pytest.raises(AssertionError, match="1 of 512 pixels differ by more than 0"):
        tolerances.assert_images_match(got, want)
    monkeypatch.setattr(tolerances, "ON_CPU", False)
    tolerances.assert_images_match(got, want)  # GPU: up to 8 edge pixels here
    many = got.copy()
    many[1, :8, 0] = want[1, :8, 0] ^ 0x80  # eight more pixels, by 128
    with pytest.raises(AssertionError, match="9 of 512 pixels"):
        tolerances.assert_images_match(many, want)
    # the rest held to the CPU's bound: off by one, in at most max_fraction of the values
    off = want.astype(int)
    off[..., 0] = np.clip(off[..., 0] + 1, 0, 254)
    off = off.astype(np.uint8)
    tolerances.assert_images_match(off, want, max_diff=1)
    with pytest.raises(AssertionError, match="of the values"):
        tolerances.assert_images_match(off, want, max_diff=1, max_fraction=1e-3)


def _write_run(root, value=1.0, extra_key=False, date="2026-01-01"):
    os.makedirs(root / "work" / "demos")
    os.makedirs(root / "work" / "eval")
    np.savez(root / "work" / "demos" / "set0.npz", images=np.zeros((2, 3), np.uint8))
    arrays = {"mean": np.array([0.5, value], np.float32), "chosen": np.array([1, 2])}
    if extra_key:
        arrays["var"] = np.ones(2)
    np.savez(root / "work" / "eval" / "fsrnn.npz", **arrays)
    os.makedirs(root / "results")
    json.dump({"date": date, "wall_s": {"total": 3.0}, "rows": [{"success": value}]},
              open(root / "results" / "results.json", "w"))


def test_compare_runs_bitwise_with_timings_left_out(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    _write_run(a)
    _write_run(b, date="2026-02-02")  # only a volatile key differs
    same = bench_precision.compare_runs(str(a), str(b))
    assert same["identical"] and same["compared"] == 4 and not same["missing"]
    c = tmp_path / "c"
    _write_run(c, value=1.25, extra_key=True)
    np.savez(c / "work" / "demos" / "set1.npz", images=np.zeros(1))
    diff = bench_precision.compare_runs(str(a), str(c))
    assert not diff["identical"] and diff["missing"] == [os.path.join("work", "demos",
                                                                      "set1.npz")]
    items = [(d["item"], d["key"]) for d in diff["differing"]]
    # pipeline order: eval before results.json
    assert items == [(os.path.join("work", "eval", "fsrnn.npz"), "mean"),
                     (os.path.join("work", "eval", "fsrnn.npz"), "var"),
                     (os.path.join("results", "results.json"), "/rows/0/success")]
    assert diff["differing"][0]["differing"] == 1 and diff["differing"][0]["max_abs"] == 0.25
    assert diff["differing"][1]["only_in"] == "b"
    assert diff["differing"][2] == {"item": os.path.join("results", "results.json"),
                                    "key": "/rows/0/success", "a": 1.0, "b": 1.25}
    nan = np.array([np.nan, 1.0])
    assert bench_precision._array_diff(nan, nan.copy()) is None
    objs = np.array([{"a": 1}, None], dtype=object)
    assert bench_precision._array_diff(objs, objs.copy()) is None
    assert bench_precision._array_diff(objs, np.array([{"a": 2}, None], dtype=object)) == {
        "differing": 2}


def test_summary_tables_and_render(tmp_path):
    arm = {"arm": "default", "process_wall_s": 50.0, "fused": {"control_steps_per_s": 291e3},
           "camera": {"values_differing": 0.0, "max_diff": 0},
           "study": {"models": {m: {"val_nll_mean": -1.5, "success_mean": 0.5}
                                for m in ("srnn", "fsrnn")}}}
    res = {"meta": {"device": "NVIDIA H100 x1", "jax": "0.11.2", "date": "d", "sizes_name": "gpu",
                    "command": "python -m benchmarks.precision"},
           "arms": [arm, {"arm": "highest", "error": "exit 1: boom", "process_wall_s": 1.0}],
           "repeat": [{"mode": "default", "study": "mini", "cache": "shared",
                       "runs": [{"wall_s": 90.0}, {"wall_s": 30.0}],
                       "identical": False, "compared": 10,
                       "differing": [{"item": "work/eval/x.npz", "key": "mean"}]}]}
    text = bench_precision._summary_tables(res)
    assert "| default | 291,000 | 0.00%, 0 | -1.500 | -1.500 | 0.50 | 0.50 | 50 |" in text
    assert "| highest | exit 1: boom |" in text
    assert ("| default (mini, shared cache) | 90 | 30 | no | 10 | 1 (first: work/eval/x.npz "
            "mean) |") in text
    path = tmp_path / "p.json"
    path.write_text(json.dumps(res))
    out = tmp_path / "B.md"
    bench_precision.render([str(path)], str(out))
    md = out.read_text()
    assert md.count("<!-- bench:precision:nvidia-h100-x1 -->") == 2 and text in md
    # two runs (arms apart from the repeat) render as one table
    fused_only = {**res, "repeat": []}
    repeat_only = {"meta": {**res["meta"], "command": "c2", "device": None}, "arms": [],
                   "repeat": res["repeat"]}
    parts = [tmp_path / "a.json", tmp_path / "b.json"]
    for q, r in zip(parts, (fused_only, repeat_only), strict=True):
        q.write_text(json.dumps(r))
    assert bench_precision.render([str(q) for q in parts], str(out)) == text
    assert "`python -m benchmarks.precision` and `c2`" in out.read_text()


def test_suite_record_counts_and_table(tmp_path):
    first, second = tmp_path / "first.jsonl", tmp_path / "second.jsonl"
    lines = [{"start": 1000.0},
             {"collected": ["tests/test_a.py::test_ok", "tests/test_a.py::test_bad",
                            "tests/test_b.py::test_err", "tests/test_b.py::test_skip",
                            "tests/test_b.py::test_late", "tests/test_c.py::test_never"]},
             {"test": "tests/test_nb.py", "outcome": "skipped",
              "reason": "could not import 'nbformat'", "t": 1001.0},
             {"test": "tests/test_a.py::test_ok", "outcome": "passed", "reason": "", "t": 1100.0},
             {"test": "tests/test_a.py::test_bad", "outcome": "failed", "reason": "", "t": 1150.0},
             {"test": "tests/test_b.py::test_err", "outcome": "error", "reason": "", "t": 1200.0},
             {"test": "tests/test_b.py::test_skip", "outcome": "skipped", "reason": "no GPU",
              "t": 1205.0}]
    first.write_text("".join(json.dumps(e) + "\n" for e in lines))
    # cut short: two collected tests have no outcome
    c = suite_record.counts([str(first)])
    assert (c["tests"], c["passed"], c["failed"], c["errors"], c["skipped"], c["not_run"],
            c["runs"], c["wall_s"]) == (7, 1, 1, 1, 2, 2, 1, 205.0)
    # resumed: the second run collects the rest and finishes it
    second.write_text("".join(json.dumps(e) + "\n" for e in [
        {"start": 2000.0},
        {"collected": ["tests/test_b.py::test_late", "tests/test_c.py::test_never"]},
        {"test": "tests/test_b.py::test_late", "outcome": "passed", "reason": "", "t": 2050.0},
        {"test": "tests/test_c.py::test_never", "outcome": "passed", "reason": "", "t": 2100.0}]))
    c = suite_record.counts([str(first), str(second)])
    assert (c["tests"], c["passed"], c["failed"], c["errors"], c["skipped"], c["not_run"],
            c["runs"], c["wall_s"]) == (7, 3, 1, 1, 2, 0, 2, 305.0)
    assert c["failures"] == ["tests/test_a.py::test_bad", "tests/test_b.py::test_err"]
    assert c["skips"] == ["tests/test_nb.py: could not import 'nbformat'",
                          "tests/test_b.py::test_skip: no GPU"]
    rec = {"card": "NVIDIA H100 x1", "date": "d", "commit": "abc", "jax": "0.11.2",
           "precision": "p", "command": "bash tests/gpu.sh", **c}
    path = tmp_path / "suite.json"
    path.write_text(json.dumps(rec))
    out, records = tmp_path / "B.md", tmp_path / "r.json"
    text = suite_record.add([str(path)], str(records), str(out), "def")
    assert "| NVIDIA H100 x1 | d | `def` | 0.11.2 | p | 3 | 1 | 1 | 2 | 0 | 5:05 (2 runs) |" in text
    assert ("Failed tests:\n- NVIDIA H100 x1: tests/test_a.py::test_bad, "
            "tests/test_b.py::test_err") in text
    assert "Skipped tests:\n- NVIDIA H100 x1: tests/test_nb.py: could not import " in text
    # a record written before skips, resumed runs and "not run" were kept renders without them
    for key in ("skips", "runs", "not_run"):
        del rec[key]
    old = suite_record.table([rec])
    assert "Skipped" not in old and "| 2 | 0 | 5:05 | `bash" in old
    suite_record.add([str(path)], str(records), str(out), None)  # same card: replaced
    assert len(json.loads(records.read_text())) == 1
    assert out.read_text().count("<!-- bench:test-suite -->") == 2
    assert suite_record.table([]) == "No run recorded yet."
    # the command gpu.sh calls: one record of both runs; a missing log is refused
    made = tmp_path / "made.json"
    assert suite_record.main(["--outcomes", str(first), "--outcomes", str(second), "--commit",
                              "c1", "--json", str(made)]) == 0
    written = json.loads(made.read_text())
    assert (written["commit"], written["passed"], written["not_run"], written["runs"]) == \
        ("c1", 3, 0, 2)
    assert suite_record.main(["--outcomes", str(tmp_path / "none.jsonl")]) == 1
    # stopped before its collection ended: which tests were not run is unknown, not none
    early = tmp_path / "early.jsonl"
    early.write_text('{"start": 5.0}\n{"end": 9.0}\n')
    c = suite_record.counts([str(early)])
    assert (c["tests"], c["not_run"], c["wall_s"]) == (0, None, 4.0)
    assert "| 0 | 0 | 0 | 0 | unknown | 0:04 |" in suite_record.table([{**rec, **c}])
