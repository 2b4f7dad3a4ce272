"""Logs of a test run that a run cut short keeps, and resuming a run from them.

pytest prints tracebacks only in its closing summary, and junit.xml is written at the end, so a
run stopped by a time limit (tests/gpu.sh under ``timeout``) would keep neither why its tests
failed nor which ran. Each log here is appended to as the run goes, each entry written and
flushed before the next test's; with pytest-xdist the controller writes the workers' reports,
so each entry is written once.

- ``--failures-log FILE``: each failure's report, one block per failure: the test's (or the
  file's) id, the phase that failed (collection, setup, call, teardown) and its long report.
- ``--outcomes-log FILE``: JSON lines. ``{"start": t}`` when the run starts (``t`` seconds
  since the epoch); ``{"collected": [ids]}`` once the tests are collected (after any
  deselection); then one line per outcome as it is known: ``{"test": id, "outcome": o,
  "reason": r, "t": t}``, ``o`` one of ``OUTCOMES`` (a test failing in setup or teardown is an
  error; a skipped module's or a broken file's id is the file's); ``{"end": t}`` when pytest
  ends, after an interrupt (SIGINT) too, but not after a kill.
- ``--resume FILE`` (repeatable: every earlier part's log): deselects the tests that those
  outcomes logs already give an outcome, so a run does only what the earlier parts did not
  finish. ``read`` merges the parts' logs into one run's counts (tests/suite_record.py).

The hooks are imported by tests/conftest.py; ``-p run_log`` loads them where that conftest is
not (loading both defines the options twice, which pytest refuses).
"""
from __future__ import annotations

import os
import time

import pytest

from fsrnn_jax import jsonl

OUTCOMES = ("passed", "failed", "error", "skipped")
# a test with several outcomes (a pass, then a teardown error) counts as its worst, as JUnit
# XML does: a failure before an error
_RANK = {"passed": 0, "skipped": 1, "error": 2, "failed": 3}

_FILES: dict[str, str] = {}  # option -> absolute path; empty in xdist workers
_COLLECTED_FROM_A_WORKER: list[bool] = []  # the controller has written the collected ids
_COLLECTION_REPORTED: set[str] = set()  # files whose failed or skipped collection is written


def pytest_addoption(parser):
    parser.addoption("--failures-log", metavar="FILE", default=None,
                     help="append each failure's report to FILE as it happens")
    parser.addoption("--outcomes-log", metavar="FILE", default=None,
                     help="append each test's outcome to FILE as a JSON line as it is known")
    parser.addoption("--resume", metavar="FILE", action="append", default=[],
                     help="deselect the tests that the outcomes log FILE gives an outcome "
                          "(repeat for each earlier part)")


def pytest_configure(config):
    _FILES.clear()
    _COLLECTED_FROM_A_WORKER.clear()
    _COLLECTION_REPORTED.clear()
    for resume in config.getoption("--resume", None) or []:
        if not os.path.isfile(resume):
            raise pytest.UsageError(f"--resume {resume}: no such outcomes log")
    if hasattr(config, "workerinput"):  # a worker's reports reach its controller, which writes
        return
    # the paths as given at the start, whatever folder a test later changes into
    for opt in ("--failures-log", "--outcomes-log"):
        path = config.getoption(opt, None)
        if path:
            _FILES[opt] = os.path.abspath(path)
    if "--outcomes-log" in _FILES:
        _line({"start": time.time()})


def _line(entry: dict) -> None:
    jsonl.append(_FILES["--outcomes-log"], entry)


def _failure(nodeid: str, phase: str, text: str) -> None:
    with open(_FILES["--failures-log"], "a") as f:
        f.write(f"=== {nodeid} ({phase})\n{text.rstrip()}\n\n")


def _skip_reason(report) -> str:
    if hasattr(report, "wasxfail"):
        return f"xfail: {report.wasxfail}" if report.wasxfail else "xfail"
    longrepr = report.longrepr
    if isinstance(longrepr, (tuple, list)) and len(longrepr) == 3:  # (path, line, "Skipped: …")
        return longrepr[2].removeprefix("Skipped: ")
    return str(longrepr)


