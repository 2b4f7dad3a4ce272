"""When does uncertainty-driven foresight help? The method's premise measured on a grid.

The premise: at the branch (the door could go three ways) the stochastic RNN's predicted arm
variance is high, so the foresight's noise scale ``f`` is large, the candidates imagine
different motions and keeping the least uncertain one commits the robot to one of them; when
the door does not give (blocked), the variance and ``f`` rise again and the search explores.

Grid (fixed here before any run; never tuned to an outcome). A ``Condition`` is a name and
the exact changes it makes to the grid's base config, as (dotted path, value) pairs into the
frozen ``study.StudyConfig`` (``apply``). ``grid_base(preset)`` is the study preset with the
grid's variants (``VARIANTS``: srnn, fsrnn, fsrnn n=1, srnn + foresight at evaluation) and
one checkpoint at the end (no curves; the rules use the final epoch). ``conditions(base)``:

- ``default``: no change;
- ``sharp_onset``: the expert opens at constant speed from the grasp (the three motions part
  within 1-2 steps instead of the min-jerk's slow start);
- ``var_floor_1e-6`` (``model.var_floor``); ``input_noise_0.005`` (``train.input_noise_std``);
- ``stat_arm`` / ``stat_features``: the foresight's statistic on the 4 arm joints / on the
  image features only (``model.foresight.dims``; groups of ``diagnostics.GROUPS``);
- ``f_map_calibrated``: the fsrnn-type variants' noise map from the model's own 5th-95th
  percentile of the statistic on the demos (``study.Variant.calibrate``; trained with the
  fixed map, calibrated after training, frozen for evaluation);
- ``cell_hier``: the hierarchical cell;
- ``combined``: sharp onset + var floor 1e-6 + input noise 0.005 + arm-only statistic + the
  calibrated map. The map is part of it because an arm-only statistic near a 1e-6 floor lies
  below the fixed map's ``var_lo = 1e-3``, where ``f`` is the constant ``noise_min``.

"Foresight in training and evaluation vs evaluation only" is measured inside every condition
by the variant srnn + foresight at evaluation (srnn's parameters, foresight on) against fsrnn.

Measurements (``measure``), from a condition's results.json (``experiments.reproduce.run``):
fsrnn's arm-variance ratio branch/approach (open loop on demos), blocked/moving ratios of
``f`` and of the arm variance (closed loop, random placements), the candidates' centroid
spread at the branch for fsrnn and for srnn + foresight, the argmin's variance share per
output group (fsrnn), pooled final success of every variant on both evaluation
distributions, and the paired effects with their 95% two-level bootstrap intervals.

Rules (``RULES``; thresholds are the named constants below): the premise holds if
``arm_ratio >= ARM_RATIO_MIN`` and ``f_ratio >= F_RATIO_MIN``; the method helps if the
selection effect's (fsrnn - fsrnn n=1, random placements) interval lies above 0. Headline:
is there a condition where the premise holds, and does the method help there?
"""
from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from fsrnn_jax import diagnostics, results, stats, study

EVAL_ONLY = "srnn + foresight at evaluation"
GRID_LABELS = ("srnn", "fsrnn", "fsrnn n=1", EVAL_ONLY)
VARIANTS = tuple(v for v in study.VARIANTS if v.label in GRID_LABELS)
CALIBRATE_PCT = (5.0, 95.0)
COMBINED = ("sharp_onset", "var_floor_1e-6", "input_noise_0.005", "stat_arm", "f_map_calibrated")
# the 2-core CPU grid: the default and everything at once (sharp onset included)
QUICK_CONDITIONS = ("default", "combined")

