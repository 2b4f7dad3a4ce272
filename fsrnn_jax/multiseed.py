"""Several seeds of one model trained as ONE vmapped program.

Training ``S`` seeds one after the other costs ``S`` times the Python/dispatch overhead and
leaves the batch dimension of the hardware idle (15 demonstrations are a tiny batch). Here the
seeds are a leading axis of the parameters, optimiser states and keys, and
``fsrnn_jax.train.train_epoch`` (the very same loss, optimiser and minibatching as the
single-seed trainer, not a copy) is ``jax.vmap``-ed over that axis and ``lax.scan``-ned over a
chunk of epochs, all inside one ``jax.jit``::

    params [S, ...], opt_state [S, ...]  --scan over K epochs( vmap over S( train_epoch ) )-->
    params [S, ...], opt_state [S, ...], metrics {name: [K, S]}

Randomness is exactly the single-seed trainer's: seed ``s`` initialises with
``split(PRNGKey(s))[0]`` and epoch ``e`` uses ``fold_in(split(PRNGKey(s))[1], e)``
(``fsrnn_jax.train.epoch_key``), so seed ``s`` of a multi-seed run equals
``fsrnn_jax.train.train`` with ``TrainConfig(seed=s)`` up to float reassociation under vmap
(tested in tests/test_reproduce.py).
"""
from __future__ import annotations

import dataclasses
import math
import time
from functools import partial
from typing import Callable, Sequence

import jax
import jax.numpy as jnp

from fsrnn_jax import models as M
from fsrnn_jax import train as T


def stack(trees: Sequence):
    """List of identically-structured pytrees -> one pytree with a leading ``[S]`` axis."""
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *trees)


def unstack(tree, i: int):
    """Seed ``i`` of a stacked pytree."""
    return jax.tree_util.tree_map(lambda a: a[i], tree)


def init_states(cfg: M.ModelConfig, tcfg: T.TrainConfig, seeds: Sequence[int]):
    """Stacked ``(params, opt_state)`` for ``seeds`` (each as ``train.init_train_state``)."""
    states = [T.init_train_state(cfg, dataclasses.replace(tcfg, seed=int(s))) for s in seeds]
    return stack([s.params for s in states]), stack([s.opt_state for s in states])


def train_keys(seeds: Sequence[int]):
    """Per-seed base training keys ``[S, 2]`` (``train._keys(seed)[1]``)."""
    return jnp.stack([T._keys(int(s))[1] for s in seeds])


@partial(jax.jit, static_argnames=("cfg", "tcfg", "num_epochs"))
def train_chunk(params, opt_state, x, base_keys, first_epoch, cfg: M.ModelConfig,
                tcfg: T.TrainConfig, num_epochs: int):
    """``num_epochs`` epochs of every seed, starting at 0-based epoch ``first_epoch``.

    Args:
      params, opt_state: stacked over seeds (leading ``[S]``).
      x: normalised sequences ``[N, T, D]``, shared by all seeds.
      base_keys: ``[S, 2]`` from ``train_keys``.
      first_epoch: int32 [] (traced: one compile serves every chunk of the same length).
    Returns:
      ``(params, opt_state, metrics)`` with metrics ``{name: [num_epochs, S]}``.
    """
    def one_seed(p, o, k, e):
        return T.train_epoch(p, o, x, jax.random.fold_in(k, e), cfg, tcfg)

    def body(c, e):
        p, o = c
        p, o, m = jax.vmap(one_seed, in_axes=(0, 0, 0, None))(p, o, base_keys, e)
        return (p, o), m

    epochs = first_epoch + jnp.arange(num_epochs)
    (params, opt_state), ms = jax.lax.scan(body, (params, opt_state), epochs)
    return params, opt_state, ms


def train_seeds(x, cfg: M.ModelConfig, tcfg: T.TrainConfig, seeds: Sequence[int],
                ckpt_every: int, on_checkpoint: Callable[[int, dict], None] | None = None,
                progress: Callable[[int], None] | None = None):
    """Train ``seeds`` of one model for ``tcfg.epochs`` epochs as one vmapped program.

    ``on_checkpoint(epoch, params)`` is called with the stacked params at epoch 0 and after
    every ``ckpt_every`` epochs and the last epoch. ``progress(n_epochs_done)`` after each
    chunk. A non-finite metric raises ``FloatingPointError`` naming the seed and epoch.
    Returns ``(params, history)``; history: list of ``{'epoch', name: [S] floats, 'time'}``
    per epoch (time: the chunk's wall time divided evenly over its epochs).
    """
    x = jnp.asarray(x, jnp.float32)
    if ckpt_every < 1:
        raise ValueError("ckpt_every must be >= 1")
    params, opt_state = init_states(cfg, tcfg, seeds)
    keys = train_keys(seeds)
    if on_checkpoint is not None:
        on_checkpoint(0, params)
    history, done = [], 0
    while done < tcfg.epochs:
        k = min(ckpt_every - done % ckpt_every, tcfg.epochs - done)
        t0 = time.perf_counter()
        params, opt_state, ms = train_chunk(params, opt_state, x, keys, jnp.int32(done),
                                            cfg, tcfg, k)
        ms = jax.device_get(ms)
        dt = (time.perf_counter() - t0) / k
        for i in range(k):
            rec = {name: [float(v) for v in vals[i]] for name, vals in ms.items()}
            bad = [(n, j) for n, vs in rec.items() for j, v in enumerate(vs)
                   if not math.isfinite(v)]
            if bad:
                raise FloatingPointError(
                    f"{cfg.model}: non-finite {bad[0][0]} for seed {seeds[bad[0][1]]} at epoch "
                    f"{done + i + 1}")
            history.append({"epoch": done + i + 1, **rec, "time": dt})
        done += k
        if progress is not None:
            progress(done)
        if on_checkpoint is not None and (done % ckpt_every == 0 or done == tcfg.epochs):
            on_checkpoint(done, params)
    return params, history
