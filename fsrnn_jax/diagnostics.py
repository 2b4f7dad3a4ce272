"""Measurements of the mechanism, one small function each; plain numpy in, JSON-friendly
dicts out (floats, ints, lists, None for an undefined number), and one text line per dict
(``describe(name, data)``).

Output dims ``[..., D]``, ``D = J + F``: ``GROUPS`` names them once. Every variance
diagnostic keeps the groups apart, because the gripper (which spans ~1.8 normalised units in
a few steps) dominates any statistic that mixes it with the arm joints.

Index alignment: ``var[t]`` is predicted at step t for observation step ``t + 1``; the
*variance of observation step s* is ``var[s - 1]`` (s >= 1; step 0 has no prediction).

- ``variance_split(var [N, T, D], grasp [N], onset [N])``: per group, mean predicted
  variance of observation steps in three windows (inclusive): approach ``1 + TRANSIENT ..
  g-3`` (after the start-up transient: the first ``TRANSIENT`` predictions, from the zero
  state, are the largest of every sequence and not part of the approach), branch ``g-2 ..
  o+3``, after ``o+5 .. T-1`` (``var[T-1]`` predicts a step past the data and is not used);
  each demo's window mean, then the mean over demos (demos whose window is empty left out).
  Also ``branch / approach``, ``branch / after`` and the mean observation step of the peak
  (after the transient). ``window_means(values [N, T], grasp, onset)`` is the same split of
  any per-observation-step quantity (e.g. the noise scale ``f``, which at step t reads
  ``o_t^var``).
- ``trigger(record)``: closed loop, world state after step t (t in 1 .. T-3) classed
  stalled / moving / holding by ``fsrnn_jax.analysis.events.step_classes``. The model reads
  that state at step t + 1 (its observation ``x_{t+1}``), so its response is the variance it
  predicts there, ``var[t + 1]``, and the noise scale that variance causes, ``f[t + 2]`` (f
  reads the variance predicted for its own step). Pooled means over all members, episodes and
  steps of each class, stalled / moving ratios, and ``stall_rise``: the share of episodes
  with a stall whose ``f`` rises >= ``RISE`` x within ``RISE_WINDOW`` steps of its onset ``s``
  (``max f[s+2 .. s+1+RISE_WINDOW] >= RISE * f[s+1]``: the f that read the first stalled
  states against the one that read the last state before the stall; episodes with no noise
  scale there, as for a model without foresight, are not counted).
- ``f_distribution(f, noise_min, noise_max)``: percentiles of the noise scale and the share
  of its range that its 5th-95th percentiles cover.
- ``candidate_diversity(search, branch)``: imagined arm displacement of candidate k over the
  horizon ``d_k = mean[k, -1, arm] - x[arm]``; spread at a step = mean over candidates of
  ``|d_k - mean_k d_k|`` (Euclidean, "centroid" spread) and ``max_{k,l} |d_k - d_l|``
  ("max pairwise"). Both are invariant to the common ``x``, which the search result
  therefore need not carry. Means over the branch-mask steps and over the others.
- ``argmin_share(search)``: statistic ``stat_k = mean_{d in dims} var[k, -1, d]`` (the
  foresight's ``statistic='mean'``, checked against ``search['stat']``). Group g contributes
  ``c_gk = sum_{d in g, d in dims} var[k, -1, d] / |dims|``, so ``stat_k = sum_g c_gk``.
  Variance share: ``Cov_k(c_g, stat) / Var_k(stat)`` (the shares sum to 1; a group can be
  negative when it moves against the total). Range share: ``(c_g[k_max] - c_g[k_min]) /
  (stat[k_max] - stat[k_min])``. Averaged over steps as ratio of sums (each step weighted by
  its spread: steps where the candidates tie decide nothing); ``..._step_mean`` is the
  unweighted mean over steps with a non-zero spread.
- ``closed_loop_behaviour(record, door_names)``: success, grasp rate, success given a grasp,
  door moved, per door type and overall; shares of failures never grasped / grasped not
  opened; recoveries (``events.episode_events_batch``).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from fsrnn_jax.analysis import events

GROUPS = {"arm": (0, 4), "gripper": (4, 5), "features": (5, None)}
WINDOWS = ("approach", "branch", "after")
TRANSIENT = 5       # observation steps 1..5 (0.5 s) are the start-up transient: left out of
                    # the approach window and of the peak search
CLASSES = ("stalled", "moving", "holding")
RISE, RISE_WINDOW = 1.3, 5  # trigger: f rises >= 1.3x within 5 steps of a stall's onset

__all__ = ["GROUPS", "WINDOWS", "TRANSIENT", "CLASSES", "group_slice", "windows",
           "window_means", "variance_split", "trigger", "f_distribution",
           "candidate_diversity", "argmin_share", "closed_loop_behaviour", "describe", "fmt"]


def group_slice(name: str, groups: Mapping = GROUPS) -> slice:
    """The output-dim slice of a group (``groups[name] = (lo, hi)``, hi None = to the end)."""
    if name not in groups:
        raise ValueError(f"unknown dim group {name!r}; have {list(groups)}")
    return slice(*groups[name])


def _num(x) -> float | None:
    x = float(x)
    return None if np.isnan(x) else x


def _ratio(a, b) -> float | None:
    return None if a is None or b is None or b == 0 else float(a / b)


def _need(record: Mapping, keys: Sequence[str]) -> list:
    missing = [k for k in keys if k not in record]
    if missing:
        raise ValueError(f"record lacks {missing}; has {sorted(record)}")
    return [np.asarray(record[k]) for k in keys]


# ----------------------------------------------------------------------------- variance

def windows(T: int, grasp, onset) -> dict[str, np.ndarray]:
    """The approach / branch / after masks over observation steps: bool ``[N, T]`` each, for
    ``grasp [N]``, ``onset [N]`` (module docstring)."""
    s = np.arange(T)[None]
    gg, oo = np.asarray(grasp)[:, None], np.asarray(onset)[:, None]
    return {"approach": (s >= 1 + TRANSIENT) & (s <= gg - 3),
            "branch": (s >= 1) & (s >= gg - 2) & (s <= oo + 3),
            "after": (s >= oo + 5) & (s <= T - 1)}


def _check_events(N: int, grasp, onset):
    g, o = np.asarray(grasp), np.asarray(onset)
    if g.shape != (N,) or o.shape != (N,):
        raise ValueError(f"need grasp [N={N}] and onset [N={N}], got {g.shape}, {o.shape}")
    if (g < 0).any() or (o < 0).any():
        raise ValueError("every demo needs a grasp and an onset step (>= 0)")
    return g, o


def window_means(values, grasp, onset) -> dict:
    """``values [N, T]`` indexed by observation step (NaN: no value) -> each window's mean
    (mean over demos of the demo's window mean; None if every demo's window is empty), the
    ratios ``branch_over_approach``, ``branch_over_after`` and ``peak_step_mean`` (the mean
    over demos of the step of the largest value after the transient)."""
    v = np.asarray(values, dtype=float)
    g, o = _check_events(v.shape[0], grasp, onset)
    d = {}
    for w, m in windows(v.shape[1], g, o).items():
        m = m & ~np.isnan(v)
        cnt = m.sum(1)
        per = np.where(cnt > 0, np.where(m, v, 0.0).sum(1) / np.maximum(cnt, 1), np.nan)
        d[w] = _num(np.nanmean(per)) if (cnt > 0).any() else None
    d["branch_over_approach"] = _ratio(d["branch"], d["approach"])
    d["branch_over_after"] = _ratio(d["branch"], d["after"])
    d["peak_step_mean"] = float(np.mean(1 + TRANSIENT + np.nanargmax(v[:, 1 + TRANSIENT:],
                                                                     axis=1)))
    return d


def variance_split(var, grasp, onset, groups: Mapping = GROUPS) -> dict:
    """Predicted variance per group at approach / branch / after (see the module docstring).

    ``var [N, T, D]`` (open loop on demos), ``grasp [N]``, ``onset [N]`` int steps (>= 0).
    Returns ``{group: {approach, branch, after, branch_over_approach, branch_over_after,
    peak_step_mean}}`` plus ``grasp_mean``, ``onset_mean`` and ``n_demos``.
    """
    v = np.asarray(var, dtype=float)
    if v.ndim != 3:
        raise ValueError(f"need var [N, T, D], got {v.shape}")
    g, o = _check_events(v.shape[0], grasp, onset)
    N = v.shape[0]
    out = {}
    for name in groups:
        gv = v[..., group_slice(name, groups)].mean(-1)                   # [N, T] by var index
        obs = np.concatenate([np.full((N, 1), np.nan), gv[:, :-1]], 1)   # [N, T] by obs step
        out[name] = window_means(obs, g, o)
    out.update(grasp_mean=float(g.mean()), onset_mean=float(o.mean()), n_demos=int(N))
    return out


def _rises(f, onset) -> np.ndarray:
    """Per episode with a stall (``onset >= 1``) and a noise scale before it (``f[s+1] > 0``;
    a model without foresight has none): whether ``max f[s+2..s+1+RISE_WINDOW] >= RISE *
    f[s+1]`` (``f [..., T]``, ``onset [...]``; module docstring). Returns bool ``[M]`` over
    those episodes."""
    f = np.asarray(f, dtype=float).reshape(-1, f.shape[-1])
    s = np.asarray(onset).reshape(-1)
    T = f.shape[-1]
    out = []
    for i in np.flatnonzero((s >= 1) & (s + 2 < T)):
        if not f[i, s[i] + 1] > 0:
            continue
        after = f[i, s[i] + 2:min(s[i] + 2 + RISE_WINDOW, T)]
        out.append(bool(after.max() >= RISE * f[i, s[i] + 1]))
    return np.array(out, bool)


def trigger(record: Mapping, groups: Mapping = GROUPS) -> dict:
    """The noise scale f and the predicted variance on stalled / moving / holding steps,
    closed loop.

    ``record``: grasped, opening, success (per step, latched), f ``[G, B, T]`` (the noise
    scale the foresight used), var ``[G, B, T, D]``. Returns ``{"f": {stalled, moving,
    holding, stalled_over_moving}, "var": {group: {...same}}, "n_stalled", "n_moving",
    "n_holding", "stall_rise", "stalled_episodes"}``; a mean over no steps is None.
    """
    grasped, opening, success, f, var = _need(record, ("grasped", "opening", "success", "f",
                                                       "var"))
    T = grasped.shape[-1]
    keep = (np.arange(T) >= 1) & (np.arange(T) <= T - 3)
    cls = {k: m & keep for k, m in events.step_classes(grasped, opening, success).items()}

    tax = grasped.ndim - 1  # the time axis of every array

    def ahead(a, k):  # a at t + k, placed at t (NaN past the end): the response to state t
        a = np.moveaxis(np.asarray(a, dtype=float), tax, 0)
        return np.moveaxis(np.concatenate([a[k:], np.full((k,) + a.shape[1:], np.nan)]), 0,
                           tax)

    f_next, var = ahead(f, 2), ahead(var, 1)

    def split(x):
        d = {k: (_num(x[m].mean()) if m.any() else None) for k, m in cls.items()}
        d["stalled_over_moving"] = _ratio(d["stalled"], d["moving"])
        return d

    rises = _rises(f, events.stall_onsets(grasped, opening, success))
    return {"f": split(f_next),
            "var": {n: split(var[..., group_slice(n, groups)].mean(-1)) for n in groups},
            **{f"n_{k}": int(m.sum()) for k, m in cls.items()},
            "stall_rise": float(rises.mean()) if rises.size else None,
            "stalled_episodes": int(rises.size)}


def f_distribution(f, noise_min: float, noise_max: float, mask=None) -> dict:
    """Percentiles (5, 25, 50, 75, 95) of the noise scale ``f [...]`` (over ``mask`` if
    given) and ``coverage`` = (p95 - p5) / (noise_max - noise_min): the share of the map's
    range that the middle 90% of steps span."""
    x = np.asarray(f, dtype=float)
    x = x[np.asarray(mask, bool)] if mask is not None else x.reshape(-1)
    x = x[~np.isnan(x)]
    if x.size == 0:
        return {"percentiles": None, "coverage": None, "steps": 0}
    p = np.percentile(x, [5, 25, 50, 75, 95])
    return {"percentiles": {str(q): float(v) for q, v in zip((5, 25, 50, 75, 95), p,
                                                            strict=True)},
            "coverage": _ratio(p[4] - p[0], noise_max - noise_min), "steps": int(x.size)}


# ----------------------------------------------------------------------------- foresight

def _search_arrays(search: Mapping, key: str) -> np.ndarray:
    if key not in search:
        raise ValueError(f"search result lacks {key!r}; has {sorted(search)}")
    a = np.asarray(search[key], dtype=float)
    if a.ndim < 3:
        raise ValueError(f"search[{key!r}] must be [n, horizon, ..., D], got {a.shape}")
    return a


def _masked_means(x, branch) -> dict:
    out = {"all": _num(x.mean())}
    if branch is not None:
        br = np.broadcast_to(np.asarray(branch, dtype=bool), x.shape)
        out["branch"] = _num(x[br].mean()) if br.any() else None
        out["other"] = _num(x[~br].mean()) if (~br).any() else None
        out["branch_over_other"] = _ratio(out["branch"], out["other"])
    return out


def candidate_diversity(search: Mapping, branch=None, group: str = "arm",
                        groups: Mapping = GROUPS) -> dict:
    """Spread of the candidates' imagined displacement of ``group`` over the horizon.

    ``search['mean'] [n, H, ..., D]``; ``branch [...]`` optional bool mask of branch steps.
    Returns ``{"centroid": {all, branch, other, branch_over_other}, "max_pairwise": {...},
    "n_candidates", "horizon"}`` (see the module docstring for both spreads).
    """
    mean = _search_arrays(search, "mean")
    d = np.moveaxis(mean[:, -1, ..., group_slice(group, groups)], 0, -2)  # [..., n, g]
    cen = np.linalg.norm(d - d.mean(-2, keepdims=True), axis=-1).mean(-1)
    pair = np.linalg.norm(d[..., :, None, :] - d[..., None, :, :], axis=-1).max((-2, -1))
    if branch is not None and np.shape(branch) != cen.shape:
        raise ValueError(f"branch mask must be {cen.shape}, got {np.shape(branch)}")
    return {"centroid": _masked_means(cen, branch), "max_pairwise": _masked_means(pair, branch),
            "n_candidates": int(mean.shape[0]), "horizon": int(mean.shape[1])}


def argmin_share(search: Mapping, dims: tuple[int, int] | None = None, mask=None,
                 groups: Mapping = GROUPS) -> dict:
    """Share of the candidates' statistic spread from each group (module docstring).

    ``search['var'] [n, H, ..., D]``, ``search['stat'] [n, ...]``; ``dims``: the foresight's
    ``ForesightConfig.dims`` (None: all dims); ``mask [...]`` optional bool: steps to use.
    Returns ``{"variance": {group: share}, "range": {group: share}, "variance_step_mean":
    {group: share}, "steps", "steps_with_spread"}``; shares are None without any spread.
    """
    var = _search_arrays(search, "var")
    v = var[:, -1]                                                     # [n, ..., D]
    D = v.shape[-1]
    lo, hi = (0, D) if dims is None else (dims[0], D if dims[1] is None else dims[1])
    stat = v[..., lo:hi].mean(-1)
    if "stat" in search and not np.allclose(np.asarray(search["stat"]), stat, rtol=1e-4,
                                            atol=1e-8):
        raise ValueError(f"search['stat'] is not the mean of var[:, -1] over dims {lo}:{hi} "
                         f"(statistic 'max', or other dims?)")
    sel = np.ones(stat.shape[1:], bool) if mask is None else np.asarray(mask, dtype=bool)
    if sel.shape != stat.shape[1:]:
        raise ValueError(f"mask must be {stat.shape[1:]}, got {sel.shape}")
    stat = stat[:, sel]                                                # [n, M]
    contrib = {}
    for name in groups:
        keep = np.zeros(D, bool)
        keep[group_slice(name, groups)] = True
        keep[:lo], keep[hi:] = False, False
        contrib[name] = v[..., keep].sum(-1)[:, sel] / (hi - lo)       # [n, M]
    ds = stat - stat.mean(0)
    var_t = (ds ** 2).mean(0)                                          # [M]
    kmax, kmin = stat.argmax(0), stat.argmin(0)
    cols = np.arange(stat.shape[1])
    rng_t = stat[kmax, cols] - stat[kmin, cols]
    spread = var_t > 0
    out = {"variance": {}, "range": {}, "variance_step_mean": {}, "steps": int(stat.shape[1]),
           "steps_with_spread": int(spread.sum())}
    for name, c in contrib.items():
        cov_t = ((c - c.mean(0)) * ds).mean(0)
        crng_t = c[kmax, cols] - c[kmin, cols]
        out["variance"][name] = _ratio(cov_t.sum(), var_t.sum())
        out["range"][name] = _ratio(crng_t.sum(), rng_t.sum())
        out["variance_step_mean"][name] = (_num((cov_t[spread] / var_t[spread]).mean())
                                           if spread.any() else None)
    return out


# ----------------------------------------------------------------------------- behaviour

def _rates(succ, grasped, moved) -> dict:
    n_g = int(grasped.sum())
    return {"episodes": int(succ.size), "success": float(succ.mean()),
            "grasped": float(grasped.mean()), "door_moved": float(moved.mean()),
            "success_given_grasp": float((succ & grasped).sum() / n_g) if n_g else None}


def closed_loop_behaviour(record: Mapping, door_names: Sequence[str]) -> dict:
    """Success, grasp rate, success given a grasp per door type and overall, failure kinds
    and recoveries of one model's record (final_success ``[G, B]``, grasped and opening
    ``[G, B, T]``, door_type ``[B]``)."""
    succ, grasped, opening, door = _need(record, ("final_success", "grasped", "opening",
                                                  "door_type"))
    ev = events.episode_events_batch(grasped, opening, succ)
    s, g, m = succ > 0.5, ev["grasp"] >= 0, ev["onset"] >= 0
    if door.max() >= len(door_names):
        raise ValueError(f"door type {int(door.max())} has no name in {list(door_names)}")
    fail = ~s
    out = _rates(s, g, m)
    out["per_type"] = {name: _rates(s[:, door == d], g[:, door == d], m[:, door == d])
                       for d, name in enumerate(door_names) if (door == d).any()}
    out["success_per_member"] = s.mean(1).tolist()
    out["failures_never_grasped"] = _ratio((fail & ~g).sum(), fail.sum())
    out["failures_grasped_not_opened"] = _ratio((fail & g).sum(), fail.sum())
    out["recoveries"] = int(ev["recovery"].sum())
    out["regrasps"] = int(ev["regrasp"].sum())
    out["median_grasp_step"] = float(np.median(ev["grasp"][g])) if g.any() else None
    return out


# ----------------------------------------------------------------------------- text

def fmt(x, spec=".2g") -> str:
    """``x`` formatted with ``spec``, or ``n/a`` for an undefined number (None)."""
    return "n/a" if x is None else format(x, spec)


def _variance_split_text(d: Mapping) -> str:
    return "; ".join(
        f"{n} variance {fmt(d[n]['approach'])} approach, {fmt(d[n]['branch'])} branch, "
        f"{fmt(d[n]['after'])} after (branch/approach {fmt(d[n]['branch_over_approach'], '.3g')}, "
        f"branch/after {fmt(d[n]['branch_over_after'], '.3g')}, peak at step "
        f"{d[n]['peak_step_mean']:.1f})" for n in d if isinstance(d[n], Mapping)
    ) + f"; grasp at {d['grasp_mean']:.1f}, onset at {d['onset_mean']:.1f} (mean of " \
        f"{d['n_demos']} demos; approach after a {TRANSIENT}-step start-up transient)"


def _trigger_text(d: Mapping) -> str:
    f = d["f"]
    rise = ("n/a" if d["stall_rise"] is None else f"{d['stall_rise']:.0%}")
    return (f"f {fmt(f['stalled'], '.3f')} stalled vs {fmt(f['moving'], '.3f')} moving (ratio "
            f"{fmt(f['stalled_over_moving'], '.3g')}), {fmt(f['holding'], '.3f')} holding; "
            + "; ".join(f"{n} variance {fmt(v['stalled'])} stalled vs {fmt(v['moving'])} moving "
                        f"(ratio {fmt(v['stalled_over_moving'], '.3g')})"
                        for n, v in d["var"].items())
            + f" over {d['n_stalled']} stalled, {d['n_moving']} moving and {d['n_holding']} "
              f"holding steps; f rises >= {RISE:g}x within {RISE_WINDOW} steps of the stall in "
              f"{rise} of {d['stalled_episodes']} stalled episodes")


def _f_text(d: Mapping) -> str:
    def one(k):
        x = d[k]
        if x["percentiles"] is None:
            return f"{k}: no steps"
        p = x["percentiles"]
        return (f"{k} 5/50/95th percentiles {p['5']:.3f} / {p['50']:.3f} / {p['95']:.3f} "
                f"(covers {fmt(x['coverage'], '.0%')} of the range)")
    wm = d.get("windows")
    tail = "" if not wm else (
        f"; on the demos by phase: approach {fmt(wm['approach'], '.3f')}, branch "
        f"{fmt(wm['branch'], '.3f')}, after {fmt(wm['after'], '.3f')}")
    return ("past the start-up transient: " + "; ".join(one(k) for k in ("demos", "closed_loop")
                                                         if k in d) + tail)


def _diversity_text(d: Mapping) -> str:
    def one(k):
        c = d[k]
        tail = "" if "branch" not in c else (
            f", branch {fmt(c['branch'])} vs other {fmt(c['other'])} "
            f"(x{fmt(c['branch_over_other'], '.3g')})")
        return f"{k} spread {fmt(c['all'])}{tail}"
    return (f"{d['n_candidates']} candidates, horizon {d['horizon']}: {one('centroid')}; "
            f"{one('max_pairwise')}")


def _share_text(d: Mapping) -> str:
    return ("share of the candidates' statistic variance: " + ", ".join(
        f"{n} {fmt(v, '.0%')}" for n, v in d["variance"].items()) + "; of its range: " +
        ", ".join(f"{n} {fmt(v, '.0%')}" for n, v in d["range"].items())
        + f" ({d['steps_with_spread']} of {d['steps']} steps with a spread)")


def _behaviour_text(d: Mapping) -> str:
    per = ", ".join(f"{n} {v['success']:.0%} (grasp {v['grasped']:.0%}, given grasp "
                    f"{fmt(v['success_given_grasp'], '.0%')})" for n, v in d["per_type"].items())
    return (f"success {d['success']:.0%}, grasped {d['grasped']:.0%}, success given a grasp "
            f"{fmt(d['success_given_grasp'], '.0%')}, door moved {d['door_moved']:.0%} ({per});"
            f" of the failures {fmt(d['failures_never_grasped'], '.0%')} never grasped, "
            f"{fmt(d['failures_grasped_not_opened'], '.0%')} grasped but not opened; "
            f"{d['recoveries']} recoveries")


_TEXT = {"variance_split": _variance_split_text, "trigger": _trigger_text,
         "f_distribution": _f_text,
         "candidate_diversity": _diversity_text, "argmin_share": _share_text,
         "closed_loop_behaviour": _behaviour_text}


def describe(name: str, data: Mapping) -> str:
    """One line of text for the dict that diagnostic ``name`` returned."""
    if name not in _TEXT:
        raise ValueError(f"no text for diagnostic {name!r}; have {list(_TEXT)}")
    return _TEXT[name](data)