# Thresholds of the rules (fixed before any run; do not tune them to the data).
ARM_RATIO_MIN = 2.0      # premise: arm variance at the branch >= 2x that of the approach
F_RATIO_MIN = 1.3        # premise: f on blocked steps >= 1.3x f on moving steps
HELPS_DIST = "random"    # the method helps: selection effect's interval above 0 on this
RULES = {
    "premise": (f"fsrnn's arm-variance ratio branch/approach (open loop on demos) >= "
                f"{ARM_RATIO_MIN:g} and its blocked/moving ratio of f (closed loop, random "
                f"placements) >= {F_RATIO_MIN:g}. holds: both; does not hold: either below; "
                f"no data: either missing."),
    "helps": (f"selection effect fsrnn - fsrnn n=1 (final-epoch success, all door types, "
              f"{HELPS_DIST} placements, paired per member, pooled): 95% two-level bootstrap "
              f"interval above 0. helps: lo > 0; does not help: otherwise; no data: missing."),
}
# (key, label, a, b): paired differences a - b per member, pooled
EFFECTS = (("foresight", "foresight: fsrnn - srnn", "fsrnn", "srnn"),
           ("selection", "selection: fsrnn - fsrnn n=1", "fsrnn", "fsrnn n=1"),
           ("training", "foresight in training: fsrnn - srnn + foresight at evaluation",
            "fsrnn", EVAL_ONLY))
DIAG = {"variance": "predicted variance around the branch (open loop on demos): ",
        "trigger": "trigger (blocked vs moving steps, closed loop): ",
        "diversity": "candidate diversity (open loop on demos): ",
        "argmin": "what decides the argmin (open loop on demos): "}
GROUP_NAMES = tuple(diagnostics.GROUPS)


@dataclass(frozen=True)
class Condition:
    """name; changes: (dotted path into ``study.StudyConfig``, value) pairs; text: what it
    changes, in words."""

    name: str
    changes: tuple[tuple[str, Any], ...]
    text: str

    @property
    def fields(self) -> tuple[str, ...]:
        return tuple(p for p, _ in self.changes)


def grid_base(preset: study.StudyConfig) -> study.StudyConfig:
    """The study preset with the grid's variants and one checkpoint, at the end."""
    return dataclasses.replace(preset, variants=VARIANTS, ckpt_every=preset.train.epochs)


def conditions(base: study.StudyConfig) -> tuple[Condition, ...]:
    """The grid (module docstring) relative to ``base`` (the image-feature dims depend on its
    CAE)."""
    feat_lo = diagnostics.GROUPS["features"][0]
    calibrated = tuple(dataclasses.replace(v, calibrate=CALIBRATE_PCT) if v.model == "fsrnn"
                       else v for v in base.variants)
    one = (
        Condition("default", (), "none"),
        Condition("sharp_onset", (("expert.opening_profile", "sharp"),),
                  "expert opens at constant speed from the grasp"),
        Condition("var_floor_1e-6", (("model.var_floor", 1e-6),), "variance floor 1e-6"),
        Condition("input_noise_0.005", (("train.input_noise_std", 0.005),),
                  "training input noise std 0.005"),
        Condition("stat_arm", (("model.foresight.dims", diagnostics.GROUPS["arm"]),),
                  "foresight statistic on the arm joints only"),
        Condition("stat_features", (("model.foresight.dims",
                                     (feat_lo, feat_lo + base.cae.feature_dim)),),
                  "foresight statistic on the image features only"),
        Condition("f_map_calibrated", (("variants", calibrated),),
                  f"noise map from the model's own {CALIBRATE_PCT[0]:g}th-"
                  f"{CALIBRATE_PCT[1]:g}th percentile on the demos"),
        Condition("cell_hier", (("model.cell", "hier"),), "hierarchical cell"),
    )
    by_name = {c.name: c for c in one}
    combined = Condition("combined", sum((by_name[n].changes for n in COMBINED), ()),
                         " + ".join(by_name[n].text for n in COMBINED))
    return one + (combined,)


def select(conds: Sequence[Condition], names: Sequence[str] | None) -> list[Condition]:
    """The conditions named (grid order kept); all if ``names`` is None."""
    if names is None:
        return list(conds)
    have = [c.name for c in conds]
    unknown = [n for n in names if n not in have]
    if unknown:
        raise ValueError(f"unknown conditions {unknown}; the grid has {have}")
    return [c for c in conds if c.name in names]


def apply(base: study.StudyConfig, cond: Condition) -> study.StudyConfig:
    """``base`` with the condition's changes (``dataclasses.replace`` down each path)."""
    cfg = base
    for path, value in cond.changes:
        cfg = _replace(cfg, path.split("."), value, path)
    return cfg


