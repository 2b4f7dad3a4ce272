"""Task events of recorded door episodes: grasp, door-motion onset, re-grasp, recovery, and
the stalled / moving / holding steps. Plain numpy on host arrays.

Conventions: in closed-loop records (the evaluated-record contract) ``grasped [..., T]`` and
``opening [..., T]`` are the state *after* control step t, which the model reads as its input
at step t + 1; in demonstration records they are the state observed *at* step t (the model's
input at t). Every function here takes either and returns steps in the same convention. Per
episode:

- grasp ``g``: first t with ``grasped[t]``; onset ``o``: first t with ``opening[t] > ONSET``;
- re-grasp: the gripper lets go after ``g`` and grasps again (a rise of ``grasped`` at some
  transition t -> t+1 with t >= g);
- delay ``o - g``; a success is a *recovery* if the delay exceeds ``RECOVERY_DELAY`` (the
  first pushes went the wrong way; demos move the door ~5 steps after the grasp) or it
  re-grasped.

Step classes (the foresight's trigger), for step t >= 1 with increment ``opening[t] -
opening[t-1]`` and ``s`` the first step with ``success[s]`` (the env's latched flag; ``T``
if never):

- *moving*: ``t < s`` and increment >= ``MOVING_EPS``: the door is being opened;
- *stalled*: ``t < s``, grasped at t, ``|increment| < MOVING_EPS`` and ``t >= g +
  STALL_AFTER_GRASP`` (past the few steps a correct grasp needs before the door starts to
  move): the robot holds the handle and the door does not give;
- *holding*: ``t >= s``: the door is open and held (whatever it does), kept apart because a
  finished door that does not move is not a door that does not give.

A closing door before success (increment <= -MOVING_EPS) is in no class. ``MOVING_EPS`` =
1e-3 of the door's travel per step: a door being opened moves ~0.05 a step (0.02 -> 0.5 in
about 10 steps), a held door moves < 1e-4. ``stall_onsets``: the first stalled step of each
episode (-1: none).

Vectorised helpers return -1 for "never" (``first_true_steps``); the scalar ``episode_events``
keeps ``None`` (JSON ``null``).
"""
from __future__ import annotations

import numpy as np

ONSET = 0.02          # door-motion onset: first step with opening > 0.02
RECOVERY_DELAY = 15   # a success whose door moved > 15 steps after the grasp (demos: ~5) is a
                      # recovery (the first pushes went the wrong way), as is a re-grasp
MOVING_EPS = 1e-3     # opening increment per step that counts as the door moving
STALL_AFTER_GRASP = 6  # stalled steps start this many steps after the grasp (demos: the door
                       # moves ~5 steps after it)

__all__ = ["ONSET", "RECOVERY_DELAY", "MOVING_EPS", "STALL_AFTER_GRASP", "first_true",
           "episode_events", "first_true_steps", "grasp_steps", "onset_steps",
           "episode_events_batch", "opening_increment", "before_success", "step_classes",
           "stall_onsets"]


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


def observed_steps(steps) -> np.ndarray:
    """Closed-loop event steps ``[...]`` (states after control step t) as the steps at which
    the model reads them, t + 1 (the demonstrations' convention); -1 (never) stays -1."""
    steps = np.asarray(steps)
    return np.where(steps >= 0, steps + 1, -1)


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


def before_success(success) -> np.ndarray:
    """``success [..., T]`` (latched 0/1) -> bool ``[..., T]``: steps before the first success."""
    succ = np.asarray(success) > 0.5
    return ~np.logical_or.accumulate(succ, axis=-1)


def step_classes(grasped, opening, success) -> dict[str, np.ndarray]:
    """The stalled / moving / holding masks (module docstring): bool ``[..., T]`` each, from
    ``grasped``, ``opening`` and ``success [..., T]`` (t = 0 is in none)."""
    grasped = np.asarray(grasped, dtype=bool)
    g = grasp_steps(grasped)
    t = np.arange(grasped.shape[-1])
    before = before_success(success)
    inc = opening_increment(opening)
    late = (np.expand_dims(g, -1) >= 0) & (t >= np.expand_dims(g, -1) + STALL_AFTER_GRASP)
    with np.errstate(invalid="ignore"):
        still, up = np.abs(inc) < MOVING_EPS, inc >= MOVING_EPS
    return {"stalled": before & grasped & late & still, "moving": before & up,
            "holding": ~before & (t >= 1)}


def stall_onsets(grasped, opening, success) -> np.ndarray:
    """First stalled step of each episode ``[...]`` (-1: never stalled)."""
    return first_true_steps(step_classes(grasped, opening, success)["stalled"])
