"""The claims under test and their verdict rules, as code: numbers in, verdict out.

Plain Python on already-measured numbers, so every rule is unit-testable on synthetic data
(tests/test_results.py). A verdict is ``holds`` / ``partly`` / ``does not hold`` (or ``no
data``), decided by the explicit rule text in ``RULES`` (printed into RESULTS.md). The
thresholds were fixed before any result was looked at; they are never tuned to the data.

Pooling: a study has G members = (demonstration set, training seed) pairs. "Pooled mean" is
the mean over members of the per-member success; differences between models are paired
within a member (same data, same seed, same episodes) and their intervals are the two-level
t interval over the per-set means of ``fsrnn_jax.stats`` (the two-level bootstrap beside it).
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

CLAIMS = {
    "claim1": "1. fsrnn > 80% early, better than fully trained rnn / noise_rnn",
    "claim2": "2. conventional open <= 2 door types, fsrnn all 3",
    "claim3": "3. PCA: fsrnn's online hidden state moves between the motions' attractors",
    "claim4": "4. Lyapunov: rnn small; fsrnn peaks at grasp, noise_rnn at door motion",
    "ablation": "ablation: foresight helps (fsrnn > srnn)",
    "selection": "selection: the choice among candidates helps (fsrnn > fsrnn n=1)",
}
HOLDS, PARTLY, NOT, NODATA = "holds", "partly", "does not hold", "no data"
CONVENTIONAL = ("rnn", "noise_rnn")
ROW_FIELDS = ("model", "seed", "epoch", "door_type", "episodes", "success", "final_opening")

# Thresholds of the rules (fixed before looking at any result; do not tune them to the data).
EARLY_FRACTION = 0.2     # claim 1: "early" = first evaluated checkpoint at >= 20% of training
EARLY_SUCCESS = 0.8      # claim 1: the paper's "over 80%"
OPENS = 0.5              # claim 2: a model "opens" a door type if mean success >= 0.5
SWITCH_FRACTION = 0.5    # claim 3: share of wrong first visits that must switch to the right one
CLAIM3_BASELINES = ("rnn", "noise_rnn", "srnn")
EVENT_WINDOW = 3         # claim 4: a peak "at" an event lies within +-3 control steps of it

RULES = {
    "claim1": (
        f"e_early = first evaluated checkpoint >= {EARLY_FRACTION:.0%} of the training epochs. "
        f"(a) fsrnn's success (all door types, pooled mean over members) at e_early > "
        f"{EARLY_SUCCESS}; "
        f"(b) it exceeds the final-epoch success of both rnn and noise_rnn. holds: (a) and (b); "
        f"partly: exactly one; does not hold: neither."),
    "claim2": (
        f"A model opens a door type if its final-epoch success on that type (pooled mean over "
        f"members) "
        f">= {OPENS}. (a) fsrnn opens all three types; (b) rnn and noise_rnn each open at most "
        f"two. holds: (a) and (b); partly: (a) without (b), or fsrnn opens more types than "
        f"each conventional model; does not hold: otherwise ((b) alone, e.g. no model opening "
        f"anything, is no support)."),
    "claim3": (
        "Attractor of door type d = centroid of the demonstrations' hidden states h (open-loop "
        "prediction on the demos) of type d from the door-motion onset on; the shared region = "
        "centroid of their states from the grasp to the onset. Each online step after the "
        "episode's grasp is labelled with the nearest of these (the shared region is no type). "
        "A switch = a wrong type's label followed later by the true type's. (a) in >= "
        f"{SWITCH_FRACTION:.0%} of fsrnn's online episodes (final checkpoint) whose first type "
        "label is wrong the hidden state switches to the true type; (b) in >= 2/3 of fsrnn's "
        "successful episodes the last label is the true door type; (c) fsrnn's switch rate of "
        "(a) exceeds that of each of rnn, noise_rnn and srnn (those with a wrong first label). "
        "(a) and (c) need at least one fsrnn episode with a wrong first label: without one they "
        "do not hold. holds: all three; partly: one or two; does not hold: none."),
    "claim4": (
        "Largest per-step Lyapunov exponent of the driven map h -> cell(h, x_t) along online "
        "episodes (final checkpoint). Per episode, its peak step (after a burn-in) is "
        f"classified 'grasp' if within +-{EVENT_WINDOW} steps of the first grasped step and "
        f"closer to it than to the door-motion onset (opening > 0.02), 'motion' likewise for "
        "the onset, else 'other'. (a) rnn small throughout: the peak of rnn's episode-mean "
        "curve is below those of fsrnn and noise_rnn; (b) fsrnn: 'grasp' is the most common "
        "class; (c) noise_rnn: 'motion' is the most common class (strictly: a tie is not). "
        "holds: all three; partly: one or two; does not hold: none; no data without a finite "
        "curve peak for each of the three."),
    "ablation": (
        "Foresight isolated (srnn = fsrnn without foresight): difference d = fsrnn - srnn in "
        "final-epoch success (all door types), paired within each (demo set, seed) member and "
        "pooled over all members; 95% Student-t interval over the per-set means (df = sets - "
        "1). holds: interval above 0; partly: mean d > 0 but the interval includes 0; does "
        "not hold: mean d <= 0."),
    "selection": (
        "The foresight's selection isolated (fsrnn n=1 = the same variance-scaled noise with one "
        "candidate, nothing to select): d = fsrnn - fsrnn n=1, paired and pooled as for the "
        "ablation; same thresholds."),
}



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


def verdict_claim3(fsrnn: Mapping | None, others: Mapping[str, Mapping] | None = None) -> dict:
    """Claim 3 from ``attractors.summarise_visits`` dicts: fsrnn's and the baselines'
    (``others``: {model: dict}); no data without fsrnn's episodes."""
    if not fsrnn or not fsrnn.get("grasped_episodes"):
        return {"verdict": NODATA, "rule": RULES["claim3"]}
    rate = fsrnn.get("switch_given_wrong")
    a = rate is not None and rate >= SWITCH_FRACTION
    b = fsrnn.get("correct") is not None and fsrnn["correct"] >= 2 / 3
    base = {m: (others or {}).get(m, {}).get("switch_given_wrong") for m in CLAIM3_BASELINES}
    known = [v for v in base.values() if v is not None]
    c = rate is not None and bool(known) and all(rate > v for v in known)
    return {"verdict": _verdict([a, b, c]), "rule": RULES["claim3"],
            "numbers": {"grasped_episodes": fsrnn["grasped_episodes"],
                        "first_wrong_episodes": fsrnn.get("first_wrong_episodes"),
                        "switch_given_wrong": rate,
                        "final_label_correct_in_successes": fsrnn.get("correct"),
                        "baselines_switch_given_wrong": base, "a": a, "b": b, "c": c}}