def _replace(obj, parts: list[str], value, path: str):
    names = {f.name for f in dataclasses.fields(obj)} if dataclasses.is_dataclass(obj) else set()
    if parts[0] not in names:
        raise ValueError(f"condition path {path!r}: {type(obj).__name__} has no field "
                         f"{parts[0]!r}")
    new = value if len(parts) == 1 else _replace(getattr(obj, parts[0]), parts[1:], value, path)
    return dataclasses.replace(obj, **{parts[0]: new})


# ----------------------------------------------------------------------------- measurements

def _get(d, *keys):
    for k in keys:
        if not isinstance(d, Mapping) or d.get(k) is None:
            return None
        d = d[k]
    return d


def _cell(c: Mapping | None) -> dict | None:
    return None if not c else {k: c[k] for k in ("mean", "lo", "hi", "n_sets", "n_seeds")
                               if k in c}


def effect(res: Mapping, a: str, b: str, dist: str) -> dict | None:
    """Paired effect a - b of a results dict: from its "effects" when there, else from its
    rows as ``results.effects`` computes it (final epoch of each, all door types)."""
    for v in (res.get("effects", {}).get(dist) or {}).values():
        if v.get("a") == a and v.get("b") == b:
            return _cell(v)
    va, vb = (results.final_members(res, m, dist) for m in (a, b))
    if va is None or vb is None:
        return None
    return _cell(stats.paired_difference(va, vb, results.N_BOOT, results.BOOT_SEED))


def measure(res: Mapping) -> dict:
    """The premise links and the outcomes of one condition's results dict (None: missing)."""
    diag = {d["name"]: d["data"] for d in res.get("diagnostics", [])}
    var, trig = diag.get(DIAG["variance"] + "fsrnn"), diag.get(DIAG["trigger"] + "fsrnn")
    share = diag.get(DIAG["argmin"] + "fsrnn")
    final = res.get("tables", {}).get("final", {})
    return {
        "arm_ratio": _get(var, "arm", "branch_over_approach"),
        "f_ratio": _get(trig, "f", "blocked_over_moving"),
        "f_blocked": _get(trig, "f", "blocked"), "f_moving": _get(trig, "f", "moving"),
        "arm_var_ratio": _get(trig, "var", "arm", "blocked_over_moving"),
        "diversity_fsrnn": _get(diag.get(DIAG["diversity"] + "fsrnn"), "centroid", "branch"),
        "diversity_eval_only": _get(diag.get(DIAG["diversity"] + EVAL_ONLY), "centroid",
                                    "branch"),
        "argmin_share": {g: _get(share, "variance", g) for g in GROUP_NAMES},
        "success": {dist: {m: _cell(_get(final, dist, m, "all", "success"))
                           for m in GRID_LABELS} for dist in study.DISTRIBUTIONS},
        "effects": {dist: {k: effect(res, a, b, dist) for k, _, a, b in EFFECTS}
                    for dist in study.DISTRIBUTIONS},
    }


# ----------------------------------------------------------------------------- rules

HOLDS, NOT, NODATA, HELPS, NO_HELP = "holds", "does not hold", "no data", "helps", "does not help"


def premise_verdict(m: Mapping) -> str:
    a, f = m.get("arm_ratio"), m.get("f_ratio")
    if a is None or f is None:
        return NODATA
    return HOLDS if a >= ARM_RATIO_MIN and f >= F_RATIO_MIN else NOT


def helps_verdict(m: Mapping) -> str:
    lo = _get(m, "effects", HELPS_DIST, "selection", "lo")
    if lo is None:
        return NODATA
    return HELPS if lo > 0 else NO_HELP


def headline(verdicts: Mapping[str, Mapping[str, str]]) -> str:
    """One sentence answering the headline question from ``{condition: {premise, helps}}``."""
    measured = [n for n, v in verdicts.items() if v["premise"] != NODATA]
    holds = [n for n, v in verdicts.items() if v["premise"] == HOLDS]
    helps = [n for n, v in verdicts.items() if v["helps"] == HELPS]
    both = [n for n in holds if n in helps]
    names = lambda xs: ", ".join(xs) if xs else "none"  # noqa: E731
    if not measured:
        return "No condition has been measured yet."
    if not holds:
        s = (f"The premise holds in none of the {len(measured)} measured conditions "
             f"(arm-variance ratio >= {ARM_RATIO_MIN:g} and blocked/moving f >= "
             f"{F_RATIO_MIN:g}), so whether the method helps where it holds is not tested")
    else:
        s = (f"The premise holds in {len(holds)} of the {len(measured)} measured conditions "
             f"({names(holds)}); the method helps in {len(both)} of them ({names(both)})")
    tail = (f"in none of the {len(measured)}" if not helps else
            f"in {len(helps)} of the {len(measured)} ({names(helps)})")
    return s + f"; over all measured conditions the selection effect's interval lies above 0 " \
        f"{tail}."


