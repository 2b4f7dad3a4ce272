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
WHOLE = {"test_broken.py": "error", "test_skipped_module.py": "skipped",
         "test_cases.py::test_passes": "passed", "test_cases.py::test_fails": "failed",
         "test_cases.py::test_skips": "skipped", "test_cases.py::test_setup_fails": "error",
         "test_cases.py::test_ends_the_run": "passed",
         "test_cases.py::test_after_the_end": "passed"}


def _pytest(tmp_path, *args, end=False, logs="outcomes.jsonl"):
    (tmp_path / "test_cases.py").write_text(CASES)
    (tmp_path / "test_broken.py").write_text("import a_module_that_is_not_there\n")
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
         str(tmp_path / "test_skipped_module.py"), str(tmp_path / "test_cases.py")],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    return run


def test_a_failure_is_kept_when_the_run_is_cut_short(tmp_path):
    run = _pytest(tmp_path, "-p", "no:xdist", end=True)
    assert run.returncode == 3, run.stdout + run.stderr
    text = (tmp_path / "failures.txt").read_text()
    assert text.count("=== ") == 3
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
    assert text.count("=== ") == 3 and "test_cases.py::test_fails (call)" in text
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
    # a's killed run to its last whole entry, b's to its end
    assert got["wall_s"] == pytest.approx(17.0) and got["runs"] == 2


def test_resume_from_a_missing_log_is_refused(tmp_path):
    run = _pytest(tmp_path, "-p", "no:xdist", "--resume", "none.jsonl")
    assert run.returncode == 4 and "--resume none.jsonl: no such outcomes log" in run.stderr
    assert not (tmp_path / "outcomes.jsonl").exists()
