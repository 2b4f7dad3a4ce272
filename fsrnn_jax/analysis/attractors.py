"""Attractor visits of online hidden states (the inputs of the paper's claim about Fig. 3).

Attractors: for each door type d, the centroid ``c_d [H]`` of the demonstrations' open-loop
hidden states from their door-motion onset on, pooled over the demos of that type (every step
``t >= onset`` of every demo of type d weighs the same). An online episode that grasped at
step ``g`` is labelled at each step ``t >= g`` with its nearest centroid (Euclidean,
``argmin_d |h_t - c_d|``, ties to the lower type). Per episode:

- *multi*: it visits >= 2 attractors after the grasp (an episode that never grasped counts as
  not multi in ``multi`` and is left out of ``multi_among_grasped``);
- *correct*: among grasped successes, its last label is the true door type.

``episode_visits`` gives these per episode for one model member (one set of demo and online
states); ``summarise_visits`` pools any number of members into the reported dict;
``attractor_visits`` is both for one member. Plain numpy.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["centroids", "episode_visits", "summarise_visits", "attractor_visits"]


def centroids(demo_hidden, demo_type, demo_onset, n_types: int) -> np.ndarray:
    """Per door type, the mean demo hidden state from the onset on: ``[n_types, H]``.

    ``demo_hidden [N, T, H]``, ``demo_type [N]`` int, ``demo_onset [N]`` int (>= 0).
    """
    h = np.asarray(demo_hidden, dtype=float)
    typ = np.asarray(demo_type)
    ons = np.asarray(demo_onset)
    if h.ndim != 3 or typ.shape != (h.shape[0],) or ons.shape != (h.shape[0],):
        raise ValueError(f"need demo_hidden [N, T, H], demo_type [N], demo_onset [N]; got "
                         f"{h.shape}, {typ.shape}, {ons.shape}")
    if (ons < 0).any() or (ons >= h.shape[1]).any():
        raise ValueError(f"demo onsets must lie in [0, {h.shape[1]}); got {ons.tolist()}")
    out = []
    for d in range(n_types):
        idx = np.flatnonzero(typ == d)
        if idx.size == 0:
            raise ValueError(f"no demonstration of door type {d}: its attractor is undefined")
        out.append(np.concatenate([h[n, ons[n]:] for n in idx]).mean(0))
    return np.stack(out)


def _grasp_array(grasp, B: int) -> np.ndarray:
    g = np.array([-1 if v is None else int(v) for v in np.asarray(grasp, dtype=object)
                  .reshape(-1)])
    if g.shape != (B,):
        raise ValueError(f"grasp must be [B={B}], got {len(g)} entries")
    return g


def episode_visits(demo_hidden, demo_type, demo_onset, online_hidden, grasp, success,
                   door_type) -> dict:
    """Per-episode attractor labels of one member.

    Args:
      demo_hidden ``[N, T, H]``, demo_type ``[N]``, demo_onset ``[N]``: open-loop demo states.
      online_hidden ``[B, T', H]``: closed-loop states (after each step).
      grasp ``[B]``: first grasp step, ``None`` or -1 for never.
      success ``[B]`` (0/1), door_type ``[B]`` int.
    Returns bool arrays ``[B]``: ``grasped``, ``multi``, ``success``, ``correct`` (meaningful
    only where ``grasped & success``) and ``n_visited`` int ``[B]`` (0 if never grasped).
    """
    hid = np.asarray(online_hidden, dtype=float)
    door = np.asarray(door_type)
    B = hid.shape[0]
    if hid.ndim != 3 or door.shape != (B,) or np.shape(success) != (B,):
        raise ValueError(f"need online_hidden [B, T, H], success [B], door_type [B]; got "
                         f"{hid.shape}, {np.shape(success)}, {door.shape}")
    n_types = int(max(np.max(demo_type), np.max(door))) + 1
    cents = centroids(demo_hidden, demo_type, demo_onset, n_types)
    g = _grasp_array(grasp, B)
    succ = np.asarray(success, dtype=float) > 0.5
    n_vis = np.zeros(B, int)
    correct = np.zeros(B, bool)
    for i in np.flatnonzero(g >= 0):
        hs = hid[i, g[i]:]
        lab = np.argmin(((hs[:, None, :] - cents[None]) ** 2).sum(-1), axis=1)
        n_vis[i] = len(np.unique(lab))
        correct[i] = lab[-1] == door[i]
    return {"grasped": g >= 0, "multi": n_vis >= 2, "success": succ, "correct": correct,
            "n_visited": n_vis}


def summarise_visits(per_member: Sequence[dict]) -> dict:
    """Pool ``episode_visits`` outputs: ``multi`` (share of all episodes), ``correct`` (share
    of grasped successes), ``episodes``, ``successes`` (grasped successes),
    ``multi_among_grasped``, ``grasped_episodes``; shares are None when their count is 0."""
    cat = {k: np.concatenate([np.asarray(m[k]) for m in per_member])
           for k in ("grasped", "multi", "success", "correct")}
    gs = cat["grasped"] & cat["success"]

    def share(x):
        return float(np.mean(x)) if x.size else None

    return {"multi": share(cat["multi"]), "correct": share(cat["correct"][gs]),
            "episodes": int(cat["multi"].size), "successes": int(gs.sum()),
            "multi_among_grasped": share(cat["multi"][cat["grasped"]]),
            "grasped_episodes": int(cat["grasped"].sum())}


def attractor_visits(demo_hidden, demo_type, demo_onset, online_hidden, grasp, success,
                     door_type) -> dict:
    """``summarise_visits`` of one member's ``episode_visits`` (same arguments)."""
    return summarise_visits([episode_visits(demo_hidden, demo_type, demo_onset, online_hidden,
                                            grasp, success, door_type)])