def _plain(v):
    if dataclasses.is_dataclass(v):
        return dataclasses.asdict(v)
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    return v


def summarise(mode: str, conds: Sequence[Condition], outcomes: Mapping[str, Any]) -> dict:
    """premise.json's content. ``outcomes[name]``: the condition's results dict, an error
    string, or absent (not run)."""
    rows, verdicts = [], {}
    for c in conds:
        out = outcomes.get(c.name)
        row = {"name": c.name, "text": c.text,
               "changes": json.loads(json.dumps([[p, _plain(v)] for p, v in c.changes],
                                                default=str))}
        if isinstance(out, Mapping):
            m = measure(out)
            row.update(status="done", measurements=m, mode=out.get("mode"),
                       wall_s=_get(out, "wall_s", "total"), design=out.get("design_text"),
                       device=out.get("device"), date=out.get("date"),
                       command=out.get("command"))
            verdicts[c.name] = {"premise": premise_verdict(m), "helps": helps_verdict(m)}
            row["verdicts"] = verdicts[c.name]
        else:
            row.update(status=out if isinstance(out, str) else "not run")
        rows.append(row)
    return results.jsonable({"mode": mode, "rules": RULES, "conditions": rows,
                             "thresholds": {"arm_ratio": ARM_RATIO_MIN, "f_ratio": F_RATIO_MIN},
                             "headline": headline(verdicts)})


def _f(x, fmt=".2f") -> str:
    return "n/a" if x is None else format(x, fmt)


def _table(summary: Mapping) -> str:
    header = ["condition", "changes", "arm var branch/approach", "f blocked/moving",
              "arm var blocked/moving", "spread fsrnn", "spread srnn+f",
              "argmin share " + "/".join(GROUP_NAMES)]
    header += [f"success {d}: " + " / ".join(GRID_LABELS) for d in study.DISTRIBUTIONS]
    header += [f"{k} ({d})" for d in study.DISTRIBUTIONS for k, *_ in EFFECTS]
    header += ["premise", "helps"]
    body = []
    for r in summary["conditions"]:
        if r["status"] != "done":
            body.append([r["name"], r["text"], r["status"]] + [""] * (len(header) - 3))
            continue
        m, v = r["measurements"], r["verdicts"]
        body.append(
            [r["name"], r["text"], _f(m["arm_ratio"]), _f(m["f_ratio"]), _f(m["arm_var_ratio"]),
             _f(m["diversity_fsrnn"], ".3g"), _f(m["diversity_eval_only"], ".3g"),
             " / ".join(_f(m["argmin_share"][g], ".0%") for g in GROUP_NAMES)]
            + [" / ".join(_f(_get(m, "success", d, lab, "mean")) for lab in GRID_LABELS)
               for d in study.DISTRIBUTIONS]
            + [results.fmt_interval(m["effects"][d][k], signed=True)
               for d in study.DISTRIBUTIONS for k, *_ in EFFECTS]
            + [f"**{v['premise']}**", f"**{v['helps']}**"])
    return results.md_table(header, body)


