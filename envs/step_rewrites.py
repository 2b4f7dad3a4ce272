"""Trace-time rewrites of MJX's physics step for the small, launch-bound GPU case.

At batch 1 a physics substep of the door scene is ~180 tiny GPU kernels (see
experiments/profile_step.py), so its wall time is the number of kernels and host round trips,
not FLOPs. Two constructs of MJX's step cost more there than their arithmetic:

* the constraint solver's convergence loop, a `lax.while_loop` whose trip count depends on the
  data: each trip copies its predicate to the host and waits before launching the next;
* the dense 8x8 factorisations (`cho_factor` / `cho_solve` of the mass matrix and of the Newton
  Hessian, ~4 per substep), each a cuSOLVER/cuBLAS call of three kernels that XLA cannot fuse.

`rewrite(fn, while_trips=..., unroll_linalg=...)` returns `fn` with these replaced while it is
traced (a jaxpr interpreter in the style of JAX's "custom interpreters" guide; MJX's source is
untouched, and everything else is re-bound as it was):

* `while_trips=K`: every while loop becomes exactly K guarded trips,
  `x <- where(cond(x), body(x), x)`, which equals the loop whenever it finishes within K trips
  (MJX's solver stops after `opt.iterations` by construction) and costs the trips the loop
  would have skipped. Under `vmap` MJX's loop already runs every world until the slowest one
  converges, so at large batch the extra work is small.
* `unroll_linalg=N`: Cholesky factorisations and triangular solves of matrices up to N x N are
  written out row by row in elementwise ops that XLA fuses with their neighbours. Same maths,
  different rounding (float32 differences of ~1e-7 relative per solve).

Nested `jit`s are inlined so that the targets inside them are reached.
"""
from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
from jax.extend import core as jex_core

# Primitives are matched by name, which has been stable across JAX versions (the *_p objects
# have moved between modules).
_WHILE, _CHOLESKY, _TRSM = "while", "cholesky", "triangular_solve"
_CALLS = ("jit", "pjit", "closed_call")  # call primitives whose body is inlined


def rewrite(fn: Callable, *, while_trips: int | None = None, unroll_linalg: int = 0
            ) -> Callable:
    """`fn` with its while loops and/or small dense factorisations rewritten (module doc).

    Args:
      fn: a function of arrays/pytrees (positional arguments only), traceable by JAX.
      while_trips: None keeps while loops; K >= 1 runs each as K guarded trips, which must
        cover the longest loop `fn` can run, or the results are those of the loop stopped
        after K trips.
      unroll_linalg: 0 keeps library calls; N >= 1 writes out Cholesky factorisations and
        triangular solves of matrices up to N x N.
    """
    if while_trips is not None and (not isinstance(while_trips, int)
                                    or isinstance(while_trips, bool) or while_trips < 1):
        raise ValueError(f"while_trips must be None or an int >= 1, got {while_trips!r}")
    if not isinstance(unroll_linalg, int) or isinstance(unroll_linalg, bool) or unroll_linalg < 0:
        raise ValueError(f"unroll_linalg must be an int >= 0, got {unroll_linalg!r}")
    rw = _Rewriter(while_trips, unroll_linalg)

    def wrapped(*args):
        closed, out_shape = jax.make_jaxpr(fn, return_shape=True)(*args)
        out = rw.eval(closed.jaxpr, closed.consts, jax.tree_util.tree_leaves(args))
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(out_shape), out)

    return wrapped


def fixed_trip_loops(fn: Callable, trips: int) -> Callable:
    """`fn` with each `lax.while_loop` run as exactly `trips` guarded trips."""
    return rewrite(fn, while_trips=trips)


def count_primitives(fn: Callable, *args) -> dict[str, int]:
    """How many while loops, Cholesky factorisations and triangular solves `fn`'s jaxpr holds at
    these arguments, nested ones included (scans and fori_loops are not while loops)."""
    closed = jax.make_jaxpr(fn)(*args)
    counts = {"while": 0, "cholesky": 0, "triangular_solve": 0}
    _count(closed.jaxpr, counts)
    return counts


def count_while_loops(fn: Callable, *args) -> int:
    return count_primitives(fn, *args)["while"]


def _count(jaxpr, counts: dict) -> None:
    for eqn in jaxpr.eqns:
        if eqn.primitive.name in counts:
            counts[eqn.primitive.name] += 1
        for sub in _subjaxprs(eqn):
            _count(sub, counts)


def _subjaxprs(eqn) -> list:
    subs = []
    for v in eqn.params.values():
        for x in (v if isinstance(v, (tuple, list)) else (v,)):
            if isinstance(x, jex_core.ClosedJaxpr):
                subs.append(x.jaxpr)
            elif isinstance(x, jex_core.Jaxpr):
                subs.append(x)
    return subs


