"""Task events of recorded door episodes: grasp, door-motion onset, re-grasp, recovery, and
the blocked / moving steps after a grasp. Plain numpy on host arrays.

Conventions (the evaluated-record contract): ``grasped [..., T]`` and ``opening [..., T]`` are
the state *after* control step t. Per episode:

- grasp ``g``: first t with ``grasped[t]``; onset ``o``: first t with ``opening[t] > ONSET``;
- re-grasp: the gripper lets go after ``g`` and grasps again (a rise of ``grasped`` at some
  transition t -> t+1 with t >= g);
- delay ``o - g``; a success is a *recovery* if the delay exceeds ``RECOVERY_DELAY`` (the
  first pushes went the wrong way; demos move the door ~5 steps after the grasp) or it
  re-grasped.

Blocked / moving (the foresight's trigger): step t (t >= 1) with increment
``opening[t] - opening[t-1]``. *Moving*: increment >= ``MOVING_EPS``. *Blocked*: grasped at
t, ``|increment| < MOVING_EPS`` and ``t >= g + BLOCKED_AFTER_GRASP`` (past the few steps a
correct grasp needs before the door starts to move). A closing door (increment <=
-MOVING_EPS) is neither. ``MOVING_EPS`` = 1e-3 of the door's travel per step: a door being
opened moves ~0.05 a step (0.02 -> 0.5 in about 10 steps), a held door moves < 1e-4.

Vectorised helpers return -1 for "never" (``first_true_steps``); the scalar ``episode_events``
keeps ``None`` (JSON ``null``).
"""
from __future__ import annotations

import numpy as np

ONSET = 0.02          # door-motion onset: first step with opening > 0.02
RECOVERY_DELAY = 15   # a success whose door moved > 15 steps after the grasp (demos: ~5) is a
                      # recovery (the first pushes went the wrong way), as is a re-grasp
MOVING_EPS = 1e-3     # opening increment per step that counts as the door moving
BLOCKED_AFTER_GRASP = 6  # blocked steps start this many steps after the grasp

__all__ = ["ONSET", "RECOVERY_DELAY", "MOVING_EPS", "BLOCKED_AFTER_GRASP", "first_true",
           "episode_events", "first_true_steps", "grasp_steps", "onset_steps",
           "episode_events_batch", "opening_increment", "moving_mask", "blocked_mask"]


def first_true(a: np.ndarray) -> int | None:
    """First index where a [T] is true, or None."""
    idx = np.flatnonzero(a)
    return int(idx[0]) if idx.size else None


def episode_events(grasped: np.ndarray, opening: np.ndarray, success: float) -> dict:
    """Grasp step, door-motion onset, re-grasp and recovery flags of one episode ([T] each)."""
    g = first_true(grasped)
    o = first_true(opening > ONSET)
    regrasp = bool(g is not None and np.any(np.diff(grasped.astype(int)) < 0)
                   and np.any(np.diff(grasped.astype(int))[g:] > 0))
    delay = None if (g is None or o is None) else o - g
    recovery = bool(success > 0.5 and ((delay is not None and delay > RECOVERY_DELAY) or regrasp))
    return {"grasp": g, "onset": o, "delay": delay, "regrasp": regrasp, "recovery": recovery}


# ----------------------------------------------------------------------------- vectorised

def first_true_steps(a) -> np.ndarray:
    """``a [..., T]`` bool -> int ``[...]``: first t with ``a[..., t]``, -1 where never."""
    a = np.asarray(a, dtype=bool)
    return np.where(a.any(-1), a.argmax(-1), -1)


def grasp_steps(grasped) -> np.ndarray:
    """``grasped [..., T]`` -> first grasped step ``[...]`` (-1: never grasped)."""
    return first_true_steps(grasped)


def onset_steps(opening) -> np.ndarray:
    """``opening [..., T]`` -> first step with ``opening > ONSET`` ``[...]`` (-1: never)."""
    return first_true_steps(np.asarray(opening) > ONSET)


def episode_events_batch(grasped, opening, success) -> dict:
    """``episode_events`` over ``grasped, opening [..., T]`` and ``success [...]`` at once.

    Returns int arrays ``grasp``, ``onset``, ``delay`` (-1 where undefined; a delay can be
    negative only if the door moved before the grasp, so undefined is also flagged by
    ``grasp < 0 | onset < 0``) and bool arrays ``regrasp``, ``recovery``, all ``[...]``.
    """
    grasped = np.asarray(grasped, dtype=bool)
    g = grasp_steps(grasped)
    o = onset_steps(opening)
    T = grasped.shape[-1]
    rise = np.diff(grasped.astype(int), axis=-1) > 0           # [..., T-1], transition t -> t+1
    after = np.arange(T - 1) >= np.expand_dims(g, -1)
    regrasp = (g >= 0) & np.any(rise & after, axis=-1)
    defined = (g >= 0) & (o >= 0)
    delay = np.where(defined, o - g, -1)
    recovery = (np.asarray(success) > 0.5) & ((defined & (delay > RECOVERY_DELAY)) | regrasp)
    return {"grasp": g, "onset": o, "delay": delay, "regrasp": regrasp, "recovery": recovery}


def opening_increment(opening) -> np.ndarray:
    """``opening [..., T]`` -> ``opening[t] - opening[t-1]`` ``[..., T]`` (NaN at t = 0)."""
    op = np.asarray(opening, dtype=float)
    pad = np.full(op.shape[:-1] + (1,), np.nan)
    return np.concatenate([pad, np.diff(op, axis=-1)], axis=-1)


def moving_mask(opening) -> np.ndarray:
    """Steps whose opening increased by >= ``MOVING_EPS`` ``[..., T]`` (t = 0 never)."""
    with np.errstate(invalid="ignore"):
        return opening_increment(opening) >= MOVING_EPS


def blocked_mask(grasped, opening) -> np.ndarray:
    """Grasped steps >= ``BLOCKED_AFTER_GRASP`` after the first grasp whose door did not move
    (``|increment| < MOVING_EPS``) ``[..., T]``."""
    grasped = np.asarray(grasped, dtype=bool)
    g = grasp_steps(grasped)
    t = np.arange(grasped.shape[-1])
    late = (np.expand_dims(g, -1) >= 0) & (t >= np.expand_dims(g, -1) + BLOCKED_AFTER_GRASP)
    with np.errstate(invalid="ignore"):
        still = np.abs(opening_increment(opening)) < MOVING_EPS
    return grasped & late & still
