"""Results of the reproduction: rows -> results.json / results.csv, verdict rules, RESULTS.md.

Everything here is plain Python/numpy on already-measured numbers, so the verdict logic is
unit-testable on synthetic data (tests/test_reproduce.py). RESULTS.md is *generated* from
``results.json`` by ``write_results_md``; never edit it by hand.

Rows (one per model, seed, checkpoint epoch, door type)::

    {model, seed, epoch, door_type, episodes, success, final_opening}

``success`` is the fraction of that cell's episodes that opened the door (latched opening >=
the env's success threshold), ``final_opening`` the mean opening at the episode's last step.

Verdicts are one of ``holds`` / ``partly`` / ``does not hold`` (or ``no data``), decided by the
explicit rules in ``RULES`` (also printed into RESULTS.md) from the numbers passed in.
"""
from __future__ import annotations

import csv
import json
import math
import os
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from fsrnn_jax.stats import mean_ci

HOLDS, PARTLY, NOT, NODATA = "holds", "partly", "does not hold", "no data"
CONVENTIONAL = ("rnn", "noise_rnn")
ROW_FIELDS = ("model", "seed", "epoch", "door_type", "episodes", "success", "final_opening")

# Thresholds of the rules (fixed before looking at any result; do not tune them to the data).
EARLY_FRACTION = 0.2     # claim 1: "early" = first evaluated checkpoint at >= 20% of training
EARLY_SUCCESS = 0.8      # claim 1: the paper's "over 80%"
OPENS = 0.5              # claim 2: a model "opens" a door type if mean success >= 0.5
MULTI_FRACTION = 0.5     # claim 3: share of episodes that must visit >= 2 attractors
EVENT_WINDOW = 3         # claim 4: a peak "at" an event lies within +-3 control steps of it

RULES = {
    "claim1": (
        f"e_early = first evaluated checkpoint >= {EARLY_FRACTION:.0%} of the training epochs. "
        f"(a) fsrnn's success (all door types, mean over seeds) at e_early > {EARLY_SUCCESS}; "
        f"(b) it exceeds the final-epoch success of both rnn and noise_rnn. holds: (a) and (b); "
        f"partly: exactly one; does not hold: neither."),
    "claim2": (
        f"A model opens a door type if its final-epoch success on that type (mean over seeds) "
        f">= {OPENS}. (a) fsrnn opens all three types; (b) rnn and noise_rnn each open at most "
        f"two. holds: (a) and (b); partly: (a) without (b), or fsrnn opens more types than "
        f"each conventional model; does not hold: otherwise ((b) alone, e.g. no model opening "
        f"anything, is no support)."),
    "claim3": (
        "Attractor of door type d = centroid of the demonstrations' hidden states h (open-loop "
        "prediction on the demos) of type d from the door-motion onset on. Each online fsrnn "
        "step after the episode's grasp is labelled with the nearest attractor. (a) >= "
        f"{MULTI_FRACTION:.0%} of the online episodes (final checkpoint) visit >= 2 attractors; "
        "(b) in >= 2/3 of the successful episodes the last label is the true door type. "
        "holds: (a) and (b); partly: exactly one; does not hold: neither."),
    "claim4": (
        "Largest per-step Lyapunov exponent of the driven map h -> cell(h, x_t) along online "
        "episodes (final checkpoint). Per episode, its peak step (after a burn-in) is "
        f"classified 'grasp' if within +-{EVENT_WINDOW} steps of the first grasped step and "
        f"closer to it than to the door-motion onset (opening > 0.02), 'motion' likewise for "
        "the onset, else 'other'. (a) rnn small throughout: the peak of rnn's episode-mean "
        "curve is below those of fsrnn and noise_rnn; (b) fsrnn: 'grasp' is the most common "
        "class; (c) noise_rnn: 'motion' is the most common class. holds: all three; partly: "
        "one or two; does not hold: none."),
    "ablation": (
        "Foresight isolated (srnn = fsrnn without foresight): difference d = fsrnn - srnn in "
        "final-epoch success (all door types), per seed, paired by seed; 95% t-interval of the "
        "mean d. holds: interval above 0; partly: mean d > 0 but the interval includes 0; does "
        "not hold: mean d <= 0."),
}


