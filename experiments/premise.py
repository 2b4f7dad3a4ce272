"""The premise grid: when does uncertainty-driven foresight help? (``fsrnn_jax.premise``)

    python -m experiments.premise [--quick] [--out results/premise] [--work runs/premise_work]
                                  [--conditions a,b] [--report-only] [--round {1,2}]

Each condition of the grid is one pooled study (``experiments.reproduce.run`` on the
condition's config), written to OUT/<condition>/ (results.json, RESULTS.md, figures) with its
own work directory WORK/<condition>/. A condition whose OUT/<condition>/results.json holds the
same config is read back instead of rerun, and a study cut short resumes from its work
directory, so the grid runs in phases (``--conditions``). A condition whose demonstrations and
CAE are those of a finished one (same door, expert, demo sets and CAE settings) starts from
copies of them. The report (OUT/REPORT.md, premise.json, figures/) always covers the whole
grid; conditions not run yet are listed as such. The grid is round 2 (``fsrnn_jax.premise``);
``--round 1`` prints the first round's conditions and headline, read back from
OUT/round1/premise.json (the round ran a degenerate variant and is not rerun).

Modes: full (one GPU, a few minutes per condition): ``reproduce.FULL`` (8 demo
sets x 3 seeds) with the grid's variants, all twelve conditions. --quick (2-core CPU):
``reproduce.QUICK`` (2 x 2, 32 px, 240 epochs) with the grid's variants and half its evaluation
episodes (3 random placements per door type, the demo placements once), the two conditions
``premise.QUICK_CONDITIONS`` (default, combined).

Exit status: 0 done, 2 bad arguments (an unknown condition, an output path that is the
reference), 1 a failure at run time (a saved condition of another config).
"""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys

import jax

from experiments import reproduce
from fsrnn_jax import cli, config_compat, premise, premise_report, replication

FULL = premise.grid_base(reproduce.FULL)
# half the evaluation: on a 2-core CPU it is most of a quick condition's time
QUICK = premise.grid_base(dataclasses.replace(reproduce.QUICK, evaluation=dataclasses.replace(
    reproduce.QUICK.evaluation, episodes_per_type=3, demo_repeats=1)))
PRESETS = {"full": (FULL, None), "quick": (QUICK, premise.QUICK_CONDITIONS)}
# the decisive study of each mode, which the grid's default condition runs again
REFERENCES = {"full": "results/results.json", "quick": "results/quick/results.json"}
# fields that fix a study's demonstrations and CAE (its "demos" and "cae" stages)
DATA_FIELDS = ("door", "expert", "demo_sets", "per_type", "data_seed", "cae", "cae_train")


def load_finished(out: str, cfg) -> dict | None:
    """The condition's results.json if it holds ``cfg``'s study; None if absent."""
    path = os.path.join(out, "results.json")
    if not os.path.exists(path):
        return None
    with open(path) as f:
        res = json.load(f)
    if not config_compat.matches(cfg, res.get("config") or {}):
        raise ValueError(f"{path} holds a study with another config; use another --out or "
                         f"delete it")
    return res


def share_data(work: str, out: str, name: str, cfg, finished: dict) -> str | None:
    """Seed WORK/<name>/ with the demos and CAE of a finished condition whose ``DATA_FIELDS``
    equal ``cfg``'s (only when WORK/<name>/ does not exist yet). Returns the donor's name."""
    target = os.path.join(work, name)
    if os.path.exists(target):
        return None
    want = {k: cfg.to_json()[k] for k in DATA_FIELDS}
    for other, ocfg in finished.items():
        src = os.path.join(work, other)
        if ({k: ocfg.to_json()[k] for k in DATA_FIELDS} == want
                and os.path.exists(os.path.join(out, other, "results.json"))
                and all(os.path.isdir(os.path.join(src, d)) for d in ("demos", "cae"))):
            tmp = target + ".tmp"
            shutil.rmtree(tmp, ignore_errors=True)
            for d in ("demos", "cae"):
                shutil.copytree(os.path.join(src, d), os.path.join(tmp, d))
            os.replace(tmp, target)
            return other
    return None


def replication_section(default: dict | None, reference: str | None, cfg) -> list[str]:
    """Report lines comparing the default condition (config ``cfg``) with the study at
    ``reference`` (a results.json of the same design); none if either is missing, one line
    naming the differing fields if the designs differ."""
    if not isinstance(default, dict) or not reference or not os.path.exists(reference):
        return []
    with open(reference) as f:
        ref = json.load(f)
    ref, default = ({**r, "config": config_compat.complete(cfg, r["config"])}
                    for r in (ref, default))
    diff = replication.same_design(ref, default)
    if diff:
        return [f"The default condition is not compared with `{reference}`: the designs "
                f"differ in {', '.join(diff)}.", ""]
    cmp = replication.compare(ref, default, premise.GRID_LABELS,
                              [(a, b) for _, _, a, b in premise.EFFECTS])
    return ["## The default condition against the decisive study", "",
            f"The default condition runs the design of `{reference}` again (same demonstration "
            f"sets, seeds, configs and episodes; fewer variants, one checkpoint).", "",
            *replication.markdown(cmp, "study", "default"), ""]


