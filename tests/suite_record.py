"""A run of the test suite as a record, and BENCHMARKS.md's table of them.

    python tests/suite_record.py --outcomes outcomes.jsonl [--outcomes more.jsonl] [--commit C]
                                 [--command CMD] [--json suite.json]   # what tests/gpu.sh calls
    python tests/suite_record.py --add suite.json [--commit C] [--records FILE] [--out FILE]

The first reads the run's outcomes logs (``pytest --outcomes-log``, tests/run_log.py: a run
and, in order, the runs that resumed it), prints the counts (and the failed and skipped tests)
and writes one record: card, date, commit, jax, the precision in force, passed / failed /
errors / skipped / not run (collected but given no outcome: a run cut short and not resumed),
the failed and skipped tests named (the skips with their reason), the runs and their summed wall
time, and the command. The second merges records into ``--records`` (default
results/bench/test_suite.json; a record replaces the earlier one of the same card) and renders
them as the block ``test-suite`` of ``--out`` (default BENCHMARKS.md), so the table is never
edited by hand. Not a test module (pytest collects ``test_*.py`` only).
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import sys

import run_log

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RECORDS = os.path.join(ROOT, "results", "bench", "test_suite.json")
BLOCK = "test-suite"
INTRO = ("`bash tests/gpu.sh` (README, \"Running on a GPU\"): the whole suite, notebooks "
         "included where the host has their packages (else they are skipped, and listed with "
         "their reason under the table), with pytest-xdist workers sharing one card (the "
         "command's WORKERS, default 8; each worker's share of the card's memory, "
         "XLA_PYTHON_CLIENT_MEM_FRACTION, default 0.08); a run cut short by its LIMIT and "
         "resumed (RESUME) is one record, its wall time the runs' sum. The latest run per "
         "card, rendered from results/bench/test_suite.json by `python tests/suite_record.py "
         "--add suite.json`:")


def counts(logs: list[str]) -> dict:
    """{'tests', 'passed', 'failed', 'errors', 'skipped', 'not_run', 'failures': [test ids],
    'skips': ["test id: reason"], 'runs', 'wall_s'} of a run's outcomes logs (its resumptions
    after it). 'tests' counts the collected tests and the files that failed or skipped at
    collection; 'not_run' is None when no log says what was collected (stopped before)."""
    got = run_log.read(logs)
    outcomes, reasons = got["outcomes"], got["reasons"]
    collected = got["collected"] or []
    out = {"tests": len(set(collected) | set(outcomes)), "runs": got["runs"],
           "wall_s": round(got["wall_s"], 1)}
    for key, outcome in (("passed", "passed"), ("failed", "failed"), ("errors", "error"),
                         ("skipped", "skipped")):
        out[key] = sum(o == outcome for o in outcomes.values())
    out["not_run"] = (None if got["collected"] is None
                      else sum(t not in outcomes for t in got["collected"]))
    out["failures"] = [t for t, o in outcomes.items() if o in ("failed", "error")]
    out["skips"] = [f"{t}: {reasons[t]}" for t, o in outcomes.items() if o == "skipped"]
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


def record(logs: list[str], commit: str, command: str) -> dict:
    return {"date": datetime.date.today().isoformat(), "commit": commit, "command": command,
            **environment(), **counts(logs)}


def _not_run(r: dict) -> str:
    # records made before runs could be resumed are of whole runs: none not run
    return "unknown" if r.get("not_run", 0) is None else str(r.get("not_run", 0))


def _wall(r: dict) -> str:
    s = r.get("wall_s")
    runs = f" ({r['runs']} runs)" if r.get("runs", 1) > 1 else ""
    return "" if s is None else f"{int(s) // 60}:{int(s) % 60:02d}{runs}"


def table(records: list[dict]) -> str:
    if not records:
        return "No run recorded yet."
    head = ["card", "date", "commit", "jax", "float32 matmuls / deterministic ops", "passed",
            "failed", "errors", "skipped", "not run", "wall (min:s)", "command"]
    lines = ["| " + " | ".join(head) + " |", "| --- " * 5 + "| ---: " * 6 + "| --- |"]
    for r in records:
        lines.append("| " + " | ".join([
            r["card"], r["date"], f"`{r['commit']}`", r["jax"], r["precision"],
            *(str(r[k]) for k in ("passed", "failed", "errors", "skipped")), _not_run(r),
            _wall(r), f"`{r['command']}`"]) + " |")
    for title, key in (("Failed tests", "failures"), ("Skipped tests", "skips")):
        listed = [f"- {r['card']}: {', '.join(r[key])}" for r in records if r.get(key)]
        lines += ["", f"{title}:", *listed] if listed else []
    return "\n".join(lines)


def add(paths: list[str], records_path: str, out: str, commit: str | None) -> str:
    """Merge the records of ``paths`` into ``records_path`` and render ``out``'s block."""
    sys.path.insert(0, ROOT)
    from benchmarks import report
    from fsrnn_jax import atomic
    records = json.load(open(records_path)) if os.path.exists(records_path) else []
    for p in paths:
        with open(p) as f:
            new = json.load(f)
        if commit:
            new["commit"] = commit
        records = [r for r in records if r["card"] != new["card"]] + [new]
    atomic.write_text(records_path, json.dumps(records, indent=1))
    text = table(records)
    report.write_block(out, BLOCK, "\n".join(["## The test suite on a GPU", "", INTRO, "",
                                                 text]))
    return text


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--outcomes", action="append", default=[],
                   help="an outcomes log of the run (repeat: the run, then its resumptions)")
    p.add_argument("--commit", default=None, help="the commit tested")
    p.add_argument("--command", default="bash tests/gpu.sh", help="the command that ran")
    p.add_argument("--json", default=None, help="write the record here")
    p.add_argument("--add", action="append", default=[], help="a record to merge (repeat)")
    p.add_argument("--records", default=RECORDS)
    p.add_argument("--out", default=os.path.join(ROOT, "BENCHMARKS.md"))
    a = p.parse_args(argv)
    if bool(a.outcomes) == bool(a.add):
        p.error("give either --outcomes or --add")
    if a.add:
        print(add(a.add, a.records, a.out, a.commit))
        return 0
    missing = [f for f in a.outcomes if not os.path.isfile(f)]
    if missing:
        print(f"error: {missing[0]}: no outcomes log; did pytest run?", file=sys.stderr)
        return 1
    rec = record(a.outcomes, a.commit or "unknown", a.command.strip())
    print(f"{rec['card']}: {rec['passed']} passed, {rec['failed']} failed, {rec['errors']} "
          f"errors, {rec['skipped']} skipped, {_not_run(rec)} not run in {_wall(rec)} "
          f"({rec['precision']})")
    for name in rec["failures"]:
        print(f"  FAILED {name}")
    for skip in rec["skips"]:
        print(f"  SKIPPED {skip}")
    if a.json:
        sys.path.insert(0, ROOT)
        from fsrnn_jax import atomic
        atomic.write_text(a.json, json.dumps(rec, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