# ----------------------------------------------------------------------------- statistics

def ci(values: Sequence[float]) -> dict:
    """Mean over seeds with a 95% Student-t interval (collapses to the mean for one seed)."""
    v = np.asarray([x for x in values if x is not None and not math.isnan(x)], float)
    if v.size == 0:
        return {"mean": float("nan"), "lo": float("nan"), "hi": float("nan"), "n": 0}
    m, lo, hi = mean_ci(v)
    return {"mean": float(m), "lo": float(lo), "hi": float(hi), "n": int(v.size)}


def per_seed(rows: Iterable[Mapping], model: str, epoch: int, door_type: str) -> dict[int, float]:
    """{seed: success} for one (model, epoch, door type); 'all' pools types by episodes."""
    acc: dict[int, list[float]] = {}
    for r in rows:
        if r["model"] != model or r["epoch"] != epoch:
            continue
        if door_type != "all" and r["door_type"] != door_type:
            continue
        s = acc.setdefault(int(r["seed"]), [0.0, 0.0])
        s[0] += r["success"] * r["episodes"]
        s[1] += r["episodes"]
    return {k: v[0] / v[1] for k, v in sorted(acc.items()) if v[1] > 0}


def epochs_of(rows: Iterable[Mapping], model: str) -> list[int]:
    return sorted({int(r["epoch"]) for r in rows if r["model"] == model})


def early_epoch(epochs: Sequence[int], total_epochs: int, fraction: float = EARLY_FRACTION):
    """First evaluated checkpoint at or past ``fraction`` of training (None if none)."""
    later = [e for e in sorted(epochs) if e >= fraction * total_epochs and e > 0]
    return later[0] if later else None


def success_table(rows: Sequence[Mapping], models: Sequence[str], door_types: Sequence[str],
                  epoch_for: Mapping[str, int]) -> dict:
    """{model: {door: ci dict + 'seeds'}} at ``epoch_for[model]``."""
    out = {}
    for m in models:
        if epoch_for.get(m) is None:
            continue
        out[m] = {}
        for d in list(door_types) + ["all"]:
            ps = per_seed(rows, m, epoch_for[m], d)
            out[m][d] = {**ci(list(ps.values())), "seeds": list(ps.values())}
    return out


# ----------------------------------------------------------------------------- verdicts

def _verdict(parts: Sequence[bool], partly_extra: bool = False) -> str:
    k = sum(bool(p) for p in parts)
    if k == len(parts):
        return HOLDS
    if k > 0 or partly_extra:
        return PARTLY
    return NOT


def verdict_claim1(fsrnn_early: float | None, rnn_final: float | None,
                   noise_final: float | None, early_epoch_: int | None = None) -> dict:
    """Claim 1 from overall success rates (means over seeds)."""
    if fsrnn_early is None or rnn_final is None or noise_final is None or (
            isinstance(fsrnn_early, float) and math.isnan(fsrnn_early)):
        return {"verdict": NODATA, "rule": RULES["claim1"]}
    a = fsrnn_early > EARLY_SUCCESS
    b = fsrnn_early > max(rnn_final, noise_final)
    return {"verdict": _verdict([a, b]), "rule": RULES["claim1"],
            "numbers": {"early_epoch": early_epoch_, "fsrnn_early": fsrnn_early,
                        "rnn_final": rnn_final, "noise_rnn_final": noise_final,
                        "a_fsrnn_early_gt_0.8": a, "b_beats_conventional_final": b}}


def doors_opened(final_by_type: Mapping[str, float]) -> list[str]:
    return [d for d, v in final_by_type.items() if v >= OPENS]


def verdict_claim2(final: Mapping[str, Mapping[str, float]]) -> dict:
    """Claim 2 from ``{model: {door_type: final success mean}}`` (door types only)."""
    if "fsrnn" not in final or any(m not in final for m in CONVENTIONAL):
        return {"verdict": NODATA, "rule": RULES["claim2"]}
    opened = {m: doors_opened(v) for m, v in final.items()}
    n_types = len(final["fsrnn"])
    a = len(opened["fsrnn"]) == n_types
    b = all(len(opened[m]) <= n_types - 1 for m in CONVENTIONAL)
    more = len(opened["fsrnn"]) > max(len(opened[m]) for m in CONVENTIONAL)
    v = HOLDS if (a and b) else PARTLY if (a or more) else NOT
    return {"verdict": v, "rule": RULES["claim2"],
            "numbers": {"opened": opened, "a_fsrnn_opens_all": a,
                        "b_conventional_at_most_two": b, "fsrnn_opens_more": more}}


