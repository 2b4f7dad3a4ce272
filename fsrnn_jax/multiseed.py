"""Several training runs of one model (members) trained as ONE vmapped program.

Training ``S`` runs one after the other costs ``S`` times the Python/dispatch overhead and
leaves the batch dimension of the hardware idle (15 demonstrations are a tiny batch). Here the
members are a leading axis of the parameters, optimiser states and keys, and
``fsrnn_jax.train.train_epoch`` (the very same loss, optimiser and minibatching as the
single-run trainer, not a copy) is ``jax.vmap``-ed over that axis and ``lax.scan``-ned over a
chunk of epochs, all inside one ``jax.jit``::

    params [S, ...], opt_state [S, ...]  --scan over K epochs( vmap over S( train_epoch ) )-->
    params [S, ...], opt_state [S, ...], metrics {name: [K, S]}

A member is a (data, seed) pair: the data are either shared (``x [N, T, D]``) or one array per
member (``x [S, N, T, D]``, e.g. one demonstration set each), and seeds may repeat across
members with different data.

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
from collections.abc import Callable, Sequence
from functools import partial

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
    """Per-seed base training keys ``[S, 2]`` (``train.epoch_key(., e) = fold_in(k, e)``)."""
    return jnp.stack([T.train_key(int(s)) for s in seeds])


@partial(jax.jit, static_argnames=("cfg", "tcfg", "num_epochs"))
def train_chunk(params, opt_state, x, base_keys, first_epoch, cfg: M.ModelConfig,
                tcfg: T.TrainConfig, num_epochs: int, hidden_noise_std=None):
    """``num_epochs`` epochs of every seed, starting at 0-based epoch ``first_epoch``.

    Args:
      params, opt_state: stacked over seeds (leading ``[S]``).
      x: normalised sequences ``[N, T, D]`` shared by all members, or ``[S, N, T, D]``.
      base_keys: ``[S, 2]`` from ``train_keys``.
      first_epoch: int32 [] (traced: one compile serves every chunk of the same length).
      hidden_noise_std: noise_rnn's std, float32 [] (traced, as ``first_epoch``; None:
        ``cfg``'s, compiled in); ``train_seeds`` passes it so (``models.split_noise_std``).
    Returns:
      ``(params, opt_state, metrics)`` with metrics ``{name: [num_epochs, S]}``.
    """
    def one_seed(p, o, xx, k, e):
        return T.train_epoch(p, o, xx, jax.random.fold_in(k, e), cfg, tcfg,
                             hidden_noise_std=hidden_noise_std)

    x_axis = 0 if x.ndim == 4 else None

    def body(c, e):
        p, o = c
        p, o, m = jax.vmap(one_seed, in_axes=(0, 0, x_axis, 0, None))(p, o, x, base_keys, e)
        return (p, o), m

    epochs = first_epoch + jnp.arange(num_epochs)
    (params, opt_state), ms = jax.lax.scan(body, (params, opt_state), epochs)
    return params, opt_state, ms


def chunks(epochs: int, ckpt_every: int) -> list[tuple[int, int]]:
    """``(first epoch, epochs)`` of each program call of ``train_seeds``: one per checkpoint
    interval, the last one shorter when ``ckpt_every`` does not divide ``epochs``."""
    if ckpt_every < 1:
        raise ValueError("ckpt_every must be >= 1")
    return [(e, min(ckpt_every, epochs - e)) for e in range(0, epochs, ckpt_every)]


def lower_training(x, cfg: M.ModelConfig, tcfg: T.TrainConfig, seeds: Sequence[int],
                   ckpt_every: int) -> list[jax.stages.Lowered]:
    """The programs ``train_seeds(x, cfg, tcfg, seeds, ckpt_every)`` runs, lowered and not
    run: one per distinct chunk length. ``x``: the data or anything with its ``shape``
    (``jax.ShapeDtypeStruct``). Compiled (``fsrnn_jax.ahead``), they are the executables
    ``train_seeds`` then calls."""
    params, opt_state = jax.eval_shape(lambda: init_states(cfg, tcfg, seeds))
    keys = jax.eval_shape(lambda: train_keys(seeds))
    static_cfg, noise_std = M.split_noise_std(cfg)
    xs = jax.ShapeDtypeStruct(tuple(x.shape), jnp.float32)
    first = jax.ShapeDtypeStruct((), jnp.int32)
    return [train_chunk.lower(params, opt_state, xs, keys, first, static_cfg, tcfg, k, noise_std)
            for k in sorted({k for _, k in chunks(tcfg.epochs, ckpt_every)})]


def train_seeds(x, cfg: M.ModelConfig, tcfg: T.TrainConfig, seeds: Sequence[int],
                ckpt_every: int,
                on_checkpoint: Callable[[int, dict, tuple], None] | None = None,
                progress: Callable[[int], None] | None = None):
    """Train members (``seeds[i]`` on ``x`` or ``x[i]``) for ``tcfg.epochs`` epochs, vmapped.

    ``on_checkpoint(epoch, params, opt_state)`` is called with the stacked state at epoch 0
    and after every ``ckpt_every`` epochs and the last epoch. ``progress(n_epochs_done)``
    after each chunk. A non-finite metric raises ``FloatingPointError`` naming the member and
    epoch. Returns ``(params, opt_state, history)``; history: list of ``{'epoch', name: [S]
    floats, 'time'}`` per epoch (time: the chunk's wall time divided evenly over its epochs).
    """
    x = jnp.asarray(x, jnp.float32)
    schedule = chunks(tcfg.epochs, ckpt_every)
    if x.ndim == 4 and x.shape[0] != len(seeds):
        raise ValueError(f"x has data for {x.shape[0]} members but {len(seeds)} seeds were given")
    if x.ndim not in (3, 4):
        raise ValueError(f"x must be [N, T, D] or [S, N, T, D], got {tuple(x.shape)}")
    params, opt_state = init_states(cfg, tcfg, seeds)
    keys = train_keys(seeds)
    static_cfg, noise_std = M.split_noise_std(cfg)
    if on_checkpoint is not None:
        on_checkpoint(0, params, opt_state)
    history = []
    for done, k in schedule:
        t0 = time.perf_counter()
        params, opt_state, ms = train_chunk(params, opt_state, x, keys, jnp.int32(done),
                                            static_cfg, tcfg, k, noise_std)
        ms = jax.device_get(ms)
        dt = (time.perf_counter() - t0) / k
        for i in range(k):
            rec = {name: [float(v) for v in vals[i]] for name, vals in ms.items()}
            bad = [(n, j) for n, vs in rec.items() for j, v in enumerate(vs)
                   if not math.isfinite(v)]
            if bad:
                raise FloatingPointError(
                    f"{cfg.model}: non-finite {bad[0][0]} for member {bad[0][1]} (seed "
                    f"{seeds[bad[0][1]]}) at epoch {done + i + 1}")
            history.append({"epoch": done + i + 1, **rec, "time": dt})
        if progress is not None:
            progress(done + k)
        if on_checkpoint is not None:  # every chunk ends at a checkpoint epoch
            on_checkpoint(done + k, params, opt_state)
    return params, opt_state, history
