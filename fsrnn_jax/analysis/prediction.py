"""How well a model predicts, per output group: one step ahead, T steps imagined, and which
future the foresight's candidates imagine. Plain numpy on host arrays.

Output dims ``[..., D]`` are split into named groups (``groups = {name: (lo, hi)}``, hi None =
to the end; the door world's are ``fsrnn_jax.diagnostics.GROUPS``: arm joints, gripper, image
features). An error is the root mean square over a group's dims and the steps counted.

- ``one_step_errors(mean [N, T, D], x [N, T, D])``: ``mean[:, t]`` (the prediction read at
  step t) against ``x[:, t + 1]``, per group, beside ``x[:, t]`` ("it stays as it is", the
  baseline any model must beat), and the predicted std ``sqrt(var)`` where ``var`` is given.
  Steps from ``1 + skip`` on (``skip``: the start-up transient).
- ``imagination_errors(imagined [N, T, D], x, horizon, masks)``: ``imagined[:, t]`` is
  ``o_{t+T}`` imagined in closed loop from the unperturbed state at step t (the foresight's
  rollout without noise); against the data's ``x[:, t + T]`` and the "nothing moves"
  baseline ``x[:, t]``, per group and per phase (``masks = {phase: bool [N, T]}`` over the
  step t at which the imagination starts).
- ``candidate_futures(final [N, T, n, D], futures [K, N, T, D], mask, dims)``: at each
  masked step, which of the K futures (e.g. the three door types' data futures
  ``x^k_{t+T}`` of the same placement) each candidate's imagined ``o_{t+T}`` is nearest to
  (Euclidean over ``dims``); the share of candidates nearest each future, and the number of
  distinct futures the candidates of a step come nearest to: do they imagine different
  motions, or one?
- ``choose_by_fit(candidates, reference)``: the rule that picks a training setting (e.g. the
  NLL's beta) by one-step fit: the first candidate, in the given order, whose error in every
  group is at most the reference model's; if none is, the one whose worst group is nearest.
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np

__all__ = ["one_step_errors", "imagination_errors", "candidate_futures", "choose_by_fit"]


def _slice(groups: Mapping, name: str) -> slice:
    lo, hi = groups[name]
    return slice(lo, hi)


def _rms(d, mask) -> float | None:
    """Root mean square of ``d [N, T, g]`` over the masked ``[N, T]`` steps and the dims."""
    if not mask.any():
        return None
    return float(np.sqrt(np.mean(d[mask] ** 2)))


def one_step_errors(mean, x, groups: Mapping, var=None, skip: int = 0) -> dict:
    """Per group: ``{"error", "baseline", "std"}`` (RMS of mean[t] - x[t+1], of x[t] - x[t+1],
    mean predicted std), over steps ``t >= skip`` and ``t <= T - 2``; ``std`` is None without
    ``var``. ``mean``, ``x``, ``var`` ``[N, T, D]``."""
    mean, x = np.asarray(mean, float), np.asarray(x, float)
    if mean.shape != x.shape or mean.ndim != 3:
        raise ValueError(f"need mean and x [N, T, D] of one shape, got {mean.shape}, {x.shape}")
    T = x.shape[1]
    mask = np.broadcast_to((np.arange(T - 1) >= skip)[None], (x.shape[0], T - 1))
    out = {}
    for name in groups:
        sl = _slice(groups, name)
        out[name] = {"error": _rms(mean[:, :-1, sl] - x[:, 1:, sl], mask),
                     "baseline": _rms(x[:, :-1, sl] - x[:, 1:, sl], mask),
                     "std": None if var is None else float(np.mean(np.sqrt(
                         np.asarray(var, float)[:, :-1, sl][mask])))}
    return out


def imagination_errors(imagined, x, horizon: int, groups: Mapping,
                       masks: Mapping[str, np.ndarray]) -> dict:
    """``{phase: {group: {"error", "baseline", "steps"}}}``: imagined ``o_{t+T}`` (``imagined
    [N, T, D]``, row t started at step t) against ``x[:, t + T]`` and against ``x[:, t]``, over
    the steps of each phase mask ``[N, T]`` with ``t + T <= T_data - 1``."""
    im, x = np.asarray(imagined, float), np.asarray(x, float)
    if im.shape != x.shape or im.ndim != 3:
        raise ValueError(f"need imagined and x [N, T, D] of one shape, got {im.shape}, "
                         f"{x.shape}")
    N, T, _ = x.shape
    if not 1 <= horizon < T:
        raise ValueError(f"horizon must be in [1, {T - 1}], got {horizon}")
    valid = np.arange(T) + horizon <= T - 1
    fut = np.concatenate([x[:, horizon:], np.zeros((N, horizon, x.shape[2]))], 1)
    out = {}
    for phase, m in masks.items():
        m = np.asarray(m, bool) & valid[None]
        out[phase] = {name: {"error": _rms((im - fut)[..., _slice(groups, name)], m),
                             "baseline": _rms((x - fut)[..., _slice(groups, name)], m),
                             "steps": int(m.sum())} for name in groups}
    return out


def candidate_futures(final, futures, mask, dims: tuple[int, int | None],
                      true_index=None) -> dict:
    """Which future each candidate imagines (module docstring).

    ``final [N, T, n, D]``: the candidates' imagined ``o_{t+T}`` per step; ``futures [K, N, T,
    D]``: the K reference futures for each step; ``mask [N, T]``: the steps counted;
    ``true_index [N]`` (optional): which future is the episode's own. Returns ``{"share":
    [K] candidates nearest each future, "distinct_mean": mean number of distinct nearest
    futures per step, "distinct_share": {1..K: share of steps}, "own_share": share nearest
    the own future (None without ``true_index``), "steps"}``.
    """
    c, f = np.asarray(final, float), np.asarray(futures, float)
    m = np.asarray(mask, bool)
    if c.ndim != 4 or f.ndim != 4 or f.shape[1:3] != c.shape[:2] or m.shape != c.shape[:2]:
        raise ValueError(f"need final [N, T, n, D], futures [K, N, T, D], mask [N, T]; got "
                         f"{c.shape}, {f.shape}, {m.shape}")
    sl = slice(*dims)
    K = f.shape[0]
    d = np.linalg.norm(c[:, :, :, None, sl] - np.moveaxis(f, 0, 2)[:, :, None, :, sl],
                       axis=-1)                                    # [N, T, n, K]
    near = d.argmin(-1)[m]                                         # [M, n]
    if near.size == 0:
        return {"share": None, "distinct_mean": None, "distinct_share": None,
                "own_share": None, "steps": 0}
    distinct = np.array([len(np.unique(r)) for r in near])
    own = None
    if true_index is not None:
        t_idx = np.broadcast_to(np.asarray(true_index)[:, None], m.shape)[m]   # [M]
        own = float(np.mean(near == t_idx[:, None]))
    return {"share": [float(np.mean(near == k)) for k in range(K)],
            "distinct_mean": float(distinct.mean()),
            "distinct_share": {str(k): float(np.mean(distinct == k)) for k in range(1, K + 1)},
            "own_share": own, "steps": int(m.sum())}


def choose_by_fit(candidates: Mapping, reference: Mapping) -> dict:
    """``candidates``: ``{name: {group: error}}`` in order of preference (e.g. beta
    ascending: the plain NLL first); ``reference``: ``{group: error}`` (e.g. the
    deterministic rnn's). Returns ``{"choice", "meets_reference" (bool), "worst_ratio":
    {name: max over groups of error / reference error}}``: the first candidate whose every
    group's ratio is <= 1, else the one with the smallest worst ratio (the first on a tie)."""
    if not candidates:
        raise ValueError("choose_by_fit needs at least one candidate")
    worst = {}
    for name, errs in candidates.items():
        missing = set(reference) - set(errs)
        if missing:
            raise ValueError(f"candidate {name!r} lacks groups {sorted(missing)}")
        worst[name] = max(errs[g] / reference[g] for g in reference)
    ok = [n for n in candidates if worst[n] <= 1.0]
    choice = ok[0] if ok else min(candidates, key=lambda n: worst[n])
    return {"choice": choice, "meets_reference": bool(ok), "worst_ratio": worst}