def verdict_claim3(multi_fraction: float | None, final_label_correct: float | None,
                   n_episodes: int = 0, n_success: int = 0,
                   others: Mapping[str, float] | None = None) -> dict:
    """Claim 3 from the share of online fsrnn episodes visiting >= 2 attractors and the share
    of successful ones ending in the true type's attractor (None: no successful episode)."""
    if multi_fraction is None or n_episodes == 0:
        return {"verdict": NODATA, "rule": RULES["claim3"]}
    a = multi_fraction >= MULTI_FRACTION
    b = final_label_correct is not None and final_label_correct >= 2 / 3
    return {"verdict": _verdict([a, b]), "rule": RULES["claim3"],
            "numbers": {"episodes": n_episodes, "successful": n_success,
                        "visit_ge2_attractors": multi_fraction,
                        "final_label_correct_in_successes": final_label_correct,
                        "a": a, "b": b,
                        # same statistic for the other models (reported, not part of the
                        # rule: shows whether the property is specific to fsrnn)
                        "other_models_visit_ge2": dict(others or {})}}


def classify_peak(peak: int, grasp: int | None, onset: int | None,
                  window: int = EVENT_WINDOW) -> str:
    """'grasp' / 'motion' / 'other' for one episode's peak step."""
    dg = abs(peak - grasp) if grasp is not None else math.inf
    do = abs(peak - onset) if onset is not None else math.inf
    if dg <= window and dg < do:
        return "grasp"
    if do <= window and do < dg:
        return "motion"
    if dg <= window and dg == do:  # both events at the same step: count as both
        return "grasp+motion"
    return "other"


def peak_classes(classes: Sequence[str]) -> dict[str, float]:
    n = max(len(classes), 1)
    out = {c: 0.0 for c in ("grasp", "motion", "other")}
    for c in classes:
        for part in c.split("+"):
            out[part] += 1.0 / n
    return out


def verdict_claim4(curve_peak: Mapping[str, float],
                   classes: Mapping[str, Mapping[str, float]]) -> dict:
    """Claim 4 from each model's episode-mean-curve peak and its peak-class shares."""
    need = ("rnn", "noise_rnn", "fsrnn")
    if any(m not in curve_peak or m not in classes for m in need):
        return {"verdict": NODATA, "rule": RULES["claim4"]}
    a = curve_peak["rnn"] < min(curve_peak["fsrnn"], curve_peak["noise_rnn"])
    top = lambda m: max(classes[m], key=lambda c: classes[m][c])  # noqa: E731
    b = top("fsrnn") == "grasp"
    c = top("noise_rnn") == "motion"
    return {"verdict": _verdict([a, b, c]), "rule": RULES["claim4"],
            "numbers": {"curve_peak": dict(curve_peak), "peak_classes": {
                m: dict(v) for m, v in classes.items()}, "a_rnn_small": a,
                "b_fsrnn_peaks_at_grasp": b, "c_noise_rnn_peaks_at_motion": c}}


def verdict_ablation(fsrnn_final: Mapping[int, float], srnn_final: Mapping[int, float]) -> dict:
    """Foresight ablation from per-seed final success (all types), paired by seed."""
    seeds = sorted(set(fsrnn_final) & set(srnn_final))
    if not seeds:
        return {"verdict": NODATA, "rule": RULES["ablation"]}
    d = ci([fsrnn_final[s] - srnn_final[s] for s in seeds])
    if d["mean"] <= 0:
        v = NOT
    elif d["n"] > 1 and d["lo"] > 0:
        v = HOLDS
    else:
        v = PARTLY
    return {"verdict": v, "rule": RULES["ablation"], "numbers": {"diff": d, "seeds": seeds}}


# ----------------------------------------------------------------------------- files

def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        f = float(x)
        return None if math.isnan(f) or math.isinf(f) else f
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    return x


