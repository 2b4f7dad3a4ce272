"""Convolutional autoencoder (CAE): camera images -> a few bounded image features.

Used eipl-style: pre-trained on the demonstration images by reconstruction MSE, then frozen;
the RNNs see only its features. Freezing keeps the four-model comparison clean (every model
reads the identical features) and makes RNN training ~cheap (no convolutions in the BPTT
loop). End-to-end training was not implemented.

Encoder: ``len(channels)`` stride-2 4x4 convs (ReLU) -> dense -> ``tanh`` features in
[-1, 1]; decoder mirrors it (upsample + conv) and ends in a sigmoid. Works for any square image
whose side is divisible by ``2**len(channels)`` (64 by default; 16/24/32 in tests).
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from tqdm import tqdm

DTYPES = ("float32", "bfloat16")


@dataclass(frozen=True)
class CAEConfig:
    """image_size: H = W. feature_dim: F; 12 is enough for a door scene with one moving arm
    and door (eipl uses ~10 key-point coordinates), small enough not to drown the J joints in
    the RNN's loss."""

    image_size: int = 64
    feature_dim: int = 12
    channels: tuple[int, ...] = (16, 32, 64)
    # the encoder convolutions' compute dtype ("float32" | "bfloat16"); parameters, the dense
    # layer and the features stay float32. bfloat16 moves half the bytes through the closed
    # loop's convolutions; its features are within 0.02 of float32's on the demos
    # (tests/test_bench.py).
    dtype: str = "float32"

    def __post_init__(self):
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype {self.dtype!r} must be one of {DTYPES}")
        k = 2 ** len(self.channels)
        if self.image_size % k or self.image_size < k:
            raise ValueError(f"image_size {self.image_size} must be a multiple of {k} (one "
                             f"stride-2 convolution per entry of channels, "
                             f"{len(self.channels)} here)")
        if self.feature_dim < 1:
            raise ValueError("feature_dim must be >= 1")


@dataclass(frozen=True)
class CAETrainConfig:
    """Adam, minibatches of images drawn without replacement each epoch (remainder dropped).

    100 epochs: on the 15x64 door demos (64x64) the reconstruction MSE is 0.0028 at 40 epochs,
    0.0023 at 60 and still creeping down; 100 costs ~7 min on a 2-core CPU (~4 s an epoch).
    """

    epochs: int = 100
    lr: float = 1e-3
    batch_size: int = 64
    seed: int = 0


class _Encoder(nn.Module):
    cfg: CAEConfig

    @nn.compact
    def __call__(self, x):
        dt = jnp.dtype(self.cfg.dtype)
        for c in self.cfg.channels:
            x = nn.relu(nn.Conv(c, (4, 4), strides=(2, 2), padding="SAME", dtype=dt)(x))
        x = x.reshape(x.shape[:-3] + (-1,))
        # the dense layer sums 4096 products: in float32, or its rounding reaches the features
        return jnp.tanh(nn.Dense(self.cfg.feature_dim)(x.astype(jnp.float32)))


class _Decoder(nn.Module):
    cfg: CAEConfig

    @nn.compact
    def __call__(self, f):
        # Nearest-neighbour upsampling + 3x3 conv instead of ConvTranspose: no checkerboard
        # artefacts, and its gradient is ~2x faster on XLA:CPU.
        chans = self.cfg.channels
        s = self.cfg.image_size // 2 ** len(chans)
        x = nn.relu(nn.Dense(s * s * chans[-1])(f)).reshape(f.shape[:-1] + (s, s, chans[-1]))
        for c in list(chans[:-1])[::-1] + [3]:
            x = jnp.repeat(jnp.repeat(x, 2, axis=-3), 2, axis=-2)
            x = nn.Conv(c, (3, 3), padding="SAME")(x)
            x = nn.relu(x) if c != 3 else x
        return nn.sigmoid(x)


def _to_float(images):
    return images.astype(jnp.float32) / 255.0


@partial(jax.jit, static_argnames="cfg")
def init_params(key, cfg: CAEConfig):
    """CAE parameters ``{'encoder', 'decoder'}``; deterministic given ``key``. One program per
    config (run eagerly, flax's initializers compiled ~70 small programs, none cached)."""
    ke, kd = jax.random.split(key)
    img = jnp.zeros((1, cfg.image_size, cfg.image_size, 3), jnp.float32)
    feat = jnp.zeros((1, cfg.feature_dim), jnp.float32)
    return {"encoder": _Encoder(cfg).init(ke, img)["params"],
            "decoder": _Decoder(cfg).init(kd, feat)["params"]}


