"""Attractor visits of online hidden states (the inputs of the paper's claim about Fig. 3).

Attractors: for each door type d, the centroid ``c_d [H]`` of the demonstrations' open-loop
hidden states from their door-motion onset on, pooled over the demos of that type (every step
``t >= onset`` of every demo of type d weighs the same). Beside them the *shared* centroid
``c_s``: the demos' states from the grasp to the step before the onset, pooled over all types,
where the three types' demos are still one motion. An online episode that grasped at step
``g`` is labelled at each step ``t >= g`` with its nearest centroid among ``c_s, c_0 .. c_K``
(Euclidean, ties to the shared class, then to the lower type). A state in the shared region is
therefore not a visit of any type's attractor: a model that goes straight from the branch to
the right attractor is labelled shared, then right, and never visits a wrong one. Per episode:

- *first*: its first type label (-1: only shared labels);
- *switch*: a wrong type's label followed later by the true type's (the hidden state left a
  wrong attractor for the right one);
- *correct*: among grasped successes, its last label is the true door type.

``episode_visits`` gives these per episode for one model member (one set of demo and online
states); ``summarise_visits`` pools any number of members into the reported dict (the switch
rate among episodes whose first type label was wrong, and among all grasped episodes);
``attractor_visits`` is both for one member. Plain numpy.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["SHARED", "centroids", "shared_centroid", "episode_labels", "episode_visits",
           "summarise_visits", "attractor_visits"]

SHARED = -1  # the label of the shared region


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


def shared_centroid(demo_hidden, demo_grasp, demo_onset) -> np.ndarray:
    """The demos' mean hidden state from the grasp to the step before the onset ``[H]``
    (``demo_hidden [N, T, H]``, ``demo_grasp [N]``, ``demo_onset [N]``; demos with an empty
    span left out)."""
    h = np.asarray(demo_hidden, dtype=float)
    g, o = np.asarray(demo_grasp), np.asarray(demo_onset)
    spans = [h[n, g[n]:o[n]] for n in range(h.shape[0]) if 0 <= g[n] < o[n]]
    if not spans:
        raise ValueError("no demonstration grasps before its door moves: the shared region "
                         "is empty")
    return np.concatenate(spans).mean(0)


def _grasp_array(grasp, B: int) -> np.ndarray:
    g = np.array([-1 if v is None else int(v) for v in np.asarray(grasp, dtype=object)
                  .reshape(-1)])
    if g.shape != (B,):
        raise ValueError(f"grasp must be [B={B}], got {len(g)} entries")
    return g


def episode_labels(cents: np.ndarray, shared: np.ndarray, hidden) -> np.ndarray:
    """Nearest-centroid labels ``[T]`` of one episode's states ``hidden [T, H]``: ``SHARED``
    or a type index (ties to the shared class, then to the lower type)."""
    allc = np.concatenate([np.asarray(shared)[None], np.asarray(cents)])
    d = ((np.asarray(hidden, dtype=float)[:, None, :] - allc[None]) ** 2).sum(-1)
    return np.argmin(d, axis=1) - 1


def _switched(lab: np.ndarray, true: int) -> bool:
    wrong = np.flatnonzero((lab != SHARED) & (lab != true))
    return bool(wrong.size and np.any(lab[wrong[0]:] == true))


def episode_visits(demo_hidden, demo_type, demo_grasp, demo_onset, online_hidden, grasp,
                   success, door_type) -> dict:
    """Per-episode attractor labels of one member.

    Args:
      demo_hidden ``[N, T, H]``, demo_type ``[N]``, demo_grasp ``[N]``, demo_onset ``[N]``:
        open-loop demo states and events.
      online_hidden ``[B, T', H]``: closed-loop states (after each step).
      grasp ``[B]``: first grasp step, ``None`` or -1 for never, at most ``T'``.
      success ``[B]`` (0/1), door_type ``[B]`` int.
    Returns bool arrays ``[B]``: ``grasped`` (a grasp with at least one state from it on: an
    episode whose grasp is seen at step ``T'``, grasped at its last recorded step, has no
    state to label and counts as not grasped), ``first_wrong`` (the first type label is not
    the true type), ``switch``, ``success``, ``correct`` (meaningful only where ``grasped &
    success``), and int ``n_visited`` (distinct type labels; 0 if not grasped), ``first``.
    """
    hid = np.asarray(online_hidden, dtype=float)
    door = np.asarray(door_type)
    B = hid.shape[0]
    if hid.ndim != 3 or door.shape != (B,) or np.shape(success) != (B,):
        raise ValueError(f"need online_hidden [B, T, H], success [B], door_type [B]; got "
                         f"{hid.shape}, {np.shape(success)}, {door.shape}")
    n_types = int(max(np.max(demo_type), np.max(door))) + 1
    cents = centroids(demo_hidden, demo_type, demo_onset, n_types)
    shared = shared_centroid(demo_hidden, demo_grasp, demo_onset)
    g = _grasp_array(grasp, B)
    if np.any(g > hid.shape[1]):
        raise ValueError(f"grasp steps must be at most T'={hid.shape[1]}, got {g.max()}")
    g = np.where(g < hid.shape[1], g, -1)
    succ = np.asarray(success, dtype=float) > 0.5
    n_vis, first = np.zeros(B, int), np.full(B, SHARED)
    correct, switch = np.zeros(B, bool), np.zeros(B, bool)
    for i in np.flatnonzero(g >= 0):
        lab = episode_labels(cents, shared, hid[i, g[i]:])
        types = lab[lab != SHARED]
        n_vis[i] = len(np.unique(types))
        first[i] = types[0] if types.size else SHARED
        correct[i] = lab[-1] == door[i]
        switch[i] = _switched(lab, int(door[i]))
    first_wrong = (g >= 0) & (first != SHARED) & (first != door)
    return {"grasped": g >= 0, "first_wrong": first_wrong, "switch": switch, "success": succ,
            "correct": correct, "n_visited": n_vis, "first": first}


def summarise_visits(per_member: Sequence[dict]) -> dict:
    """Pool ``episode_visits`` outputs: ``switch_given_wrong`` (share of the grasped episodes
    whose first type label was wrong that switch to the true type), ``switch`` (share of all
    grasped episodes that switch), ``first_wrong`` (share of grasped episodes that first
    visit a wrong attractor), ``correct`` (share of grasped successes ending on the true
    type), ``multi`` (share of grasped episodes visiting >= 2 type attractors), and the
    counts ``episodes``, ``grasped_episodes`` (those with a state from the grasp on, so
    possibly fewer than the episodes that grasp), ``first_wrong_episodes``, ``successes``;
    shares are None when their count is 0."""
    cat = {k: np.concatenate([np.asarray(m[k]) for m in per_member])
           for k in ("grasped", "first_wrong", "switch", "success", "correct", "n_visited")}
    g = cat["grasped"]
    gs = g & cat["success"]
    fw = cat["first_wrong"]

    def share(x):
        return float(np.mean(x)) if x.size else None

    return {"switch_given_wrong": share(cat["switch"][fw]), "switch": share(cat["switch"][g]),
            "first_wrong": share(fw[g]), "correct": share(cat["correct"][gs]),
            "multi": share(cat["n_visited"][g] >= 2), "episodes": int(g.size),
            "grasped_episodes": int(g.sum()), "first_wrong_episodes": int(fw.sum()),
            "successes": int(gs.sum())}


def attractor_visits(demo_hidden, demo_type, demo_grasp, demo_onset, online_hidden, grasp,
                     success, door_type) -> dict:
    """``summarise_visits`` of one member's ``episode_visits`` (same arguments)."""
    return summarise_visits([episode_visits(demo_hidden, demo_type, demo_grasp, demo_onset,
                                            online_hidden, grasp, success, door_type)])
