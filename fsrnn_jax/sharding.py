"""Data parallelism over every visible device: shard a batch axis with ``jax.sharding``.

One recipe for evaluation (the episode batch of the fused closed loop) and training (the
sequence batch of an epoch's minibatch):

* a 1-D ``Mesh`` named ``('batch',)`` over ``jax.devices()`` (or a given list);
* batch arrays get ``NamedSharding(mesh, P('batch'))`` (leading axis split over devices),
  parameters and everything else ``NamedSharding(mesh, P())`` (replicated);
* the batch is padded to a multiple of the device count and the padding is dropped from the
  results (evaluation) or weighted out of the loss (training, see ``fsrnn_jax.train``).

Episodes of the fused loop are independent (each depends only on its own key), so a sharded
evaluation equals the one-device run exactly; XLA's SPMD partitioner inserts no communication
but the final gather. Training needs one all-reduce of the gradients per step, which the
partitioner derives from the replicated parameters.

With one device everything here is a no-op (no padding, no mesh), so single-GPU and CPU runs
compile the very same programs as before.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

AXIS = "batch"


def batch_mesh(devices: Sequence[jax.Device] | int | None = None) -> Mesh | None:
    """A 1-D mesh over ``devices`` (None: all of ``jax.devices()``; an int: the first n).

    Returns None for a single device (callers then skip sharding entirely).
    """
    if devices is None:
        devices = jax.devices()
    elif isinstance(devices, int):
        if not 1 <= devices <= jax.device_count():
            raise ValueError(f"asked for {devices} devices, {jax.device_count()} visible")
        devices = jax.devices()[:devices]
    devices = list(devices)
    if len(devices) <= 1:
        return None
    return Mesh(np.asarray(devices), (AXIS,))


def num_shards(mesh: Mesh | None) -> int:
    return 1 if mesh is None else int(mesh.devices.size)


def batch_sharding(mesh: Mesh, axis: int = 0) -> NamedSharding:
    """Axis ``axis`` (default the leading one) split over the mesh."""
    return NamedSharding(mesh, P(*(None,) * axis, AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def padded_size(n: int, shards: int) -> int:
    """Smallest multiple of ``shards`` that is >= n."""
    return -(-n // shards) * shards


def pad_batch(tree: Any, shards: int) -> tuple[Any, int]:
    """Pad every leaf's leading axis to a multiple of ``shards`` by repeating the last row
    (valid inputs: padded episodes simply run a duplicate). Returns (padded tree, n)."""
    leaves = jax.tree_util.tree_leaves(tree)
    n = int(leaves[0].shape[0])
    if any(int(x.shape[0]) != n for x in leaves):
        raise ValueError("all batch leaves must share the leading axis")
    pad = padded_size(n, shards) - n
    if pad == 0:
        return tree, n

    def f(x):
        x = jnp.asarray(x)
        return jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)], axis=0)

    return jax.tree_util.tree_map(f, tree), n


def unpad(tree: Any, n: int, axis: int = 0) -> Any:
    """Drop padding rows: every leaf's first ``n`` entries along ``axis``."""
    return jax.tree_util.tree_map(lambda x: jax.lax.slice_in_dim(x, 0, n, axis=axis), tree)


def shard_batch(tree: Any, mesh: Mesh | None) -> Any:
    """Place a (padded) batch pytree with its leading axis split over ``mesh``."""
    if mesh is None:
        return tree
    return jax.device_put(tree, batch_sharding(mesh))


def replicate(tree: Any, mesh: Mesh | None) -> Any:
    if mesh is None:
        return tree
    return jax.device_put(tree, replicated(mesh))


def constrain_batch(x: jax.Array, mesh: Mesh | None) -> jax.Array:
    """Inside jit: ask XLA to keep ``x``'s leading axis split over ``mesh``."""
    if mesh is None:
        return x
    return jax.lax.with_sharding_constraint(x, batch_sharding(mesh))
