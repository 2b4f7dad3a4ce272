"""tests/run_log.py: a failure's report and every outcome are on disk before the run goes on,
once, in the files named at the start; a resumed run does only what the first did not, and
the two logs read as one complete run."""
import json
import os
import subprocess
import sys

import pytest
import run_log

TESTS = os.path.dirname(os.path.abspath(__file__))

CASES = '''
import os

import pytest


@pytest.fixture
def broken():
    raise RuntimeError("a fixture that fails")


def test_passes():
    pass


def test_fails(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)  # the reports still go to the files named at the start
    value = 2
    assert value == 1, "the value the run should have kept"


def test_skips():
    pytest.skip("not on this host")


def test_setup_fails(broken):
    pass


def test_ends_the_run():  # as a time limit would: no closing summary, no junit.xml
    if os.environ.get("END_THE_RUN"):
        os._exit(3)


def test_after_the_end():
    pass
'''

# the outcome each test of a whole run has, the file's broken neighbour and the skipped module
# included
WHOLE = {"test_broken.py": "error", "test_raises.py": "error", "test_skipped_module.py": "skipped",
         "test_cases.py::test_passes": "passed", "test_cases.py::test_fails": "failed",
         "test_cases.py::test_skips": "skipped", "test_cases.py::test_setup_fails": "error",
         "test_cases.py::test_ends_the_run": "passed",
         "test_cases.py::test_after_the_end": "passed"}


def _pytest(tmp_path, *args, end=False, logs="outcomes.jsonl"):
    (tmp_path / "test_cases.py").write_text(CASES)
    (tmp_path / "test_broken.py").write_text("import a_module_that_is_not_there\n")
    # an exception chain, whose reports from two xdist workers do not compare equal
    (tmp_path / "test_raises.py").write_text("raise RuntimeError('a module that raises')\n")
    (tmp_path / "test_skipped_module.py").write_text(
        "import pytest\npytest.skip('no such host', allow_module_level=True)\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([TESTS, os.environ.get("PYTHONPATH", "")]))
    env.pop("END_THE_RUN", None)
    if end:
        env["END_THE_RUN"] = "1"
    run = subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "run_log", "-p", "no:cacheprovider",
         "--failures-log", "failures.txt", "--outcomes-log", logs, "--rootdir", str(tmp_path),
         "-q", "--continue-on-collection-errors", *args, str(tmp_path / "test_broken.py"),
         str(tmp_path / "test_raises.py"), str(tmp_path / "test_skipped_module.py"),
         str(tmp_path / "test_cases.py")],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    return run


def test_a_failure_is_kept_when_the_run_is_cut_short(tmp_path):
    run = _pytest(tmp_path, "-p", "no:xdist", end=True)
    assert run.returncode == 3, run.stdout + run.stderr
    text = (tmp_path / "failures.txt").read_text()
    assert text.count("=== ") == 4 and "=== test_raises.py (collection)" in text
    assert "=== test_broken.py (collection)" in text and "a_module_that_is_not_there" in text
    assert "=== test_cases.py::test_fails (call)" in text
    assert "the value the run should have kept" in text and "assert 2 == 1" in text
    assert "=== test_cases.py::test_setup_fails (setup)" in text and "a fixture that" in text


