"""Pack a pytree into one flat buffer per dtype, and back.

Why: a jitted function called from Python pays per argument and per output leaf (buffer
checks, allocation, Python objects). The door world's `State` has 96 leaves (mjx.Data is most
of them), so a control step called one at a time from Python spends a large part of its time
on them; the same step inside `lax.scan` does not pay it. Packing the state into ~5 buffers at
the jit boundary (unpack on entry, pack on exit: free inside the program) keeps Python-driven
loops (notebooks, a robot-style control loop over the simulator) closer to the in-scan cost.
See BENCHMARKS.md (control-step latency, packed state).

    spec = pack_spec(tree)               # once, from an example (shapes and dtypes are fixed)
    bufs = pack(tree, spec)              # tuple of 1-D arrays, one per dtype
    tree = unpack(bufs, spec)            # the same pytree, bitwise
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class PackSpec:
    """Layout of a packed pytree.

    treedef: the pytree structure.
    shapes:  per leaf, its shape.
    dtypes:  per buffer, its dtype name (sorted, so the layout does not depend on leaf order).
    slots:   per leaf, (buffer index, offset, size) into that buffer.
    """

    treedef: Any
    shapes: tuple[tuple[int, ...], ...]
    dtypes: tuple[str, ...]
    slots: tuple[tuple[int, int, int], ...]

    @property
    def buffer_sizes(self) -> tuple[int, ...]:
        sizes = [0] * len(self.dtypes)
        for b, off, n in self.slots:
            sizes[b] = max(sizes[b], off + n)
        return tuple(sizes)


def pack_spec(tree: Any) -> PackSpec:
    """The layout for `tree` (arrays or anything with .shape and .dtype, e.g. ShapeDtypeStruct)."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    for leaf in leaves:
        if not hasattr(leaf, "dtype"):
            raise ValueError(f"pack_spec: every leaf must be an array, got {type(leaf).__name__}")
        if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            raise ValueError("pack_spec: typed PRNG key leaves cannot be packed; store "
                             "jax.random.key_data(key) (uint32) instead")
    dtypes = tuple(sorted({np.dtype(leaf.dtype).name for leaf in leaves}))
    fill = [0] * len(dtypes)
    slots = []
    for leaf in leaves:
        b = dtypes.index(np.dtype(leaf.dtype).name)
        n = math.prod(leaf.shape)
        slots.append((b, fill[b], n))
        fill[b] += n
    return PackSpec(treedef, tuple(tuple(leaf.shape) for leaf in leaves), dtypes, tuple(slots))


def pack(tree: Any, spec: PackSpec) -> tuple[jax.Array, ...]:
    """`tree` -> one 1-D buffer per dtype of `spec` (buffer b has spec.buffer_sizes[b] entries)."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    if treedef != spec.treedef:
        raise ValueError(f"pack: tree structure differs from the spec's:\n{treedef}\nvs\n"
                         f"{spec.treedef}")
    parts: list[list[jax.Array]] = [[] for _ in spec.dtypes]
    for leaf, shape, (b, _, _) in zip(leaves, spec.shapes, spec.slots, strict=True):
        if tuple(leaf.shape) != shape or np.dtype(leaf.dtype).name != spec.dtypes[b]:
            raise ValueError(f"pack: leaf {leaf.shape} {leaf.dtype} does not match the spec's "
                             f"{shape} {spec.dtypes[b]}")
        parts[b].append(jnp.ravel(leaf))
    return tuple(jnp.concatenate(p) if len(p) > 1 else p[0] for p in parts)


def unpack(buffers: tuple[jax.Array, ...], spec: PackSpec) -> Any:
    """The pytree that `pack` packed into `buffers`."""
    if len(buffers) != len(spec.dtypes):
        raise ValueError(f"unpack: {len(buffers)} buffers for a spec of {len(spec.dtypes)}")
    leaves = [jax.lax.slice_in_dim(buffers[b], off, off + n).reshape(shape)
              for shape, (b, off, n) in zip(spec.shapes, spec.slots, strict=True)]
    return jax.tree_util.tree_unflatten(spec.treedef, leaves)
