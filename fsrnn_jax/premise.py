"""When does uncertainty-driven foresight help? The method's premise measured on a grid.

The premise: at the branch (the door could go three ways) the stochastic RNN's predicted
variance is high, so the foresight's noise scale ``f`` is large, the candidates imagine
different motions and keeping the least uncertain one commits the robot to one of them; when
the door does not give (a stall), the variance and ``f`` rise again and the search explores.

Round 2 (this module; fixed here before any of its runs, never tuned to an outcome) runs the
method as the paper describes it: ``f`` normalised to each model's own range of the
statistic, stalled / moving / holding steps apart, the approach window after the start-up
transient, the powered design. A ``Condition`` is a name and the exact changes it makes to the
grid's base config, as (dotted path, value) pairs into the frozen ``study.StudyConfig``
(``apply``). ``grid_base(preset)`` is the study preset with the grid's variants
(``VARIANTS``: srnn, fsrnn, fsrnn n=1, noise_rnn matched to fsrnn n=1's noise, srnn +
foresight at evaluation) and one checkpoint at the end. ``conditions(base)``:

- ``default``: no change;
- ``fixed_scene``: one door placement and one arm start pose in the demonstrations and in
  evaluation (``door.placement_noise`` and ``door.start_noise`` 0), as on a robot facing one
  door: the door type is the only unknown (the demos still differ in their phase timing);
- ``sharp_onset``: the expert opens at constant speed from the grasp (the three motions part
  within 1-2 steps instead of the min-jerk's slow start);
- ``var_floor_1e-6`` (``model.var_floor``); ``input_noise_0.005`` (``train.input_noise_std``);
- ``stat_arm`` / ``stat_features``: the foresight's statistic on the 4 arm joints / on the
  image features only (``model.foresight.dims``);
- ``cell_hier``: the hierarchical cell;
- ``f_map_fixed``: the fixed map (bounds 1e-3 .. 0.1 for every model), for reference (round 1
  ran it with f read as the std, i.e. this and ``f_reading`` at once);
- ``f_reading``: the other reading of ``N(0, f)``: ``f`` as the noise std (0.05 .. 0.15)
  instead of its variance (std 0.22 .. 0.39);
- ``noise_matched``: noise_rnn matched to fsrnn's (n = 8) training noise instead of fsrnn
  n=1's (the base's ``noise_rnn matched``; the uncertainty-scaling effect is measured in
  every condition against fsrnn n=1);
- ``combined``, chosen from the descriptions alone: fixed scene + sharp onset + variance floor
  1e-6 + input noise 0.005 + arm-only statistic (the type the only unknown, the motions
  parting at once, the arm's variance free to fall where the motion is certain, and the
  statistic that the gripper cannot dominate).

Measurements (``measure``), from a condition's results.json (``experiments.reproduce.run``):
fsrnn's predicted variance of the statistic and of the arm at the branch against the
transient-free approach and the after-phase (open loop on demos); stalled / moving ratios of
the statistic and of the ``f`` used, and the share of stalled episodes whose ``f`` rises >=
1.3x within 5 steps (closed loop, random placements); the candidates' spread at the branch and
how many door types' futures they imagine; the argmin's share per output group; pooled final
success of every variant on both evaluation distributions; the effects foresight (fsrnn -
srnn), selection (fsrnn - fsrnn n=1), uncertainty scaling (fsrnn n=1 - noise_rnn matched) and
training (fsrnn - srnn + foresight at evaluation), each with the primary t interval over the
demonstration sets and the two-level bootstrap beside it.

Rules (``RULES``; thresholds are the named constants below): the premise holds if the
statistic's branch / approach ratio >= ``STAT_RATIO_MIN`` and the stalled / moving ratio of the
``f`` used >= ``F_RATIO_MIN``; the method helps if the selection effect's primary interval
(random placements) lies above 0. The ratios are reported beside every verdict.

Round 1 (the committed ``results/premise/round1/``) ran a foresight whose ``f`` sat at its
floor (the fixed map below the model's variance scale), a "blocked" class that included the
door held open after success and an approach window with the start-up transient; its report
is kept as it was and shown after round 2's. The report (REPORT.md, premise.json, the figure):
``fsrnn_jax.premise_report``.
"""
from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from fsrnn_jax import diagnostics, mechanism, results, stats, study

EVAL_ONLY = "srnn + foresight at evaluation"
MATCHED = "noise_rnn matched"
GRID_LABELS = ("srnn", "fsrnn", "fsrnn n=1", MATCHED, EVAL_ONLY)
VARIANTS = tuple(v for v in study.VARIANTS if v.label in GRID_LABELS)
COMBINED = ("fixed_scene", "sharp_onset", "var_floor_1e-6", "input_noise_0.005", "stat_arm")
# the 2-core CPU grid: the default and everything at once
QUICK_CONDITIONS = ("default", "combined")