def run(base, names, out: str, work: str, mode: str, command: str = "", progress: bool = True,
        report_only: bool = False, grid_names=None, reference: str | None = None) -> dict:
    """Run (or read back) the conditions ``names`` of the grid ``grid_names`` (None: all),
    then write the report of the whole grid (with the default condition against the study
    ``reference``, a results.json path, where both exist). Returns the summary."""
    grid = premise.select(premise.conditions(base), grid_names)
    todo = premise.select(grid, names)
    outcomes, finished = {}, {}
    for c in grid:
        cfg = premise.apply(base, c)
        cout = os.path.join(out, c.name)
        res = load_finished(cout, cfg)
        if res is None and c in todo and not report_only:
            donor = share_data(work, out, c.name, cfg, finished)
            print(f"condition {c.name}: running" + (f" (demos and CAE of {donor})" if donor
                                                    else ""), flush=True)
            try:
                res = reproduce.run(cfg, cout, os.path.join(work, c.name), command, progress)
            except (ValueError, FloatingPointError) as e:  # e.g. bad demos, diverged training
                res = f"failed: {e}"
                print(f"condition {c.name}: {res}", flush=True)
        if isinstance(res, dict):
            finished[c.name] = cfg
        if res is not None:
            outcomes[c.name] = res
    summary = premise.summarise(mode, grid, outcomes)
    default_cfg = premise.apply(base, premise.conditions(base)[0])
    return premise_report.write_report(out, summary, command, replication_section(
        outcomes.get("default"), reference, default_cfg))


def print_round1(folder: str) -> int:
    """Print round 1's conditions and headline from ``folder``/premise.json."""
    path = os.path.join(folder, "premise.json")
    if not os.path.exists(path):
        print(f"error: {path} not found: no round 1 results there", file=sys.stderr)
        return 1
    with open(path) as f:
        s1 = json.load(f)
    print(premise_report.ROUND1_TEXT)
    for r in s1["conditions"]:
        v = r.get("verdicts") or {}
        print(f"{r['name']}: {r['status']}" + (f"; premise {v['premise']}, {v['helps']}"
                                               if v else ""))
    print(s1["headline"])
    print(f"report: {os.path.join(folder, 'REPORT.md')}")
    return 0


def build_parser():
    p = cli.parser(__doc__, prog="python -m experiments.premise")
    p.add_argument("--quick", action="store_true", help="the reduced 2-core CPU grid")
    p.add_argument("--out", default=None, help="results directory; default results/premise, "
                   "with --quick results/premise_quick")
    p.add_argument("--work", default=None, help="work directory (a rerun resumes from it); "
                   "default runs/premise_work, with --quick runs/premise_work_quick")
    p.add_argument("--conditions", default=None, help="comma-separated conditions to run; "
                   "default: the whole grid (the report always covers the whole grid)")
    p.add_argument("--report-only", action="store_true", help="only rebuild the report from the "
                   "conditions' saved results")
    p.add_argument("--cache", default=".jax_cache", help="persistent compilation cache "
                   "directory ('' disables)")
    p.add_argument("--reference", default=None, help="the decisive study's results.json, "
                   "compared with the default condition; default results/results.json, with "
                   "--quick results/quick/results.json (skipped if absent or of another design)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--round", type=int, choices=(1, 2), default=2, help="2: run / report the "
                   "grid; 1: print the first round's results, read back from OUT/round1")
    return p


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    mode = "quick" if a.quick else "full"
    base, grid_names = PRESETS[mode]
    suffix = "" if mode == "full" else f"_{mode}"
    out, work = a.out or f"results/premise{suffix}", a.work or f"runs/premise_work{suffix}"
    names = None if a.conditions is None else [n for n in a.conditions.split(",") if n]
    if a.round == 1:
        return print_round1(os.path.join(out, "round1"))
    reference = a.reference or REFERENCES[mode]
    cmd = cli.command_line("experiments.premise", argv)

    def body():
        grid = premise.select(premise.conditions(base), grid_names)
        if names is not None:
            try:
                premise.select(grid, names)
            except ValueError as e:
                raise cli.UsageError(f"--conditions: {e}") from None
        written = [os.path.join(out, f) for f in ("REPORT.md", "premise.json", "figures")]
        cli.check_outputs({"--out": written + [os.path.join(out, c.name) for c in grid]},
                          [reference])
        if a.cache and not a.report_only:
            jax.config.update("jax_compilation_cache_dir", a.cache)
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        summary = run(base, names, out, work, mode, cmd, not a.no_progress, a.report_only,
                      grid_names, reference)
        for r in summary["conditions"]:
            v = r.get("verdicts") or {}
            print(f"{r['name']}: {r['status']}" + (f"; premise {v['premise']}, {v['helps']}"
                                                   if v else ""))
        print(summary["headline"])
        print(f"wrote {out}/REPORT.md")

    return cli.run(body)


if __name__ == "__main__":
    sys.exit(main())