def figure(summary: Mapping, path: str) -> tuple[str, list[str]]:
    """Selection effect (random placements, 95% interval) against the two premise measures,
    one marker per condition (legend below). Returns (path, conditions left out: no data)."""
    fig = Figure(figsize=(11.0, 5.0))
    FigureCanvasAgg(fig)
    left_out, style = [], {r["name"]: (f"C{j % 10}", "osD^v<>ph*"[j % 10])
                           for j, r in enumerate(summary["conditions"])}
    for i, (key, thr, xlabel) in enumerate((
            ("arm_ratio", ARM_RATIO_MIN, "fsrnn arm variance, branch / approach"),
            ("f_ratio", F_RATIO_MIN, "fsrnn f, blocked / moving steps"))):
        ax = fig.add_subplot(1, 2, i + 1)
        ax.axhline(0.0, color="0.4", lw=1.0, ls="--")
        ax.axvline(thr, color="tab:red", lw=1.0, ls=":", label="premise threshold")
        for r in summary["conditions"]:
            x = _get(r, "measurements", key)
            e = _get(r, "measurements", "effects", HELPS_DIST, "selection")
            if x is None or e is None or None in (e.get("mean"), e.get("lo"), e.get("hi")):
                if r["name"] not in left_out:
                    left_out.append(r["name"])
                continue
            c, mk = style[r["name"]]
            ax.errorbar([x], [e["mean"]], yerr=[[e["mean"] - e["lo"]], [e["hi"] - e["mean"]]],
                        fmt=mk, color=c, capsize=3, ms=6, label=r["name"])
        ax.set_xlabel(f"{xlabel} (premise: >= {thr:g})")
        ax.set_ylabel(f"selection effect fsrnn - fsrnn n=1 ({HELPS_DIST})")
        ax.grid(alpha=0.3)
    handles, labels = fig.axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 5), fontsize=8)
    fig.suptitle("selection effect (pooled, 95% interval) vs the premise measurements, one "
                 "point per condition", fontsize=10)
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    return path, left_out


def write_report(out: str, summary: Mapping, command: str = "", extra: Sequence[str] = ()
                 ) -> dict:
    """REPORT.md, premise.json and figures/selection_vs_premise.png under ``out``; ``extra``:
    Markdown lines placed before the runs' table."""
    fig, left_out = figure(summary, os.path.join(out, "figures", "selection_vs_premise.png"))
    rel = os.path.relpath(fig, out)
    summary = {**summary, "figure": rel, "figure_left_out": left_out, "command": command}
    done = [r for r in summary["conditions"] if r["status"] == "done"]
    L = ["# When does uncertainty-driven foresight help? The premise on a pre-registered grid",
         "", "<!-- generated by experiments/premise.py from premise.json; do not edit by hand "
         "-->", "", f"Report: `{command or 'experiments.premise.run'}`  ",
         f"Mode: **{summary['mode']}**; {len(done)} of {len(summary['conditions'])} conditions "
         f"measured.", ""]
    if summary["mode"] != "full":
        L += ["> Reduced-scale grid: the numbers test the pipeline, not the premise.", ""]
    L += ["## Headline", "", summary["headline"], "", "## Rules (fixed before any run)", ""]
    L += [f"- **{k}**: {v}" for k, v in RULES.items()]
    L += ["", "## Conditions x measurements x outcomes", "",
          "Each condition is one pooled study (its own RESULTS.md in the folder of its name). "
          "Spreads: fsrnn's / srnn + foresight's candidates' imagined arm displacement "
          "(centroid spread at the branch). Argmin share: fsrnn's share of the candidates' "
          "statistic variance per output group. Success: pooled final-epoch means of "
          + ", ".join(GRID_LABELS) + ". Effects: pooled paired differences [95% interval]: "
          + "; ".join(lab for _, lab, *_ in EFFECTS) + ".", "", _table(summary), "",
          f"![selection effect vs premise measurements]({rel})", ""]
    if left_out:
        L += [f"Not in the figure (no data): {', '.join(left_out)}.", ""]
    if done and done[0].get("design"):
        L += ["## Design (the first measured condition)", "", done[0]["design"], ""]
    L += [*extra, "## Runs", "", "Seconds: the condition's last run (a resumed condition's "
          "earlier phases are not counted).", "", results.md_table(
              ["condition", "seconds", "device", "date", "command"],
              [[r["name"], _f(r.get("wall_s"), ".0f"), r.get("device") or "",
                r.get("date") or "", f"`{r['command']}`" if r.get("command") else ""]
               for r in done])]
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "REPORT.md.tmp"), "w") as f:
        f.write("\n".join(L) + "\n")
    os.replace(os.path.join(out, "REPORT.md.tmp"), os.path.join(out, "REPORT.md"))
    results.write_json(os.path.join(out, "premise.json"), summary)
    return summary
