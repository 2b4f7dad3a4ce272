"""One design run twice: how far do two runs of the same pooled study agree?

Two results dicts (``experiments.reproduce.run``) of the same design -- same door, expert,
demonstration sets, seeds, CAE, model, training and evaluation; they may differ in the
variants run, the checkpoint spacing (training keys depend on the epoch only,
``train.epoch_key``) and the machine -- are compared per shared variant on the final epoch,
all door types, one evaluation distribution:

- pooled means ``m_a``, ``m_b`` (mean over the ``G = D x S`` members of the member's success);
- member-level agreement: Pearson ``r`` of the ``G`` pairs ``(x_a[g], x_b[g])`` and the mean
  absolute difference ``mean_g |x_a[g] - x_b[g]|``. ``r`` near 1: each (set, seed) member is
  reproduced; near 0: the member's outcome is a fresh draw in each run (e.g. floating-point
  differences between machines grow during training), so only pooled quantities carry over;
- per paired effect ``a - b``: its pooled value and 95% two-level bootstrap interval in each run.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from fsrnn_jax import results, stats

# config fields allowed to differ between the two runs
FREE_FIELDS = ("variants", "ckpt_every")


def same_design(a: Mapping, b: Mapping) -> list[str]:
    """Config fields (other than ``FREE_FIELDS``) in which two results dicts differ."""
    ca, cb = a["config"], b["config"]
    return sorted(k for k in set(ca) | set(cb) if k not in FREE_FIELDS and ca.get(k) != cb.get(k))


def compare(a: Mapping, b: Mapping, models: Sequence[str],
            effects: Sequence[tuple[str, str]], dist: str = "random") -> dict:
    """Agreement of runs ``a`` and ``b`` (module docstring) over ``models`` and the paired
    ``effects`` ((minuend, subtrahend) pairs); a model or effect missing in either is left out.
    Raises ValueError if the designs differ outside ``FREE_FIELDS``."""
    diff = same_design(a, b)
    if diff:
        raise ValueError(f"the two runs differ in {', '.join(diff)}: not the same design")
    rows = []
    for m in models:
        xa, xb = results.final_members(a, m, dist), results.final_members(b, m, dist)
        if xa is None or xb is None:
            continue
        xa, xb = xa.ravel(), xb.ravel()
        r = (float(np.corrcoef(xa, xb)[0, 1]) if xa.std() > 0 and xb.std() > 0 else None)
        rows.append({"model": m, "mean_a": float(xa.mean()), "mean_b": float(xb.mean()),
                     "r": r, "mean_abs_diff": float(np.abs(xa - xb).mean()),
                     "members": int(xa.size)})
    eff = []
    for p, q in effects:
        cells = []
        for res in (a, b):
            vp, vq = results.final_members(res, p, dist), results.final_members(res, q, dist)
            cells.append(None if vp is None or vq is None else
                         stats.paired_difference(vp, vq, results.N_BOOT, results.BOOT_SEED))
        if all(c is not None for c in cells):
            eff.append({"a": p, "b": q, "run_a": cells[0], "run_b": cells[1]})
    return results.jsonable({"dist": dist, "models": rows, "effects": eff,
                             "device_a": a.get("device"), "device_b": b.get("device"),
                             "date_a": a.get("date"), "date_b": b.get("date")})


def markdown(cmp: Mapping, name_a: str, name_b: str) -> list[str]:
    """Markdown lines: one table of the models' agreement, one of the effects."""
    f = lambda x: "n/a" if x is None else f"{x:.2f}"  # noqa: E731
    L = [f"{name_a}: {cmp['device_a']} ({cmp['date_a']}); {name_b}: {cmp['device_b']} "
         f"({cmp['date_b']}). Final epoch, all door types, {cmp['dist']} placements; r: "
         f"Pearson correlation of the members' success between the runs.", "",
         results.md_table(["variant", f"success {name_a}", f"success {name_b}",
                           "member r", "member mean abs diff", "members"],
                          [[m["model"], f(m["mean_a"]), f(m["mean_b"]), f(m["r"]),
                            f(m["mean_abs_diff"]), str(m["members"])] for m in cmp["models"]])]
    if cmp["effects"]:
        L += ["", results.md_table(["effect", name_a, name_b], [
            [f"{e['a']} - {e['b']}", results.fmt_interval(e["run_a"], signed=True),
             results.fmt_interval(e["run_b"], signed=True)] for e in cmp["effects"]])]
    return L