def write_json(path: str, obj: Any) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path + ".tmp", "w") as f:
        json.dump(_jsonable(obj), f, indent=1)
    os.replace(path + ".tmp", path)
    return path


def write_csv(path: str, rows: Sequence[Mapping]) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path + ".tmp", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(ROW_FIELDS))
        w.writeheader()
        for r in rows:
            w.writerow({k: r[k] for k in ROW_FIELDS})
    os.replace(path + ".tmp", path)
    return path


def _fmt(c: Mapping) -> str:
    if c.get("n", 0) == 0 or c["mean"] is None:
        return "n/a"
    if c["n"] == 1:
        return f"{c['mean']:.2f}"
    return f"{c['mean']:.2f} [{max(c['lo'], 0):.2f}, {min(c['hi'], 1):.2f}]"


def table_md(table: Mapping, door_types: Sequence[str], epoch_for: Mapping[str, int]) -> str:
    cols = list(door_types) + ["all"]
    lines = ["| model | epoch | " + " | ".join(cols) + " |",
             "| --- | ---: | " + " | ".join(["---:"] * len(cols)) + " |"]
    for m, row in table.items():
        lines.append(f"| {m} | {epoch_for[m]} | " + " | ".join(_fmt(row[d]) for d in cols)
                     + " |")
    return "\n".join(lines)


def _num(v) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3g}"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {_num(x)}" for k, x in v.items()) + "}"
    if isinstance(v, list):
        return "[" + ", ".join(_num(x) for x in v) + "]"
    return str(v)


def write_results_md(path: str, res: Mapping) -> str:
    """RESULTS.md from the results dict (as written to results.json)."""
    door_types = res["door_types"]
    L = ["# Reproduction results", "",
         "<!-- generated by experiments/reproduce.py from results.json; do not edit by hand -->",
         "",
         f"Command: `{res['command']}`  ", f"Mode: **{res['mode']}**; device: {res['device']}; "
         f"date: {res['date']}; total wall time **{res['wall_s']['total']:.0f} s**.", "",
         "Setup: " + res["setup_text"], ""]
    if res["mode"] != "full":
        L += ["> Reduced-scale run: the numbers below are a smoke test of the pipeline, not a "
              "test of the paper. Run the full mode for the real comparison.", ""]
    L += ["## Verdicts", "", "| claim | verdict | numbers |", "| --- | --- | --- |"]
    for k, v in res["verdicts"].items():
        L.append(f"| {res['claims'][k]} | **{v['verdict']}** | "
                 f"{_num(v.get('numbers', {}))} |")
    L += ["", "Rules (fixed before the runs; thresholds are not tuned to the data):", ""]
    L += [f"- **{k}**: {v['rule']}" for k, v in res["verdicts"].items()]
    L += ["", "## Success rates", "",
          "Mean over seeds of the per-seed success rate, 95% t-interval over seeds in "
          f"brackets; {res['episodes_per_type']} episodes per door type per seed and "
          f"checkpoint, {res['eval_steps']}-step episodes.", "",
          "### Final epoch", "",
          table_md(res["tables"]["final"], door_types, res["tables"]["final_epoch"]), "",
          f"### Early epoch (first checkpoint >= {EARLY_FRACTION:.0%} of training)", "",
          table_md(res["tables"]["early"], door_types, res["tables"]["early_epoch"]), "",
          "## Figures", ""]
    for name, rel in res["figures"].items():
        if rel.endswith(".gif"):
            L.append(f"- {name}: [{rel}]({rel})")
        else:
            L += [f"**{name}**", "", f"![{name}]({rel})", ""]
    if res.get("missing_figures"):
        L += ["", "Not produced: " + "; ".join(res["missing_figures"]), ""]
    L += ["", "## Wall times", "", "| phase | seconds |", "| --- | ---: |"]
    L += [f"| {k} | {v:.1f} |" for k, v in res["wall_s"].items()]
    L += ["", "## Diagnostics", "", "Measured by the same run (no tuning of evaluation, seeds or "
          "thresholds):", ""]
    for d in res["diagnostics"]:
        L.append(f"- **{d['name']}**: {d['text']}")
    L.append("")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path + ".tmp", "w") as f:
        f.write("\n".join(L))
    os.replace(path + ".tmp", path)
    return path
