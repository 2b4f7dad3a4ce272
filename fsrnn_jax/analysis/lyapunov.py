r"""Per-time-step Lyapunov exponents from exact Jacobians (paper Fig. 4).

Method (Benettin et al. 1980; Shimada & Nagashima 1979). For a discrete-time map
``h_{t+1} = F_t(h_t)`` on a flat state ``h in R^D`` with Jacobians ``J_t = dF_t/dh (h_t)``,
carry an orthonormal frame ``Q_t in R^{D x k}`` and re-orthonormalise every step::

    Z_t = J_t Q_{t-1},     Z_t = Q_t R_t   (thin QR),
    per_step[t, i] = log |R_t[i, i]| / dt,      cumulative[i] = mean_t per_step[t, i].

``per_step[t, i]`` is the *local* (one-step, finite-time) exponent of the i-th direction at
time t; as ``T -> inf`` ``cumulative`` converges to the Lyapunov spectrum, in descending
order. Column 0 tracks the most expanding direction: ``per_step[:, 0]`` is the
*largest per-time-step Lyapunov exponent*, the quantity the paper plots over the task
("higher values represent that stronger chaotic properties are embedded at that timing").
Since ``Q_t`` is orthonormal, ``sum_i log|R_t[i, i]| = log|det J_t|`` when ``k = D`` (the
volume-contraction identity the tests use as a check).

Details that matter:

- Jacobians are exact (forward-mode AD). ``J_t Q`` is computed as ``k`` Jacobian-vector
  products of ``jax.linearize``-d ``F_t``; this equals ``jax.jacfwd(F_t)(h_t) @ Q`` (jacfwd
  *is* a vmap of JVPs over the identity) at ``k / D`` of the cost.
- Pytree states (e.g. an LSTM carry ``(c, h)``) are flattened with
  ``jax.flatten_util.ravel_pytree``; the exponents are those of the map on the
  concatenated vector.
- The initial frame ``Q_0`` is a fixed pseudo-random orthonormal ``[D, k]`` matrix (numpy
  seed 0; pass ``q0`` to override). A generic frame avoids an accidental alignment with
  coordinate axes (e.g. a block-structured carry). The first few per-step values depend on
  ``Q_0`` until the frame has aligned with the leading Lyapunov vectors (at a rate
  ``exp(-(lambda_1 - lambda_2) t)``); use ``burn_in`` to drop them from ``cumulative``.
- ``log |R_ii|`` is floored at ``log(finfo.tiny)`` so an exactly singular Jacobian gives a
  very negative finite value instead of ``-inf`` (keeps plots and means finite).
- Everything is ``lax.scan`` over time and jit-compatible. ``step_fn`` must be a pure
  function; treat it as static under ``jit`` (``jax.jit(partial(lyapunov_spectrum,
  step_fn), static_argnames=("T", "k", "burn_in"))``, or close over it). Both functions are
  ``vmap``-able over episodes.

Which map? (the choice for Fig. 4)
----------------------------------
The recurrent model is ``h_{t+1} = cell(h_t, x_t)`` with output ``o_{t+1} = readout(h_{t+1})``.
Along an online (closed-loop) episode there are two natural maps whose Jacobians one can take
at the recorded hidden states:

1. **Driven map** ``F_t(h) = cell(h, x_t^obs)`` -- the input is held at the sensor value that
   was actually *observed* at step t (the world's response to the commanded joints).
   ``J_t = d cell / d h (h_t, x_t^obs)``. This is the sensitivity of the hidden dynamics to the
   hidden state under the real feedback: exactly the computation the model performs during
   online prediction. Use ``lyapunov_along(lambda h, x: cell(params, h, x)[0], states,
   observed_inputs)``.
2. **Closed-loop map** ``G(h) = cell(h, readout(h))`` (or on the joint state ``(h, x)``,
   ``(h, x) -> (cell(h, x), readout(cell(h, x)))``) -- the input is the model's *own*
   prediction. ``G`` is autonomous (no external input), so it is the classical dynamical
   system of the model's "imagination" (as in the foresight rollouts); its Jacobian adds the
   feedback path through the output layer, but not through the world. Use
   ``lyapunov_along(lambda h, _: G(h), states, None)`` at the recorded states, or
   ``lyapunov_spectrum(lambda h, _: G(h), h0, None, T)`` for a free-running orbit.

**Recommendation for Fig. 4: the driven map along online trajectories** (option 1), because
that is what happens during online prediction: the hidden state is driven by the observed
sensors at every step. Plot the largest exponent ``per_step[:, 0]`` against time and mark the
grasp and the door-motion onset. Record as ``states`` the hidden states *as fed to the cell*
at each step, i.e. after any hidden-state noise or foresight selection: the selected noise
``eps_{j*}`` is a locally constant additive shift, so ``d(h + eps_{j*})/dh = I`` and the
exponent is the cell's. Report which map was used next to any figure; the closed-loop map
is the one to use for free-running (imagined) trajectories.

State/input alignment convention used by ``lyapunov_along``: ``states[t]`` is the hidden
state *entering* step t and ``inputs[t]`` the input consumed at step t, so that
``states[t + 1] == step_fn(states[t], inputs[t])`` for a consistent trajectory. The
Jacobian of step t is taken at ``(states[t], inputs[t])``.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

__all__ = ["LyapunovResult", "lyapunov_spectrum", "lyapunov_along", "default_frame"]

StepFn = Callable[[Any, Any], Any]


class LyapunovResult(NamedTuple):
    """``per_step [T, k]`` local exponents; ``cumulative [k]`` their time mean (after
    ``burn_in``). Unpacks as ``per_step, cumulative = ...``."""

    per_step: jax.Array
    cumulative: jax.Array


def default_frame(d: int, k: int, dtype=jnp.float32) -> jax.Array:
    """The fixed pseudo-random orthonormal initial frame ``[d, k]`` (numpy seed 0).

    Nested: ``default_frame(d, k) == default_frame(d, d)[:, :k]``, so the ``k`` leading
    exponents computed with ``k < D`` equal the first ``k`` of the full spectrum exactly.
    """
    z = np.random.default_rng(0).standard_normal((d, d))[:, :k]
    q, r = np.linalg.qr(z)
    q = q * np.sign(np.diag(r))  # unique QR: positive diag(R)
    return jnp.asarray(q, dtype=dtype)


def _leading_len(tree) -> int:
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves:
        raise ValueError("inputs has no array leaves")
    lens = {int(np.shape(x)[0]) for x in leaves}
    if len(lens) != 1:
        raise ValueError(f"inputs leaves disagree on the time length: {sorted(lens)}")
    return lens.pop()


def _check_k(d: int, k: int | None) -> int:
    k = d if k is None else int(k)
    if not 1 <= k <= d:
        raise ValueError(f"k must be in [1, D={d}], got {k}")
    return k


def _qr_step(q: jax.Array, z: jax.Array):
    """One re-orthonormalisation: ``z = J q`` -> (new frame, log|diag R|)."""
    q_new, r = jnp.linalg.qr(z)
    d = jnp.abs(jnp.diagonal(r))
    tiny = jnp.finfo(d.dtype).tiny
    return q_new, jnp.log(jnp.maximum(d, tiny))


def _finish(logs: jax.Array, dt: float | None, burn_in: int) -> LyapunovResult:
    per_step = logs if dt is None else logs / dt
    if not 0 <= burn_in < per_step.shape[0]:
        raise ValueError(f"burn_in must be in [0, T={per_step.shape[0]}), got {burn_in}")
    return LyapunovResult(per_step, jnp.mean(per_step[burn_in:], axis=0))


def _flat_step(step_fn: StepFn, unravel):
    def f(h_flat, u):
        out = step_fn(unravel(h_flat), u)
        out_flat, _ = ravel_pytree(out)
        if out_flat.shape != h_flat.shape:
            raise ValueError(
                f"step_fn must map the state to a state of the same size: "
                f"{h_flat.shape} -> {out_flat.shape}")
        return out_flat.astype(h_flat.dtype)

    return f


def lyapunov_spectrum(
    step_fn: StepFn,
    h0: Any,
    inputs: Any = None,
    T: int | None = None,
    k: int | None = None,
    *,
    dt: float | None = None,
    burn_in: int = 0,
    q0: jax.Array | None = None,
) -> LyapunovResult:
    """Lyapunov exponents along the orbit of ``step_fn`` started at ``h0``.

    The trajectory is generated here: ``h_{t+1} = step_fn(h_t, inputs[t])`` and the Jacobian
    of step t is taken at ``(h_t, inputs[t])``.

    Args:
      step_fn: ``step_fn(h, u) -> h_next``, ``h`` a ``[D]`` array or any pytree (flattened
        with ``ravel_pytree``); ``u`` is one time slice of ``inputs`` or ``None``.
      h0: initial state (``[D]`` or pytree); its dtype sets the computation dtype.
      inputs: pytree of ``[T, ...]`` arrays (driven map), or ``None`` (autonomous map).
      T: number of steps; required when ``inputs`` is ``None``, else inferred (and checked).
      k: number of exponents, ``1 <= k <= D``; default ``D`` (full spectrum).
      dt: if given, exponents are per unit time (divided by ``dt``), else per step.
      burn_in: number of initial steps excluded from ``cumulative`` (not from
        ``per_step``).
      q0: optional initial orthonormal frame ``[D, k]``; default ``default_frame(D, k)``.

    Returns:
      ``LyapunovResult(per_step [T, k], cumulative [k])`` (natural log).
    """
    h_flat, unravel = ravel_pytree(h0)
    if not jnp.issubdtype(h_flat.dtype, jnp.floating):
        h_flat = h_flat.astype(jnp.float32)
    d = h_flat.shape[0]
    k = _check_k(d, k)
    if inputs is None:
        if T is None:
            raise ValueError("T is required when inputs is None")
    else:
        t_in = _leading_len(inputs)
        if T is not None and int(T) != t_in:
            raise ValueError(f"T={T} but inputs have {t_in} steps")
        T = t_in
    q = default_frame(d, k, h_flat.dtype) if q0 is None else jnp.asarray(q0, h_flat.dtype)
    f = _flat_step(step_fn, unravel)

    def body(carry, u):
        h, q = carry
        h_next, f_lin = jax.linearize(lambda x: f(x, u), h)
        z = jax.vmap(f_lin, in_axes=1, out_axes=1)(q)  # J_t @ Q, [D, k]
        q, logs = _qr_step(q, z)
        return (h_next, q), logs

    _, logs = jax.lax.scan(body, (h_flat, q), inputs, length=int(T))
    return _finish(logs, dt, burn_in)


def lyapunov_along(
    step_fn: StepFn,
    states: Any,
    inputs: Any = None,
    k: int | None = None,
    *,
    dt: float | None = None,
    burn_in: int = 0,
    q0: jax.Array | None = None,
) -> LyapunovResult:
    """Lyapunov exponents along a *given* trajectory (e.g. hidden states recorded online).

    The Jacobian of step t is ``d step_fn(h, inputs[t]) / dh`` at ``h = states[t]``; the
    trajectory itself is not recomputed, so the caller chooses the map (driven by observed
    inputs, or closed loop with ``inputs=None``; see the module docstring).

    Args:
      step_fn: ``step_fn(h, u) -> h_next`` as in ``lyapunov_spectrum``.
      states: ``[T, D]`` array, or a pytree whose leaves have a leading ``T`` axis; the state
        entering each step.
      inputs: pytree of ``[T, ...]`` (the input consumed at each step) or ``None``.
      k, dt, burn_in, q0: as in ``lyapunov_spectrum``.

    Returns:
      ``LyapunovResult(per_step [T, k], cumulative [k])``.
    """
    t_len = _leading_len(states)
    if inputs is not None and _leading_len(inputs) != t_len:
        raise ValueError(f"states have {t_len} steps but inputs have {_leading_len(inputs)}")
    first = jax.tree_util.tree_map(lambda a: a[0], states)
    h_flat0, unravel = ravel_pytree(first)
    dtype = h_flat0.dtype if jnp.issubdtype(h_flat0.dtype, jnp.floating) else jnp.float32
    flat_states = jax.vmap(lambda s: ravel_pytree(s)[0].astype(dtype))(states)  # [T, D]
    d = flat_states.shape[1]
    k = _check_k(d, k)
    q = default_frame(d, k, dtype) if q0 is None else jnp.asarray(q0, dtype)
    f = _flat_step(step_fn, unravel)

    def body(q, xs):
        h, u = xs
        _, f_lin = jax.linearize(lambda x: f(x, u), h)
        z = jax.vmap(f_lin, in_axes=1, out_axes=1)(q)
        return _qr_step(q, z)

    _, logs = jax.lax.scan(body, q, (flat_states, inputs))
    return _finish(logs, dt, burn_in)