def test_outcomes_of_a_run_cut_short_and_its_resumption(tmp_path):
    first = _pytest(tmp_path, "-p", "no:xdist", end=True, logs="first.jsonl")
    assert first.returncode == 3, first.stdout + first.stderr
    got = run_log.read([str(tmp_path / "first.jsonl")])
    # the run ended inside test_ends_the_run: it and the test after it have no outcome
    assert got["outcomes"] == {k: v for k, v in WHOLE.items() if "the_end" not in k
                               and "ends_the_run" not in k}
    assert got["reasons"]["test_cases.py::test_skips"] == "not on this host"
    assert got["reasons"]["test_skipped_module.py"] == "no such host"
    assert set(got["collected"]) == {k for k in WHOLE if "::" in k}
    assert got["runs"] == 1 and got["wall_s"] >= 0
    resumed = _pytest(tmp_path, "-p", "no:xdist", "--resume", "first.jsonl", logs="second.jsonl")
    assert resumed.returncode == 1, resumed.stdout + resumed.stderr  # the broken file again
    assert "2 passed" in resumed.stdout and "4 deselected" in resumed.stdout, resumed.stdout
    both = run_log.read([str(tmp_path / "first.jsonl"), str(tmp_path / "second.jsonl")])
    assert both["outcomes"] == WHOLE and both["runs"] == 2
    assert set(both["collected"]) == {k for k in WHOLE if "::" in k}
    # the same as one whole run's log
    _pytest(tmp_path, "-p", "no:xdist", logs="whole.jsonl")
    assert run_log.read([str(tmp_path / "whole.jsonl")])["outcomes"] == WHOLE


def test_xdist_workers_reports_are_written_once(tmp_path):
    pytest.importorskip("xdist")
    run = _pytest(tmp_path, "-n", "2")
    assert run.returncode == 1, run.stdout + run.stderr
    text = (tmp_path / "failures.txt").read_text()
    assert text.count("=== ") == 4 and "test_cases.py::test_fails (call)" in text
    assert text.count("=== test_raises.py") == 1
    assert "test_broken.py (collection)" in text
    assert "the value the run should have kept" in text
    lines = [json.loads(t) for t in (tmp_path / "outcomes.jsonl").read_text().splitlines()]
    assert [sum(k in e for e in lines) for k in ("start", "collected", "end")] == [1, 1, 1]
    assert sorted(e["test"] for e in lines if "test" in e) == sorted(WHOLE)
    got = run_log.read([str(tmp_path / "outcomes.jsonl")])
    assert got["outcomes"] == WHOLE
    assert got["reasons"]["test_skipped_module.py"] == "no such host"


def test_read_takes_a_tests_worst_outcome_and_a_later_runs_word(tmp_path):
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    a.write_text("\n".join(json.dumps(e) for e in [
        {"start": 100.0}, {"collected": ["t::x", "t::y"]},
        {"test": "t::x", "outcome": "passed", "reason": "", "t": 101.0},
        {"test": "t::x", "outcome": "error", "reason": "", "t": 102.0},  # its teardown
        {"test": "t::y", "outcome": "failed", "reason": "", "t": 110.0}]) + '\n{"test": "t::')
    b.write_text("\n".join(json.dumps(e) for e in [
        {"start": 200.0}, {"test": "t::y", "outcome": "passed", "reason": "", "t": 205.5},
        {"end": 207.0}]))
    got = run_log.read([str(a), str(b)])
    assert got["outcomes"] == {"t::x": "error", "t::y": "passed"}
    # a file broken in one part and mended by the next: its tests' outcomes, not its error
    c, d = tmp_path / "c.jsonl", tmp_path / "d.jsonl"
    c.write_text(json.dumps({"test": "t.py", "outcome": "error", "reason": "collection",
                             "t": 1.0}) + "\n")
    d.write_text("".join(json.dumps(e) + "\n" for e in [
        {"collected": ["t.py::z"]}, {"test": "t.py::z", "outcome": "passed", "reason": "",
                                     "t": 2.0}]))
    assert run_log.read([str(c), str(d)])["outcomes"] == {"t.py::z": "passed"}
    assert run_log.read([str(c)])["outcomes"] == {"t.py": "error"}
    # a's killed run to its last whole entry, b's to its end
    assert got["wall_s"] == pytest.approx(17.0) and got["runs"] == 2


def test_resume_from_a_missing_log_is_refused(tmp_path):
    run = _pytest(tmp_path, "-p", "no:xdist", "--resume", "none.jsonl")
    assert run.returncode == 4 and "--resume none.jsonl: no such outcomes log" in run.stderr
    assert not (tmp_path / "outcomes.jsonl").exists()


