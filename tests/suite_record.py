"""A run of the test suite as a record, and BENCHMARKS.md's table of them.

    python tests/suite_record.py --junit junit.xml [--wall S] [--commit C] [--command CMD]
                                 [--json suite.json]              # what tests/gpu.sh calls
    python tests/suite_record.py --add suite.json [--commit C] [--records FILE] [--out FILE]

The first reads pytest's JUnit XML, prints the counts (and the failed and skipped tests) and
writes one record: card, date, commit, jax, the precision in force, passed / failed / errors /
skipped (the failed and skipped tests named, the skips with their reason), wall time, command.
The second merges records into ``--records`` (default results/bench/test_suite.json; a record
replaces the earlier one of the same card) and renders them as the block ``test-suite`` of
``--out`` (default BENCHMARKS.md), so the table is never edited by hand. Not a test module
(pytest collects ``test_*.py`` only).
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import xml.etree.ElementTree as ET

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RECORDS = os.path.join(ROOT, "results", "bench", "test_suite.json")
BLOCK = "test-suite"
INTRO = ("`bash tests/gpu.sh` (README, \"Running on a GPU\"): the whole suite, notebooks "
         "included where the host has their packages (else they are skipped, and listed with "
         "their reason under the table), with pytest-xdist workers sharing one card (the "
         "command's WORKERS, default 8; each worker's share of the card's memory, "
         "XLA_PYTHON_CLIENT_MEM_FRACTION, default 0.08). The latest run per card, rendered "
         "from results/bench/test_suite.json by `python tests/suite_record.py --add "
         "suite.json`:")


def _skip_reason(skipped: ET.Element) -> str:
    """pytest's reason for a skip: its message, or for a module skipped at collection (message
    "collection skipped") the reason inside the element's text."""
    text = (skipped.text or "").strip()
    if "Skipped: " in text:  # the repr of (path, line, "Skipped: reason")
        reason = text.split("Skipped: ", 1)[1]
        return reason[:-2] if reason[-2:] in ("')", '")') else reason
    return skipped.get("message", "")


def counts(junit: str) -> dict:
    """{'tests', 'passed', 'failed', 'errors', 'skipped', 'failures': [test ids],
    'skips': ["test id: reason"]} of a JUnit XML file (pytest's, xdist workers merged)."""
    root = ET.parse(junit).getroot()
    out = {"tests": 0, "failed": 0, "errors": 0, "skipped": 0, "failures": [], "skips": []}
    for case in root.iter("testcase"):
        out["tests"] += 1
        name = "::".join(filter(None, (case.get("classname"), case.get("name"))))
        if case.find("failure") is not None:
            out["failed"] += 1
            out["failures"].append(name)
        elif case.find("error") is not None:
            out["errors"] += 1
            out["failures"].append(name)
        elif case.find("skipped") is not None:
            out["skipped"] += 1
            out["skips"].append(f"{name}: {_skip_reason(case.find('skipped'))}")
    out["passed"] = out["tests"] - out["failed"] - out["errors"] - out["skipped"]
    return out


def environment() -> dict:
    """Card, jax version and the precision settings of this process's environment."""
    sys.path.insert(0, ROOT)
    from fsrnn_jax import cli  # noqa: F401  first: mujoco's optional-Warp lines filtered

    # isort: split
    import jax

    from benchmarks import report
    from fsrnn_jax import precision
    return {"card": report.device_description(), "jax": jax.__version__,
            "precision": precision.describe({
                "matmul_precision": precision.matmul_precision(),
                "deterministic_ops": precision.deterministic_ops()})}


def record(junit: str, wall: float | None, commit: str, command: str) -> dict:
    return {"date": datetime.date.today().isoformat(), "commit": commit, "command": command,
            "wall_s": wall, **environment(), **counts(junit)}


def _wall(s) -> str:
    return "" if s is None else f"{int(s) // 60}:{int(s) % 60:02d}"


def table(records: list[dict]) -> str:
    if not records:
        return "No run recorded yet."
    head = ["card", "date", "commit", "jax", "float32 matmuls / deterministic ops", "passed",
            "failed", "errors", "skipped", "wall (min:s)", "command"]
    lines = ["| " + " | ".join(head) + " |", "| --- " * 5 + "| ---: " * 5 + "| --- |"]
    for r in records:
        lines.append("| " + " | ".join([
            r["card"], r["date"], f"`{r['commit']}`", r["jax"], r["precision"],
            *(str(r[k]) for k in ("passed", "failed", "errors", "skipped")),
            _wall(r.get("wall_s")), f"`{r['command']}`"]) + " |")
    for title, key in (("Failed tests", "failures"), ("Skipped tests", "skips")):
        listed = [f"- {r['card']}: {', '.join(r[key])}" for r in records if r.get(key)]
        lines += ["", f"{title}:", *listed] if listed else []
    return "\n".join(lines)


def add(paths: list[str], records_path: str, out: str, commit: str | None) -> str:
    """Merge the records of ``paths`` into ``records_path`` and render ``out``'s block."""
    sys.path.insert(0, ROOT)
    from benchmarks import report
    records = json.load(open(records_path)) if os.path.exists(records_path) else []
    for p in paths:
        with open(p) as f:
            new = json.load(f)
        if commit:
            new["commit"] = commit
        records = [r for r in records if r["card"] != new["card"]] + [new]
    os.makedirs(os.path.dirname(os.path.abspath(records_path)), exist_ok=True)
    with open(records_path, "w") as f:
        json.dump(records, f, indent=1)
    text = table(records)
    report.write_block(out, BLOCK, "\n".join(["## The test suite on a GPU", "", INTRO, "",
                                                 text]))
    return text


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--junit", help="pytest's JUnit XML of the run")
    p.add_argument("--wall", type=float, default=None, help="the run's wall seconds")
    p.add_argument("--commit", default=None, help="the commit tested")
    p.add_argument("--command", default="bash tests/gpu.sh", help="the command that ran")
    p.add_argument("--json", default=None, help="write the record here")
    p.add_argument("--add", action="append", default=[], help="a record to merge (repeat)")
    p.add_argument("--records", default=RECORDS)
    p.add_argument("--out", default=os.path.join(ROOT, "BENCHMARKS.md"))
    a = p.parse_args(argv)
    if bool(a.junit) == bool(a.add):
        p.error("give either --junit or --add")
    if a.add:
        print(add(a.add, a.records, a.out, a.commit))
        return 0
    try:
        rec = record(a.junit, a.wall, a.commit or "unknown", a.command.strip())
    except (OSError, ET.ParseError) as e:
        print(f"error: {a.junit}: no readable JUnit XML ({e}); did pytest run?", file=sys.stderr)
        return 1
    print(f"{rec['card']}: {rec['passed']} passed, {rec['failed']} failed, {rec['errors']} "
          f"errors, {rec['skipped']} skipped in {_wall(rec['wall_s'])} ({rec['precision']})")
    for name in rec["failures"]:
        print(f"  FAILED {name}")
    for skip in rec["skips"]:
        print(f"  SKIPPED {skip}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rec, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