class _Rewriter:
    def __init__(self, while_trips: int | None, unroll_linalg: int):
        self.while_trips = while_trips
        self.unroll_linalg = unroll_linalg

    def eval(self, jaxpr, consts: Sequence, args: Sequence) -> list:
        env = {}

        def read(v):
            return v.val if isinstance(v, jex_core.Literal) else env[v]

        for v, x in zip(jaxpr.constvars, consts, strict=True):
            env[v] = x
        for v, x in zip(jaxpr.invars, args, strict=True):
            env[v] = x
        for eqn in jaxpr.eqns:
            outvals = self.eqn(eqn, [read(v) for v in eqn.invars])
            for v, x in zip(eqn.outvars, outvals, strict=True):
                if not isinstance(v, jex_core.DropVar):
                    env[v] = x
        return [read(v) for v in jaxpr.outvars]

    def eqn(self, eqn, invals: list) -> list:
        prim = eqn.primitive
        if prim.name == _WHILE:
            return self.while_loop(eqn.params, invals)
        if prim.name in _CALLS and isinstance(eqn.params.get("jaxpr"), jex_core.ClosedJaxpr):
            inner = eqn.params["jaxpr"]
            return self.eval(inner.jaxpr, inner.consts, invals)
        n = self.unroll_linalg
        if prim.name == _CHOLESKY and 0 < invals[0].shape[-1] <= n:
            return [_cholesky_lower(invals[0])]
        if (prim.name == _TRSM and 0 < invals[0].shape[-1] <= n
                and _trsm_supported(eqn.params, invals)):
            return [_triangular_solve_left(*invals, **eqn.params)]
        if self.while_trips is not None and any(_count_whiles(s) for s in _subjaxprs(eqn)):
            raise NotImplementedError(
                f"a while loop inside a {prim.name!r} is not rewritten; only while loops at the "
                "top level of the function, of a nested jit or of another while loop are")
        bound = prim.get_bind_params(eqn.params)
        # (subfuns, params) in older JAX, params alone since 0.10
        subfuns, params = bound if isinstance(bound, tuple) else ((), bound)
        ctx = getattr(eqn, "ctx", None)  # per-equation context (e.g. named scopes)
        with ctx.manager if ctx is not None else contextlib.nullcontext():
            out = prim.bind(*subfuns, *invals, **params)
        return out if prim.multiple_results else [out]

    def while_loop(self, params: dict, invals: list) -> list:
        nc, nb = params["cond_nconsts"], params["body_nconsts"]
        cond_consts, body_consts, init = invals[:nc], invals[nc:nc + nb], invals[nc + nb:]
        cond_j, body_j = params["cond_jaxpr"], params["body_jaxpr"]

        def cond(c):
            return self.eval(cond_j.jaxpr, cond_j.consts, [*cond_consts, *c])[0]

        def body(c):
            return self.eval(body_j.jaxpr, body_j.consts, [*body_consts, *c])

        if self.while_trips is None:
            return jax.lax.while_loop(cond, body, list(init))

        def trip(_, carry):
            go, new = cond(carry), body(carry)
            return [jnp.where(go, n, c) for n, c in zip(new, carry, strict=True)]

        return jax.lax.fori_loop(0, self.while_trips, trip, list(init))


def _count_whiles(jaxpr) -> int:
    counts = {"while": 0}
    _count(jaxpr, counts)
    return counts["while"]


def _cholesky_lower(a: jax.Array) -> jax.Array:
    """Lower Cholesky factor of a [..., n, n] (lax.linalg.cholesky without symmetrising),
    column by column; NaN where a is not positive definite, as the library call gives."""
    n = a.shape[-1]
    rows = jnp.arange(n)
    cols = []  # cols[k]: column k of L, [..., n], zero above the diagonal
    for j in range(n):
        s = a[..., :, j]
        for k in range(j):
            s = s - cols[k] * cols[k][..., j:j + 1]
        d = jnp.sqrt(s[..., j:j + 1])
        cols.append(jnp.where(rows > j, s / d, jnp.where(rows == j, d, 0.0)))
    return jnp.stack(cols, axis=-1).astype(a.dtype)


def _trsm_supported(params: dict, invals: list) -> bool:
    return (params["left_side"] and not jnp.iscomplexobj(invals[0])
            and invals[0].ndim == invals[1].ndim)


def _triangular_solve_left(a, b, *, left_side, lower, transpose_a, conjugate_a, unit_diagonal):
    """x with op(a) x = b: a [..., n, n] triangular, b [..., n, m]; op(a) = a or a^T
    (real a, so conjugation is a no-op); by substitution, row by row."""
    del left_side, conjugate_a
    n = a.shape[-1]
    op = jnp.swapaxes(a, -1, -2) if transpose_a else a
    forward = lower != transpose_a  # op(a) is lower triangular
    order = range(n) if forward else range(n - 1, -1, -1)
    x = [None] * n
    done = []
    for i in order:
        acc = b[..., i, :]
        for k in done:
            acc = acc - op[..., i, k:k + 1] * x[k]
        x[i] = acc if unit_diagonal else acc / op[..., i, i:i + 1]
        done.append(i)
    return jnp.stack(x, axis=-2).astype(b.dtype)