GPU_SH_CASES = {
    "test_a.py": "def test_one():\n    pass\n\n\ndef test_two():\n    pass\n",
    # test_sleeps outlasts LIMIT unless told not to
    "test_b.py": ("import os\nimport time\n\n\ndef test_sleeps():\n"
                  "    if not os.environ.get('NO_SLEEP'):\n        time.sleep(300)\n\n\n"
                  "def test_after():\n    pass\n"),
}


def _gpu_sh(repo, out, **env):
    run_env = dict(os.environ, JAX_PLATFORMS="cpu", WORKERS="2", OUT=out, COMMIT="c0", **env)
    for key in ("LIMIT", "RESUME", "NO_SLEEP"):
        if key not in env:
            run_env.pop(key, None)
    return subprocess.run(["bash", "tests/gpu.sh", "-p", "no:cacheprovider"], cwd=repo,
                          env=run_env, capture_output=True, text=True, timeout=400)


def test_gpu_sh_runs_the_suite_in_parts_and_keeps_each_parts_log(tmp_path):
    """tests/gpu.sh on the CPU, on a suite of its own: a part stopped by LIMIT keeps what ran,
    a part resumed from it runs the rest, and the record counts both parts as one run."""
    pytest.importorskip("xdist")
    repo = tmp_path / "repo"
    (repo / "tests").mkdir(parents=True)
    (repo / "experiments").mkdir()
    (repo / "pytest.ini").write_text("[pytest]\n")
    root = os.path.dirname(TESTS)
    for name in ("tests/gpu.sh", "tests/run_log.py", "tests/suite_record.py",
                 "experiments/gpu_env.sh"):
        (repo / name).write_text(open(os.path.join(root, name)).read())
    (repo / "tests" / "conftest.py").write_text(
        "from run_log import (  # noqa: F401\n    pytest_addoption, pytest_collection_finish,\n"
        "    pytest_collection_modifyitems, pytest_collectreport, pytest_configure,\n"
        "    pytest_runtest_logreport, pytest_sessionfinish,\n"
        "    pytest_xdist_node_collection_finished)\n")
    for name, text in GPU_SH_CASES.items():
        (repo / "tests" / name).write_text(text)
    first = _gpu_sh(repo, "p1", LIMIT="20")  # the workers start and test_a runs well within
    assert first.returncode == 124, first.stdout + first.stderr
    rec = json.loads((repo / "p1" / "suite.json").read_text())
    assert (rec["passed"], rec["not_run"], rec["runs"]) == (2, 2, 1), rec
    log = (repo / "p1" / "outcomes.jsonl").read_text()
    # a part may not write into the folder of a log it resumes from
    same = _gpu_sh(repo, "p1", RESUME="p1/outcomes.jsonl")
    assert same.returncode == 2 and "give each part its own OUT" in same.stderr
    assert (repo / "p1" / "outcomes.jsonl").read_text() == log
    second = _gpu_sh(repo, "p2", RESUME="p1/outcomes.jsonl", NO_SLEEP="1")
    assert second.returncode == 0, second.stdout + second.stderr
    rec = json.loads((repo / "p2" / "suite.json").read_text())
    assert (rec["tests"], rec["passed"], rec["not_run"], rec["runs"]) == (4, 4, 0, 2), rec
    assert 'RESUME="p1/outcomes.jsonl"' in rec["command"]
    # a third part given both logs has nothing left to run; its record is still whole
    third = _gpu_sh(repo, "p3", RESUME="p1/outcomes.jsonl p2/outcomes.jsonl")
    assert third.returncode == 5, third.stdout + third.stderr
    rec = json.loads((repo / "p3" / "suite.json").read_text())
    assert (rec["tests"], rec["passed"], rec["not_run"], rec["runs"]) == (4, 4, 0, 3), rec
