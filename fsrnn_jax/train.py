"""Training the RNNs: sequence loss, one jitted epoch, the epoch loop, ``fit``/``predict``.

Data are normalised sequences ``x [N, T, D]`` (joints in [-0.9, 0.9], image features in
[-1, 1]). Input at ``t`` is ``x_t``, target is ``x_{t+1}``; full-sequence BPTT through
``lax.scan`` over time, sequences batched by broadcasting. Loss: MSE for ``rnn``/``noise_rnn``,
the Gaussian NLL, beta-weighted (``losses``), for ``srnn``/``fsrnn`` (mean over batch, time and
dims).

Input at step t (eipl's scheme): ``x~_t = r * (x_t + eps) + (1 - r) * mean_t`` where
``eps ~ N(0, input_noise_std^2)``, ``mean_t`` is the model's own previous prediction (not
detached, as in eipl) and ``r = teacher_forcing``; at t = 0, ``x~_0 = x_0 + eps``.
Defaults: r = 0.9 (mostly teacher forcing; the 10% own-prediction share trains robustness to
closed-loop drift), input noise std 0.02 (eipl's joint ``stdev``), Adam lr 1e-3, global-norm
gradient clip 1.0 (the NLL's 1/v can spike early), all sequences in one batch, ``nll_beta``
0.5 (the stochastic models' beta-NLL, ``losses``: with the plain NLL the srnn met the
likelihood with a wide gripper variance and predicted the gripper ~2x worse than the rnn).

The foresight's running noise map (stochastic models, ``params['fmap']``) is updated after
every optimiser step from the batch's predicted variances (``foresight.batch_bounds`` of
``foresight.variance_statistic(var)`` over every sequence and every step past the first
``ForesightConfig.map_skip``, then
``foresight.update_map``); nothing in the loss depends on it, so its gradient is zero and
Adam leaves it where the update puts it.

Randomness: params from ``split(PRNGKey(seed))[0]``; epoch ``e`` (0-based) uses
``fold_in(split(PRNGKey(seed))[1], e)``. So a run resumed from the checkpoint after epoch k
replays exactly the keys the uninterrupted run would have used.
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import partial

import jax
import jax.numpy as jnp
import optax
from tqdm import tqdm

from fsrnn_jax import foresight, losses
from fsrnn_jax import models as M
from fsrnn_jax import sharding as sharding_lib


@dataclass(frozen=True)
class TrainConfig:
    """epochs: total epochs of the run (resume continues up to it). batch_size: sequences per
    step; 0 = all in one batch (one step an epoch); otherwise sequences are shuffled each epoch
    and the remainder N % batch_size is dropped for that epoch. grad_clip: 0 disables."""

    epochs: int = 1000
    lr: float = 1e-3
    batch_size: int = 0
    teacher_forcing: float = 0.9
    input_noise_std: float = 0.02
    grad_clip: float = 1.0
    seed: int = 0
    # beta 0.5: chosen by one-step fit on held-out demos (results/fit/FIT.md: the smallest beta
    # whose srnn predicts every output group at least as well as the rnn); configs saved
    # before the field existed trained with the plain NLL
    nll_beta: float = field(default=0.5, metadata={"absent": 0.0})

    def __post_init__(self):
        if not (0.0 <= self.teacher_forcing <= 1.0):
            raise ValueError(f"teacher_forcing must be in [0, 1], got {self.teacher_forcing}")
        if self.epochs < 0 or self.batch_size < 0 or self.lr <= 0:
            raise ValueError("need epochs >= 0, batch_size >= 0, lr > 0")
        if not (0.0 <= self.nll_beta <= 1.0):
            raise ValueError(f"nll_beta must be in [0, 1], got {self.nll_beta}")


@dataclass(frozen=True)
class TrainState:
    """``epoch`` = number of completed epochs (also the checkpoint step)."""

    params: dict
    opt_state: tuple
    epoch: int


@dataclass(frozen=True)
class TrainResult:
    params: dict
    cfg: M.ModelConfig
    tcfg: TrainConfig
    history: list


def make_optimizer(tcfg: TrainConfig) -> optax.GradientTransformation:
    adam = optax.adam(tcfg.lr)
    return optax.chain(optax.clip_by_global_norm(tcfg.grad_clip), adam) if tcfg.grad_clip > 0 \
        else optax.chain(optax.identity(), adam)


def _keys(seed: int):
    return jax.random.split(jax.random.PRNGKey(seed))  # (init key, train key)


def init_train_state(cfg: M.ModelConfig, tcfg: TrainConfig) -> TrainState:
    params = M.init_params(_keys(tcfg.seed)[0], cfg)
    return TrainState(params, make_optimizer(tcfg).init(params), 0)


def train_key(seed: int):
    """The base training key of ``seed``; epoch ``e`` uses ``fold_in(train_key(seed), e)``."""
    return _keys(seed)[1]


def epoch_key(tcfg: TrainConfig, epoch: int):
    return jax.random.fold_in(train_key(tcfg.seed), epoch)


# ----------------------------------------------------------------------------- loss

def unroll(params, cfg: M.ModelConfig, x, key, teacher_forcing: float = 1.0,
           input_noise_std: float = 0.0, hidden_noise_std=None):
    """Run the model over ``x [B, T, D]`` with mixed teacher forcing (``hidden_noise_std``:
    noise_rnn's std as a traced scalar, None: the config's; ``models.model_step``).

    Returns ``mean, var [B, T, D]`` (index t predicts ``x_{t+1}``), the recurrent states
    (pytree, leaves ``[B, T, H]``, state after step t) and ``aux`` (leaves ``[B, T, ...]``).
    """
    B, T, _ = x.shape
    k_in, k_step = jax.random.split(key)
    noisy = x + input_noise_std * jax.random.normal(k_in, x.shape, x.dtype)
    xs = (jnp.swapaxes(noisy, 0, 1), jax.random.split(k_step, T))
    r = teacher_forcing

    def step(c, inp):
        carry, prev_mean = c
        x_t, k = inp
        x_in = r * x_t + (1.0 - r) * prev_mean
        carry, mean, var, aux = M.model_step(params, cfg, carry, x_in, k, hidden_noise_std)
        return (carry, mean), (mean, var, carry["rnn"], aux)

    init = (M.init_carry(cfg, (B,)), noisy[:, 0])
    _, (mean, var, states, aux) = jax.lax.scan(step, init, xs)
    sw = lambda a: jnp.swapaxes(a, 0, 1)  # noqa: E731
    return sw(mean), sw(var), jax.tree_util.tree_map(sw, states), jax.tree_util.tree_map(sw, aux)


def _masked_mean(a, weights):
    """Mean of ``a [B, ...]`` over the sequences with weight 1 (``weights [B]`` 0/1): equals
    ``jnp.mean`` over the unpadded batch (every sequence has the same element count)."""
    per_seq = jnp.mean(a.reshape(a.shape[0], -1), axis=1)
    return jnp.sum(per_seq * weights) / jnp.sum(weights)


def sequence_loss(params, cfg: M.ModelConfig, tcfg: TrainConfig, x, key, weights=None,
                  hidden_noise_std=None):
    """Training loss on ``x [B, T, D]`` -> ``(loss, metrics)`` (metrics: dict of scalars);
    ``hidden_noise_std`` as in ``unroll``.

    ``weights [B]`` (0/1, optional) drops padding sequences from every mean (used when the
    batch is padded to a multiple of the device count, see ``fsrnn_jax.sharding``).
    Stochastic models: ``nll`` is the plain NLL (the loss is its ``nll_beta``-weighted form),
    ``map_lo``/``map_hi`` the batch's ``foresight.batch_bounds`` (the running map's update)
    and, for fsrnn, ``noise_std`` / ``f`` the mean noise std and scale the foresight used."""
    mean, var, _, aux = unroll(params, cfg, x[:, :-1], key, tcfg.teacher_forcing,
                               tcfg.input_noise_std, hidden_noise_std)
    y = x[:, 1:]
    J = cfg.joint_dim
    if weights is None:
        avg = jnp.mean
    else:
        avg = lambda a: _masked_mean(a, weights)  # noqa: E731
    m = {"mse": avg((y - mean) ** 2)}
    if 0 < J:
        m["mse_joints"] = avg((y[..., :J] - mean[..., :J]) ** 2)
    if J < cfg.input_dim:
        m["mse_features"] = avg((y[..., J:] - mean[..., J:]) ** 2)
    if cfg.stochastic:
        m["nll"] = avg(losses.gaussian_nll_elementwise(y, mean, var))
        m["var_mean"] = avg(var)
        loss = (m["nll"] if tcfg.nll_beta == 0.0 else
                avg(losses.gaussian_nll_elementwise(y, mean, var, tcfg.nll_beta)))
        # past the start-up transient (ForesightConfig.map_skip; a sequence shorter than it
        # keeps its last prediction), real sequences only
        skip = min(cfg.foresight.map_skip, var.shape[1] - 1)
        valid = jnp.broadcast_to(jnp.arange(var.shape[1]) >= skip, var.shape[:2])
        if weights is not None:
            valid = valid & (weights[:, None] > 0)
        m["map_lo"], m["map_hi"] = foresight.batch_bounds(
            foresight.variance_statistic(jax.lax.stop_gradient(var), cfg.foresight),
            cfg.foresight, valid)
    else:
        loss = m["mse"]
    if cfg.model == "fsrnn":  # the first step runs without the foresight (models)
        m["noise_std"] = avg(aux["noise_std"][:, 1:])
        m["f"] = avg(foresight.scale_of_std(aux["noise_std"][:, 1:], cfg.foresight))
    m["loss"] = loss
    return loss, m


@partial(jax.jit, static_argnames=("cfg", "tcfg", "mesh"))
def train_epoch(params, opt_state, x, key, cfg: M.ModelConfig, tcfg: TrainConfig, mesh=None,
                hidden_noise_std=None):
    """One jitted epoch over ``x [N, T, D]`` -> (params, opt_state, metrics averaged over steps).

    hidden_noise_std: noise_rnn's std as a traced scalar (None: ``cfg``'s, compiled in);
    ``train`` passes it so (``models.split_noise_std``).

    mesh: a ``fsrnn_jax.sharding.batch_mesh`` to split each minibatch's sequences over
    devices (None: one device, the plain program). The minibatch is padded to a multiple of
    the device count with weight-0 copies of its first sequence, so the loss and its gradient
    are those of the unpadded batch. Caveat: fsrnn's foresight draws its candidate noise
    with shape ``[n, B, H]``, so padding (not sharding itself) changes which noise each real
    sequence gets; with a batch divisible by the device count the run equals the one-device
    run (tests/test_sharding.py).
    """
    N = x.shape[0]
    bs = N if tcfg.batch_size in (0, N) else min(tcfg.batch_size, N)
    nb = N // bs
    k_perm, k_steps = jax.random.split(key)
    idx = jnp.arange(N) if nb == 1 and bs == N else jax.random.permutation(k_perm, N)
    idx = idx[: nb * bs].reshape(nb, bs)
    pad = sharding_lib.padded_size(bs, sharding_lib.num_shards(mesh)) - bs
    weights = None
    if pad:
        idx = jnp.concatenate([idx, jnp.repeat(idx[:, :1], pad, axis=1)], axis=1)
        weights = jnp.concatenate([jnp.ones(bs), jnp.zeros(pad)])
    opt = make_optimizer(tcfg)

    def body(c, inp):
        p, o = c
        i, k = inp
        xb = sharding_lib.constrain_batch(x[i], mesh)
        (_, m), g = jax.value_and_grad(sequence_loss, has_aux=True)(p, cfg, tcfg, xb, k,
                                                                    weights, hidden_noise_std)
        m["grad_norm"] = optax.tree.norm(g)
        upd, o = opt.update(g, o, p)
        p = optax.apply_updates(p, upd)
        if cfg.stochastic:
            p = {**p, "fmap": foresight.update_map(p["fmap"], m["map_lo"], m["map_hi"],
                                                   cfg.foresight)}
        return (p, o), m

    (params, opt_state), ms = jax.lax.scan(body, (params, opt_state),
                                           (idx, jax.random.split(k_steps, nb)))
    return params, opt_state, jax.tree_util.tree_map(jnp.mean, ms)


def train(x, cfg: M.ModelConfig, tcfg: TrainConfig, state: TrainState | None = None,
          on_epoch: Callable[[TrainState, dict], None] | None = None, progress: bool = True,
          devices=None):
    """Train from ``state`` (fresh if None) until ``tcfg.epochs`` epochs are complete.

    devices: where each minibatch runs (``fsrnn_jax.sharding.batch_mesh``): None (default) =
    every visible device, an int = the first n, or a list; one device = the plain program.

    ``on_epoch(state, metrics)`` runs after every finite epoch (checkpointing, logging).
    A non-finite loss raises ``FloatingPointError`` before ``on_epoch``, so nothing from the
    bad epoch is saved. Returns ``(state, history)``.
    """
    x = jnp.asarray(x, jnp.float32)
    if x.ndim != 3 or x.shape[-1] != cfg.input_dim:
        raise ValueError(f"data must be [N, T, {cfg.input_dim}], got {tuple(x.shape)}")
    if x.shape[1] < 2:
        raise ValueError("sequences need at least 2 steps")
    state = init_train_state(cfg, tcfg) if state is None else state
    mesh = sharding_lib.batch_mesh(devices)
    if mesh is not None:
        x = sharding_lib.replicate(x, mesh)
    history = []
    static_cfg, noise_std = M.split_noise_std(cfg)
    if state.epoch >= tcfg.epochs:  # nothing to train: no (finished) bar to print
        return state, history
    # a context manager: an error closes the bar first, so its line ends before the error's
    with tqdm(range(state.epoch, tcfg.epochs), desc=cfg.model, disable=not progress,
              initial=state.epoch, total=tcfg.epochs) as bar:
        for e in bar:
            t0 = time.perf_counter()
            params, opt_state, m = train_epoch(state.params, state.opt_state, x,
                                               epoch_key(tcfg, e), static_cfg, tcfg, mesh,
                                               noise_std)
            m = {k: float(v) for k, v in m.items()}
            if not all(math.isfinite(v) for v in m.values()):
                raise FloatingPointError(
                    f"non-finite training metrics at epoch {e + 1} ({m}); training stopped, "
                    f"state of epoch {state.epoch} kept")
            state = TrainState(params, opt_state, e + 1)
            m = {"epoch": e + 1, **m, "time": time.perf_counter() - t0}
            history.append(m)
            bar.set_postfix(loss=f"{m['loss']:.4f}")
            if on_epoch is not None:
                on_epoch(state, m)
    return state, history


# ----------------------------------------------------------------------------- plain-array API

def fit(x, model: str = "fsrnn", epochs: int = 200, seed: int = 0, joint_dim: int = 0,
        tcfg: TrainConfig | None = None, progress: bool = False, **model_kwargs) -> TrainResult:
    """Train one of the four models on plain normalised sequences ``x [N, T, D]``.

    Values should lie roughly in [-1, 1] (means go through tanh); no normalisation is done
    here. ``joint_dim`` only matters for ``cell='hier'`` and the joints/features split of the
    metrics. ``model_kwargs`` go to ``ModelConfig`` (e.g. ``hidden=32``,
    ``foresight=ForesightConfig(n=4)``).
    """
    cfg = M.ModelConfig(model=model, input_dim=int(x.shape[-1]), joint_dim=joint_dim,
                        **model_kwargs)
    tcfg = replace(tcfg or TrainConfig(), epochs=epochs, seed=seed)
    state, history = train(x, cfg, tcfg, progress=progress)
    return TrainResult(state.params, cfg, tcfg, history)


@partial(jax.jit, static_argnames=("cfg", "mode", "context"))
def _predict(params, cfg, x, key, mode, context, hidden_noise_std):
    B, T, _ = x.shape

    def step(c, inp):
        carry, prev_mean = c
        t, x_t, k = inp
        x_in = jnp.where((mode == "open") | (t < context), x_t, prev_mean)
        carry, mean, var, _ = M.model_step(params, cfg, carry, x_in, k, hidden_noise_std)
        return (carry, mean), (mean, var, M.hidden_vector(cfg, carry["rnn"]))

    xs = (jnp.arange(T), jnp.swapaxes(x, 0, 1), jax.random.split(key, T))
    _, out = jax.lax.scan(step, (M.init_carry(cfg, (B,)), x[:, 0]), xs)
    return tuple(jnp.swapaxes(a, 0, 1) for a in out)


def predict(params, cfg: M.ModelConfig, x, mode: str = "open", key=None, context: int = 1):
    """Roll the model over ``x [N, T, D]``; index t of the outputs predicts ``x_{t+1}``.

    mode='open': every input is the data. mode='closed': the first ``context`` inputs are the
    data, later inputs are the model's own previous mean. ``key`` drives noise_rnn / fsrnn
    (defaults to PRNGKey(0)). Returns ``(mean [N,T,D], var [N,T,D], hidden [N,T,Hsum])``,
    hidden = concatenated LSTM ``h`` after each step.
    """
    return _predict(*_predict_args(params, cfg, jnp.asarray(x, jnp.float32), mode, key,
                                   context))


def lower_predict(params, cfg: M.ModelConfig, x, mode: str = "open", key=None,
                  context: int = 1) -> jax.stages.Lowered:
    """The program ``predict`` runs for these arguments, lowered and not run; ``params`` and
    ``x`` may be ``jax.ShapeDtypeStruct``s (x float32). Compiled (``fsrnn_jax.ahead``), it is
    the executable ``predict`` then calls."""
    return _predict.lower(*_predict_args(params, cfg, x, mode, key, context))


def _predict_args(params, cfg, x, mode, key, context) -> tuple:
    if mode not in ("open", "closed"):
        raise ValueError(f"mode must be 'open' or 'closed', got {mode!r}")
    key = jax.random.PRNGKey(0) if key is None else key
    static_cfg, noise_std = M.split_noise_std(cfg)  # one program for every noise_rnn std
    return params, static_cfg, x, key, mode, context, noise_std