def _outcome(report) -> str | None:
    """The outcome one phase's report gives its test, or None (a setup or teardown that
    passed)."""
    if report.failed:
        return "failed" if report.when == "call" else "error"
    if report.skipped:
        return "skipped"
    return "passed" if report.when == "call" else None


def pytest_runtest_logreport(report):
    if "--failures-log" in _FILES and report.failed:
        _failure(report.nodeid, report.when, report.longreprtext)
    if "--outcomes-log" in _FILES:
        outcome = _outcome(report)
        if outcome:
            _line({"test": report.nodeid, "outcome": outcome,
                   "reason": _skip_reason(report) if outcome == "skipped" else "",
                   "t": time.time()})


def pytest_collectreport(report):
    # xdist passes on each worker's failed collection of a file unless the reports' longrepr
    # objects compare equal, which an exception chain's (compared by identity) do not: one
    # entry per file
    if not _FILES or report.passed or report.nodeid in _COLLECTION_REPORTED:
        return
    _COLLECTION_REPORTED.add(report.nodeid)
    if "--failures-log" in _FILES and report.failed:
        _failure(report.nodeid, "collection", report.longreprtext)
    if "--outcomes-log" in _FILES:
        _line({"test": report.nodeid, "outcome": "error" if report.failed else "skipped",
               "reason": _skip_reason(report) if report.skipped else "collection",
               "t": time.time()})


def pytest_sessionfinish(session):
    if "--outcomes-log" in _FILES:  # also after an interrupt (pytest's Ctrl-C path)
        _line({"end": time.time()})


def pytest_collection_modifyitems(config, items):
    resume = config.getoption("--resume", None)
    if not resume:
        return
    done = set(read(resume)["outcomes"])
    keep = [item for item in items if item.nodeid not in done]
    if len(keep) < len(items):
        config.hook.pytest_deselected(items=[item for item in items if item.nodeid in done])
        items[:] = keep


def pytest_collection_finish(session):
    # not called in an xdist controller, which collects nothing (its workers' ids come below)
    if "--outcomes-log" in _FILES:
        _line({"collected": [item.nodeid for item in session.items]})


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_node_collection_finished(node, ids):
    # every worker collects the same tests; the first one's list is written
    if "--outcomes-log" in _FILES and not _COLLECTED_FROM_A_WORKER:
        _COLLECTED_FROM_A_WORKER.append(True)
        _line({"collected": list(ids)})


def read(paths: list[str]) -> dict:
    """The merged outcomes logs of one run and its resumptions, in order:
    ``{'collected': [ids] or None, 'outcomes': {id: outcome}, 'reasons': {id: reason},
    'runs': n, 'wall_s': s}``; ``collected`` is None when no log got as far as its collection's
    end (then which tests were not run is unknown). A later log's outcome of a test replaces an
    earlier one's, and a file that failed to collect in one log and whose tests a later log
    collected has no outcome of its own; within a log a test counts as its worst outcome.
    ``wall_s`` sums each log's time from its start to its end (a killed run's: to its last
    entry). A last line cut off by a kill is ignored (`fsrnn_jax.jsonl.read`)."""
    collected: dict[str, None] | None = None
    outcomes: dict[str, str] = {}
    reasons: dict[str, str] = {}
    wall = 0.0
    for path in paths:
        start = last = None
        here: dict[str, str] = {}
        collected_here: list[str] = []
        for entry in jsonl.read(path):
            if "start" in entry:
                start = last = entry["start"]
            elif "end" in entry:
                last = entry["end"]
            elif "collected" in entry:
                collected = {**(collected or {}), **dict.fromkeys(entry["collected"])}
                collected_here += entry["collected"]
            elif "test" in entry:
                test, o = entry["test"], entry["outcome"]
                if test not in here or _RANK[o] > _RANK[here[test]]:
                    here[test] = o
                    reasons[test] = entry["reason"]
                last = entry["t"]
        files = {t.split("::", 1)[0] for t in collected_here}
        for stale in [t for t in outcomes if t in files and t not in here]:
            del outcomes[stale]  # collected now: its tests have their own outcomes
        outcomes.update(here)
        if start is not None:
            wall += last - start
    return {"collected": None if collected is None else list(collected), "outcomes": outcomes,
            "reasons": reasons, "runs": len(paths), "wall_s": wall}