def encode(params, cfg: CAEConfig, images):
    """uint8 images ``[..., H, W, 3]`` -> features ``[..., F]`` in [-1, 1]."""
    lead = images.shape[:-3]
    x = _to_float(images).reshape((-1,) + images.shape[-3:])
    f = _Encoder(cfg).apply({"params": params["encoder"]}, x)
    return f.reshape(lead + (cfg.feature_dim,))


def decode(params, cfg: CAEConfig, features):
    """features ``[..., F]`` -> float images ``[..., H, W, 3]`` in [0, 1]."""
    lead = features.shape[:-1]
    x = _Decoder(cfg).apply({"params": params["decoder"]}, features.reshape(-1, cfg.feature_dim))
    return x.reshape(lead + x.shape[-3:])


def recon_loss(params, cfg: CAEConfig, images):
    """Reconstruction MSE (pixel values in [0, 1]) of uint8 images ``[B, H, W, 3]``: scalar."""
    rec = decode(params, cfg, encode(params, cfg, images))
    return jnp.mean((rec - _to_float(images)) ** 2)


@partial(jax.jit, static_argnames=("cfg", "tcfg"))
def train_step(params, opt_state, images, cfg: CAEConfig, tcfg: CAETrainConfig):
    """One Adam step on a minibatch ``[B, H, W, 3]`` uint8 -> (params, opt_state, loss)."""
    loss, g = jax.value_and_grad(recon_loss)(params, cfg, images)
    upd, opt_state = optax.adam(tcfg.lr).update(g, opt_state, params)
    return optax.apply_updates(params, upd), opt_state, loss


def train_epoch(params, opt_state, images, key, cfg: CAEConfig, tcfg: CAETrainConfig):
    """One epoch over ``images`` ``[M, H, W, 3]`` -> (params, opt_state, mean loss).

    The minibatch loop is in Python on purpose: on XLA:CPU a ``lax.scan`` around the conv
    step ran ~10x slower (70 s vs 5 s an epoch for 975 64x64 images) than jitted steps.
    """
    m = images.shape[0]
    bs = min(tcfg.batch_size, m)
    nb = m // bs
    idx = jax.random.permutation(key, m)[: nb * bs].reshape(nb, bs)
    losses = []
    for i in range(nb):
        params, opt_state, loss = train_step(params, opt_state, images[idx[i]], cfg, tcfg)
        losses.append(loss)
    return params, opt_state, jnp.mean(jnp.stack(losses))


def train_cae(images, cfg: CAEConfig, tcfg: CAETrainConfig,
              on_epoch: Callable[[dict], None] | None = None, progress: bool = True,
              epochs: int | None = None):
    """Pre-train the CAE on uint8 images ``[M, H, W, 3]``; ``epochs``: stop after the first
    that many of ``tcfg.epochs`` (the same programs, ``tcfg`` being static in them).

    Returns ``(params, history)``; history is a list of ``{'epoch', 'recon_mse', 'time'}``.
    Deterministic given ``tcfg.seed``.
    """
    if epochs is not None and not 0 <= epochs <= tcfg.epochs:
        raise ValueError(f"epochs must be in 0..{tcfg.epochs} (tcfg.epochs), got {epochs}")
    if images.shape[-3:] != (cfg.image_size, cfg.image_size, 3):
        raise ValueError(f"images are {images.shape[-3:]}, CAE expects "
                         f"{(cfg.image_size, cfg.image_size, 3)}")
    images = jnp.asarray(images)
    k_init, k_train = jax.random.split(jax.random.PRNGKey(tcfg.seed))
    params = init_params(k_init, cfg)
    opt_state = optax.adam(tcfg.lr).init(params)
    history = []
    # a context manager: an error closes the bar first, so its line ends before the error's
    with tqdm(range(tcfg.epochs if epochs is None else epochs), desc="cae",
              disable=not progress) as bar:
        for e in bar:
            t0 = time.perf_counter()
            params, opt_state, loss = train_epoch(params, opt_state, images,
                                                  jax.random.fold_in(k_train, e), cfg, tcfg)
            loss = float(loss)
            if not jnp.isfinite(loss):
                raise FloatingPointError(f"CAE reconstruction loss is {loss} at epoch {e + 1}")
            rec = {"epoch": e + 1, "recon_mse": loss, "time": time.perf_counter() - t0}
            history.append(rec)
            bar.set_postfix(mse=f"{loss:.5f}")
            if on_epoch is not None:
                on_epoch(rec)
    return params, history