# Thresholds of the rules (fixed before any run of the round; not tuned to the data).
STAT_RATIO_MIN = 2.0     # premise: the statistic's variance at the branch >= 2x the approach's
F_RATIO_MIN = 1.3        # premise: f on stalled steps >= 1.3x f on moving steps
HELPS_DIST = "random"    # the method helps: selection effect's interval above 0 on this
RULES = {
    "premise": (f"fsrnn's predicted variance of the foresight's statistic, branch / approach "
                f"after the start-up transient (open loop on demos) >= {STAT_RATIO_MIN:g} and "
                f"its stalled / moving ratio of the f used (closed loop, random placements) "
                f">= {F_RATIO_MIN:g}. holds: both; does not hold: either below; no data: "
                f"either missing."),
    "helps": (f"selection effect fsrnn - fsrnn n=1 (final-epoch success, all door types, "
              f"{HELPS_DIST} placements, paired per member, pooled): 95% t interval over the "
              f"demonstration sets above 0. helps: lo > 0; does not help: otherwise; no data: "
              f"missing."),
}
# (key, label, a, b): paired differences a - b per member, pooled
EFFECTS = (("foresight", "foresight: fsrnn - srnn", "fsrnn", "srnn"),
           ("selection", "selection: fsrnn - fsrnn n=1", "fsrnn", "fsrnn n=1"),
           ("scaling", "uncertainty scaling: fsrnn n=1 - noise_rnn matched", "fsrnn n=1",
            MATCHED),
           ("training", "foresight in training: fsrnn - srnn + foresight at evaluation",
            "fsrnn", EVAL_ONLY))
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
    matched = tuple(dataclasses.replace(v, noise_of="fsrnn") if v.label == MATCHED else v
                    for v in base.variants)
    one = (
        Condition("default", (), "none"),
        Condition("fixed_scene", (("door.placement_noise", 0.0), ("door.start_noise", 0.0)),
                  "one door placement and one arm start pose"),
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
        Condition("cell_hier", (("model.cell", "hier"),), "hierarchical cell"),
        Condition("f_map_fixed", (("model.foresight.f_map", "fixed"),),
                  "the fixed noise map (1e-3 .. 0.1), f read as the variance"),
        Condition("f_reading", (("model.foresight.as_std", not base.model.foresight.as_std),),
                  "f read as the noise " + ("variance" if base.model.foresight.as_std
                                            else "std") + " (the other reading of N(0, f))"),
        Condition("noise_matched", (("variants", matched),),
                  "noise_rnn matched to fsrnn's (n=8) training noise, not fsrnn n=1's"),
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

def get_path(d, *keys):
    """``d[k0][k1]...``, or None where a level is missing, not a mapping or None."""
    for k in keys:
        if not isinstance(d, Mapping) or d.get(k) is None:
            return None
        d = d[k]
    return d


def _cell(c: Mapping | None) -> dict | None:
    return None if not c else {k: c[k] for k in ("mean", "lo", "hi", "boot_lo", "boot_hi",
                                                 "n_sets", "n_seeds") if k in c}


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
    """The premise links and the outcomes of one condition's (or study's) results dict (None:
    missing). The output groups and the motion group are the results' own (``groups``,
    ``motion_group``; results written before they were stored are the door world's)."""
    groups = res.get("groups") or diagnostics.GROUPS
    motion = res.get("motion_group") or "arm"
    diag = {d["name"]: d["data"] for d in res.get("diagnostics", [])}
    var = diag.get(mechanism.NAMES["variance"] + "fsrnn")
    trig = diag.get(mechanism.NAMES["trigger"] + "fsrnn")
    share = diag.get(mechanism.NAMES["argmin"] + "fsrnn")
    final = res.get("tables", {}).get("final", {})
    return {
        "stat_ratio": get_path(var, "statistic", "branch_over_approach"),
        "stat_after_ratio": get_path(var, "statistic", "branch_over_after"),
        "motion_group": motion,
        "motion_ratio": get_path(var, motion, "branch_over_approach"),
        "motion_after_ratio": get_path(var, motion, "branch_over_after"),
        "f_ratio": get_path(trig, "f", "stalled_over_moving"),
        "f_stalled": get_path(trig, "f", "stalled"), "f_moving": get_path(trig, "f", "moving"),
        "stat_stall_ratio": get_path(trig, "var", "statistic", "stalled_over_moving"),
        "stall_rise": get_path(trig, "stall_rise"),
        "diversity_fsrnn": get_path(diag.get(mechanism.NAMES["diversity"] + "fsrnn"),
                                    "centroid", "branch"),
        "futures_distinct": get_path(diag.get(mechanism.NAMES["futures"] + "fsrnn"),
                                     "distinct_mean"),
        "argmin_share": {g: get_path(share, "variance", g) for g in groups},
        # the state noise std each trained with (noise_rnn matched trains at one of them)
        "train_noise": {m: get_path(diag.get(mechanism.NAMES["training"]), m, "noise_std")
                        for m in ("fsrnn", "fsrnn n=1")},
        "success": {dist: {m: _cell(get_path(final, dist, m, "all", "success"))
                           for m in GRID_LABELS} for dist in study.DISTRIBUTIONS},
        "effects": {dist: {k: effect(res, a, b, dist) for k, _, a, b in EFFECTS}
                    for dist in study.DISTRIBUTIONS},
    }


# ----------------------------------------------------------------------------- rules

HOLDS, NOT, NODATA, HELPS, NO_HELP = "holds", "does not hold", "no data", "helps", "does not help"


def premise_verdict(m: Mapping) -> str:
    a, f = m.get("stat_ratio"), m.get("f_ratio")
    if a is None or f is None:
        return NODATA
    return HOLDS if a >= STAT_RATIO_MIN and f >= F_RATIO_MIN else NOT


def helps_verdict(m: Mapping) -> str:
    lo = get_path(m, "effects", HELPS_DIST, "selection", "lo")
    if lo is None:
        return NODATA
    return HELPS if lo > 0 else NO_HELP


def assess(res: Mapping) -> dict:
    """The premise and helps rules on one study's results dict (after ``results.finalize``):
    ``{"rules", "thresholds", "measurements", "verdicts": {"premise", "helps"}}``, as
    RESULTS.md prints it (``results.premise_md``)."""
    m = measure(res)
    return results.jsonable({"rules": RULES, "thresholds": {"stat_ratio": STAT_RATIO_MIN,
                                                            "f_ratio": F_RATIO_MIN},
                             "effects": [[k, lab] for k, lab, *_ in EFFECTS],
                             "measurements": m,
                             "verdicts": {"premise": premise_verdict(m),
                                          "helps": helps_verdict(m)}})


def headline(verdicts: Mapping[str, Mapping[str, str]]) -> str:
    """One sentence answering the headline question from ``{condition: {premise, helps}}``.
    Each count is over the conditions with data for its rule."""
    measured = [n for n, v in verdicts.items() if v["premise"] != NODATA]
    tested = [n for n, v in verdicts.items() if v["helps"] != NODATA]
    holds = [n for n, v in verdicts.items() if v["premise"] == HOLDS]
    helps = [n for n, v in verdicts.items() if v["helps"] == HELPS]
    both = [n for n in holds if n in helps]
    names = lambda xs: ", ".join(xs) if xs else "none"  # noqa: E731
    if not measured and not tested:
        return "No condition has been measured yet."
    if not measured:
        s = "The premise has no data in any condition"
    elif not holds:
        s = (f"The premise holds in none of the {len(measured)} measured conditions "
             f"(statistic's branch/approach >= {STAT_RATIO_MIN:g} and stalled/moving f >= "
             f"{F_RATIO_MIN:g}), so whether the method helps where it holds is not tested")
    else:
        s = (f"The premise holds in {len(holds)} of the {len(measured)} measured conditions "
             f"({names(holds)}); the method helps in {len(both)} of them ({names(both)})")
    if not tested:
        return s + "; no condition has a selection effect."
    tail = (f"in none of the {len(tested)}" if not helps else
            f"in {len(helps)} of the {len(tested)} ({names(helps)})")
    return s + f"; over the conditions with a selection effect its interval lies above 0 " \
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
            last = get_path(out, "wall_s", "total")
            row.update(status="done", measurements=m, mode=out.get("mode"), wall_s=last,
                       wall=None if last is None else results.wall_text(out),
                       design=out.get("design_text"),
                       device=out.get("device"), date=out.get("date"),
                       command=out.get("command"))
            verdicts[c.name] = {"premise": premise_verdict(m), "helps": helps_verdict(m)}
            row["verdicts"] = verdicts[c.name]
        else:
            row.update(status=out if isinstance(out, str) else "not run")
        rows.append(row)
    return results.jsonable({"round": 2, "mode": mode, "rules": RULES, "conditions": rows,
                             "thresholds": {"stat_ratio": STAT_RATIO_MIN,
                                            "f_ratio": F_RATIO_MIN},
                             "headline": headline(verdicts)})
