"""Fixed-trip while loops: a function transformation for launch-bound GPU physics.

MJX's constraint solver is a `lax.while_loop` that stops when the solve converges. On a GPU, each
trip of a while loop whose trip count is data dependent copies its predicate to the host and
waits for it before launching the next trip, and a CUDA graph (XLA command buffer) cannot hold
the loop without conditional nodes. At batch 1, where a physics substep is a few hundred tiny
kernels, those host round trips and launches are the step's wall time.

`fixed_trip_loops(fn, trips)` returns `fn` with every `lax.while_loop` it traces replaced by a
`fori_loop` of exactly `trips` trips whose carry stops changing once the loop's predicate is
false:

    x_{k+1} = where(cond(x_k), body(x_k), x_k),   k = 0 .. trips - 1

This equals the while loop whenever the loop finishes within `trips` trips (MJX's solver stops
after `opt.iterations` trips by construction), and it costs the trips the while loop would have
skipped: the body runs `trips` times and the extra results are discarded. Under `vmap` MJX's
while loop already runs every world until the slowest one converges, so at large batch the
extra work is small.

The rewrite happens while tracing (a jaxpr interpreter in the style of JAX's "custom
interpreters" guide), so the compiled program has no while loop with a data-dependent trip
count and MJX's source is untouched.
"""
from __future__ import annotations

import contextlib
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
from jax.extend import core as jex_core

_WHILE = jex_core.primitives.while_p


def fixed_trip_loops(fn: Callable, trips: int) -> Callable:
    """`fn` with each `lax.while_loop` run as exactly `trips` guarded trips (see module doc).

    Args:
      fn: a function of arrays/pytrees (positional arguments only), traceable by JAX.
      trips: trips per loop, >= 1; must cover the longest loop `fn` can run, or the results
        are those of the loop stopped after `trips` trips.
    """
    if not isinstance(trips, int) or isinstance(trips, bool) or trips < 1:
        raise ValueError(f"trips must be an int >= 1, got {trips!r}")

    def wrapped(*args):
        closed, out_shape = jax.make_jaxpr(fn, return_shape=True)(*args)
        flat = jax.tree_util.tree_leaves(args)
        out = _eval(closed.jaxpr, closed.consts, flat, trips)
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(out_shape), out)

    return wrapped


def count_while_loops(fn: Callable, *args) -> int:
    """Number of `lax.while_loop`s in `fn`'s jaxpr at these arguments (nested ones included);
    fori_loops and scans with static bounds are not while loops at this level."""
    closed = jax.make_jaxpr(fn)(*args)
    return _count(closed.jaxpr)


def _count(jaxpr) -> int:
    n = 0
    for eqn in jaxpr.eqns:
        n += eqn.primitive is _WHILE
        for sub in _subjaxprs(eqn):
            n += _count(sub)
    return n


def _subjaxprs(eqn) -> list:
    subs = []
    for v in eqn.params.values():
        for x in (v if isinstance(v, (tuple, list)) else (v,)):
            if isinstance(x, jex_core.ClosedJaxpr):
                subs.append(x.jaxpr)
            elif isinstance(x, jex_core.Jaxpr):
                subs.append(x)
    return subs


def _eval(jaxpr, consts: Sequence, args: Sequence, trips: int) -> list:
    env = {}

    def read(v):
        return v.val if isinstance(v, jex_core.Literal) else env[v]

    for v, x in zip(jaxpr.constvars, consts):
        env[v] = x
    for v, x in zip(jaxpr.invars, args):
        env[v] = x
    for eqn in jaxpr.eqns:
        invals = [read(v) for v in eqn.invars]
        if eqn.primitive is _WHILE:
            outvals = _fixed_while(eqn.params, invals, trips)
        else:
            if any(_count(sub) for sub in _subjaxprs(eqn)):
                raise NotImplementedError(
                    f"a while loop inside a {eqn.primitive.name!r} is not rewritten; only while "
                    "loops at the top level of the function's jaxpr or of another while loop are")
            bound = eqn.primitive.get_bind_params(eqn.params)
            # (subfuns, params) in older JAX, params alone since 0.10
            subfuns, params = bound if isinstance(bound, tuple) else ((), bound)
            ctx = getattr(eqn, "ctx", None)  # per-equation context (e.g. named scopes)
            with ctx.manager if ctx is not None else contextlib.nullcontext():
                outvals = eqn.primitive.bind(*subfuns, *invals, **params)
            if not eqn.primitive.multiple_results:
                outvals = [outvals]
        for v, x in zip(eqn.outvars, outvals):
            if not isinstance(v, jex_core.DropVar):
                env[v] = x
    return [read(v) for v in jaxpr.outvars]


def _fixed_while(params: dict, invals: list, trips: int) -> list:
    nc, nb = params["cond_nconsts"], params["body_nconsts"]
    cond_consts, body_consts, init = invals[:nc], invals[nc:nc + nb], invals[nc + nb:]
    cond, body = params["cond_jaxpr"], params["body_jaxpr"]

    def trip(_, carry):
        go = _eval(cond.jaxpr, cond.consts, [*cond_consts, *carry], trips)[0]
        new = _eval(body.jaxpr, body.consts, [*body_consts, *carry], trips)
        return [jnp.where(go, n, c) for n, c in zip(new, carry)]

    return jax.lax.fori_loop(0, trips, trip, list(init))