def classify_peak(peak: int, grasp: int | None, onset: int | None,
                  window: int = EVENT_WINDOW) -> str:
    """'grasp' / 'motion' / 'other' for one episode's peak step."""
    dg = abs(peak - grasp) if grasp is not None else math.inf
    do = abs(peak - onset) if onset is not None else math.inf
    if dg <= window and dg < do:
        return "grasp"
    if do <= window and do < dg:
        return "motion"
    return "other"  # as near one event as the other (the rule's "closer"), or near neither


def peak_classes(classes: Sequence[str]) -> dict[str, float]:
    """Each class's share of the episodes' peak classes (all 0 for none)."""
    n = max(len(classes), 1)
    out = {c: 0.0 for c in ("grasp", "motion", "other")}
    for c in classes:
        out[c] += 1.0 / n
    return out


def verdict_claim4(curve_peak: Mapping[str, float],
                   classes: Mapping[str, Mapping[str, float]]) -> dict:
    """Claim 4 from each model's episode-mean-curve peak and its peak-class shares."""
    need = ("rnn", "noise_rnn", "fsrnn")
    if any(m not in curve_peak or m not in classes or curve_peak[m] is None
           or not math.isfinite(curve_peak[m]) for m in need):
        return {"verdict": NODATA, "rule": RULES["claim4"]}
    a = curve_peak["rnn"] < min(curve_peak["fsrnn"], curve_peak["noise_rnn"])

    def most_common(m, c):  # strictly: a tie is no most common class
        return all(classes[m][c] > v for k, v in classes[m].items() if k != c)

    b = most_common("fsrnn", "grasp")
    c = most_common("noise_rnn", "motion")
    return {"verdict": _verdict([a, b, c]), "rule": RULES["claim4"],
            "numbers": {"curve_peak": dict(curve_peak), "peak_classes": {
                m: dict(v) for m, v in classes.items()}, "a_rnn_small": a,
                "b_fsrnn_peaks_at_grasp": b, "c_noise_rnn_peaks_at_motion": c}}


def verdict_effect(diff: Mapping | None, rule: str = "ablation") -> dict:
    """Ablation / selection verdict from a pooled paired difference ``{'mean', 'lo', 'hi',
    'n_sets', 'n_seeds'}`` (``fsrnn_jax.stats.paired_difference``); None: no data."""
    if diff is None or diff.get("mean") is None:
        return {"verdict": NODATA, "rule": RULES[rule]}
    if diff["mean"] <= 0:
        v = NOT
    elif diff.get("lo") is not None and diff["lo"] > 0:  # no interval from one set
        v = HOLDS
    else:
        v = PARTLY
    return {"verdict": v, "rule": RULES[rule], "numbers": {"diff": dict(diff)}}
