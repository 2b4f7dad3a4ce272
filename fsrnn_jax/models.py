"""RNN models as pure functions: the cell, the four models, and the per-step policy.

Models (``ModelConfig.model``), all sharing one cell and one output structure
``(mean [..., D], var [..., D])`` for the next normalised sensors ``o_{t+1}`` =
(joints ``[:J]``, image features ``[J:]``):

- ``rnn``: deterministic, MSE loss. ``var`` is the constant ``const_var`` (1.0): it carries
  no information; it only keeps the out structure common to all four models.
- ``noise_rnn``: ``rnn`` + Gaussian noise on the recurrent state every step, in training and
  in evaluation: ``H~_t = H_t + hidden_noise_std * eps``, ``eps ~ N(0, I)`` on the ``perturb``
  leaves.
- ``srnn``: stochastic RNN (Murata et al. 2013): predicts mean and variance, trained with the
  Gaussian NLL (beta-weighted: ``fsrnn_jax.losses``).
- ``fsrnn``: ``srnn`` + the foresight refinement at every step, in training and in evaluation:
  ``H~_t = H^_t = foresight.refine(H_t, o_t^var, x_t)`` (formulas in ``fsrnn_jax.foresight``).

Cells (``ModelConfig.cell``):

- ``lstm``: one LSTM over the concatenated input, ``z = x W_x + h W_h + b`` split into gates
  ``i, f, g, o``; ``c' = sigmoid(f) c + sigmoid(i) tanh(g)``, ``h' = sigmoid(o) tanh(c')``
  (forget-gate bias initialised +1). Heads on ``h'``: ``mean = tanh(h' W_m + b_m)``;
  ``var = softplus(h' W_v + b_v) + var_floor`` for srnn/fsrnn (``b_v`` starts at
  ``softplus^-1(var_init)``), ``const_var`` otherwise.
- ``hier``: the stochastic hierarchical LSTM of UF-RNN: a joint LSTM reads (joints, union
  ``h_{t-1}``), an image LSTM reads (features, union ``h_{t-1}``), a union LSTM reads both of
  their new ``h``; joint outputs come from the joint LSTM's heads, feature outputs from the
  image LSTM's.

Order of one step (``model_step``), with ``H_t`` the state before reading ``x_t``:

    H_t --(noise_rnn: + noise | fsrnn: foresight(H_t, o_t^var, x_t))--> H~_t
    H~_t, x_t --cell--> H_{t+1}, o_{t+1} = (mean, var)

``H~_t`` is ``H_t`` for rnn/srnn; the step records it as ``aux['cell_state']``.

The carry passed between steps is ``{'rnn': H_t, 'var': o_t^var, 'first': bool}``;
``o_t^var`` is what the foresight's noise scale needs. Before the first step no variance has
been predicted (``var`` holds ``const_var``, a placeholder) and ``first`` is True: the fsrnn's
first step runs without the foresight (``H~_0 = H_0``, noise std 0), since its noise scale
would read a variance nobody predicted (a constant 1 put ``f`` at ``noise_max`` on every first
step). A carry without ``first`` (made by hand) counts as past the first step.

Stochastic models (srnn, fsrnn) carry ``params['fmap']``, the foresight's running noise map
(``foresight.init_map``): not trained by gradient (nothing in the loss depends on it) but
updated from each training batch's predicted variances by ``fsrnn_jax.train``, so that it is
saved and restored with the parameters, per member.

Shapes: ``x``, ``mean``, ``var`` ``[..., D]``; state leaves ``[..., H]`` (``{'h', 'c'}`` for
``lstm``, ``{'joint', 'image', 'union'}`` of ``{'h', 'c'}`` for ``hier``); the leading ``...``
(batch) dims are free.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import jax
import jax.numpy as jnp
import numpy as np

from fsrnn_jax import foresight

MODELS = ("rnn", "noise_rnn", "srnn", "fsrnn")
CELLS = ("lstm", "hier")


@dataclass(frozen=True)
class ModelConfig:
    """Model hyper-parameters. Hashable: passed to ``jax.jit`` as a static argument.

    input_dim: D = J + F. joint_dim: J, the first J dims are joints (the 'hier' cell needs
    0 < J < D). hidden: LSTM size ('lstm'); 'hier' uses ``hier_sizes`` = (joint, image, union).
    var_floor: added to the softplus variance (1e-4 = std 0.01 in normalised units, well
    below the demonstrations' spread). var_init: the initial predicted variance (the head's
    bias). const_var: the variance rnn/noise_rnn output. hidden_noise_std: ``noise_rnn``'s
    per-step state noise (0.1: the conventional noised RNN at a fixed std, the middle of the
    foresight's [0.05, 0.15] read as a std; with the default variance reading the foresight's
    std is 0.22-0.39, about 3x this, so the study's ``noise_rnn matched`` takes the foresight's
    own mean std). perturb: which state leaves ``noise_rnn`` perturbs (same meaning as
    ``ForesightConfig.parts``). foresight: the fsrnn's search (``foresight.ForesightConfig``).
    """

    model: str = "fsrnn"
    input_dim: int = 20
    joint_dim: int = 8
    cell: str = "lstm"
    hidden: int = 64
    hier_sizes: tuple[int, int, int] = (32, 32, 32)
    var_floor: float = 1e-4
    var_init: float = 0.05
    const_var: float = 1.0
    hidden_noise_std: float = 0.1
    perturb: str = "hc"
    foresight: foresight.ForesightConfig = field(default_factory=foresight.ForesightConfig)

    def __post_init__(self):
        if self.model not in MODELS:
            raise ValueError(f"unknown model {self.model!r}; use one of {MODELS}")
        if self.cell not in CELLS:
            raise ValueError(f"unknown cell {self.cell!r}; use one of {CELLS}")
        if self.input_dim < 1 or not (0 <= self.joint_dim <= self.input_dim):
            raise ValueError(f"need 0 <= joint_dim <= input_dim, got {self.joint_dim}, "
                             f"{self.input_dim}")
        if self.cell == "hier" and not (0 < self.joint_dim < self.input_dim):
            raise ValueError("cell='hier' needs joints and features: 0 < joint_dim < input_dim")
        if self.perturb not in foresight.PARTS:
            raise ValueError(f"unknown perturb {self.perturb!r}; use one of {foresight.PARTS}")
        if self.var_floor <= 0:
            raise ValueError("var_floor must be > 0")

    @property
    def stochastic(self) -> bool:
        """Whether the model predicts a variance (and is trained with the NLL)."""
        return self.model in ("srnn", "fsrnn")


# ----------------------------------------------------------------------------- params

def _uniform(key, shape, scale):
    return jax.random.uniform(key, shape, jnp.float32, -scale, scale)


def _lstm_params(key, d_in: int, h: int):
    """PyTorch-style init U(-1/sqrt(h), 1/sqrt(h)); forget-gate bias +1 for long memory."""
    k1, k2, k3 = jax.random.split(key, 3)
    s = 1.0 / jnp.sqrt(h)
    b = _uniform(k3, (4 * h,), s).at[h:2 * h].add(1.0)
    return {"wx": _uniform(k1, (d_in, 4 * h), s), "wh": _uniform(k2, (h, 4 * h), s), "b": b}


def _head_params(key, h: int, d_out: int, stochastic: bool, var_init: float):
    """Mean head (and variance head, whose bias starts at softplus^-1(var_init))."""
    k1, k2 = jax.random.split(key)
    s = 1.0 / jnp.sqrt(h)
    p = {"wm": _uniform(k1, (h, d_out), s), "bm": jnp.zeros((d_out,), jnp.float32)}
    if stochastic:
        p["wv"] = _uniform(k2, (h, d_out), 0.1 * s)
        p["bv"] = jnp.full((d_out,), jnp.log(jnp.expm1(var_init)), jnp.float32)
    return p


def init_params(key, cfg: ModelConfig):
    """Random parameters (pytree of float32 arrays) for ``cfg``; deterministic given ``key``.
    Stochastic models also get the foresight's noise-map state ``'fmap'``."""
    D, J = cfg.input_dim, cfg.joint_dim
    ks = jax.random.split(key, 5)
    if cfg.cell == "lstm":
        p = {"lstm": _lstm_params(ks[0], D, cfg.hidden),
             "head": _head_params(ks[1], cfg.hidden, D, cfg.stochastic, cfg.var_init)}
    else:
        hj, hi, hu = cfg.hier_sizes
        p = {"joint": _lstm_params(ks[0], J + hu, hj),
             "image": _lstm_params(ks[1], D - J + hu, hi),
             "union": _lstm_params(ks[2], hj + hi, hu),
             "joint_head": _head_params(ks[3], hj, J, cfg.stochastic, cfg.var_init),
             "image_head": _head_params(ks[4], hi, D - J, cfg.stochastic, cfg.var_init)}
    if cfg.stochastic:
        p["fmap"] = foresight.init_map(cfg.foresight)
    return p


def init_state(cfg: ModelConfig, batch_shape: tuple[int, ...] = ()):
    """Zero recurrent state ``H_0``: ``{'h','c'}`` (lstm) or per-module ``{'h','c'}`` (hier),
    leaves ``[*batch_shape, H]``."""
    def z(h):
        return {"h": jnp.zeros(batch_shape + (h,), jnp.float32),
                "c": jnp.zeros(batch_shape + (h,), jnp.float32)}
    if cfg.cell == "lstm":
        return z(cfg.hidden)
    hj, hi, hu = cfg.hier_sizes
    return {"joint": z(hj), "image": z(hi), "union": z(hu)}


def init_carry(cfg: ModelConfig, batch_shape: tuple[int, ...] = ()):
    """Carry for ``model_step``: ``{'rnn': H_0, 'var': [*batch_shape, D] = const_var,
    'first': [*batch_shape] True}``."""
    return {"rnn": init_state(cfg, batch_shape),
            "var": jnp.full(batch_shape + (cfg.input_dim,), cfg.const_var, jnp.float32),
            "first": jnp.ones(batch_shape, bool)}


# ----------------------------------------------------------------------------- cells

def lstm(p, state, x):
    """One LSTM step. ``state`` {'h','c'} ``[..., H]``, ``x`` ``[..., Din]`` -> new state."""
    z = x @ p["wx"] + state["h"] @ p["wh"] + p["b"]
    i, f, g, o = jnp.split(z, 4, axis=-1)
    c = jax.nn.sigmoid(f) * state["c"] + jax.nn.sigmoid(i) * jnp.tanh(g)
    return {"h": jax.nn.sigmoid(o) * jnp.tanh(c), "c": c}


def _head(p, h, cfg: ModelConfig):
    mean = jnp.tanh(h @ p["wm"] + p["bm"])  # bounded: targets lie in [-1, 1]
    if cfg.stochastic:
        var = jax.nn.softplus(h @ p["wv"] + p["bv"]) + cfg.var_floor
    else:
        var = jnp.full_like(mean, cfg.const_var)
    return mean, var


def cell(params, cfg: ModelConfig, state, x):
    """The RNN cell: ``(H_t, x_t [..., D]) -> (H_{t+1}, (mean [..., D], var [..., D]))``."""
    if cfg.cell == "lstm":
        s = lstm(params["lstm"], state, x)
        return s, _head(params["head"], s["h"], cfg)
    J = cfg.joint_dim
    hu = state["union"]["h"]
    sj = lstm(params["joint"], state["joint"], jnp.concatenate([x[..., :J], hu], -1))
    si = lstm(params["image"], state["image"], jnp.concatenate([x[..., J:], hu], -1))
    su = lstm(params["union"], state["union"], jnp.concatenate([sj["h"], si["h"]], -1))
    mj, vj = _head(params["joint_head"], sj["h"], cfg)
    mi, vi = _head(params["image_head"], si["h"], cfg)
    new = {"joint": sj, "image": si, "union": su}
    return new, (jnp.concatenate([mj, mi], -1), jnp.concatenate([vj, vi], -1))


def hidden_vector(cfg: ModelConfig, state):
    """Flat hidden representation for analysis (PCA): concatenated ``h`` leaves ``[..., Hsum]``."""
    if cfg.cell == "lstm":
        return state["h"]
    return jnp.concatenate([state[k]["h"] for k in ("joint", "image", "union")], -1)


def state_vector(cfg: ModelConfig, state):
    """The whole recurrent state flattened, ``h`` and ``c``: ``[..., 2*Hsum]`` (Lyapunov)."""
    leaves = jax.tree_util.tree_leaves(state)
    return jnp.concatenate(leaves, -1)


# ----------------------------------------------------------------------------- policy

def empty_aux(cfg: ModelConfig, batch_shape: tuple[int, ...] = ()):
    """``aux`` of ``model_step``, one structure for every model (so scans over steps keep one
    output structure): ``cand_var [..., n]``, ``chosen [...]`` int32, ``noise_std [...]`` (the
    foresight's; zeros for the other models) and ``cell_state`` (``H~_t``, the state fed to the
    cell; here zeros, leaves ``[..., H]``)."""
    n = cfg.foresight.n
    return {"cand_var": jnp.zeros(batch_shape + (n,), jnp.float32),
            "chosen": jnp.zeros(batch_shape, jnp.int32),
            "noise_std": jnp.zeros(batch_shape, jnp.float32),
            "cell_state": init_state(cfg, batch_shape)}


def noise_rnn_perturb(cfg: ModelConfig, state, key, batch_shape: tuple[int, ...] = (),
                      hidden_noise_std=None):
    """``noise_rnn``'s per-step state noise: ``H_t + hidden_noise_std * eps`` (``perturb``
    leaves only), ``eps`` drawn from ``key``; ``hidden_noise_std`` (a traced scalar, or None:
    ``cfg.hidden_noise_std``)."""
    std = cfg.hidden_noise_std if hidden_noise_std is None else hidden_noise_std
    z = jax.tree_util.tree_map(lambda a: a[0], foresight.unit_noise(key, state, 1, cfg.perturb))
    return foresight.add_noise(state, z, jnp.full(batch_shape, std, jnp.float32))


def split_noise_std(cfg: ModelConfig) -> tuple[ModelConfig, np.float32]:
    """``(cfg with hidden_noise_std 0, the std as a float32 scalar)``: what a jitted program
    takes as its static config and as a traced argument, so that one compiled program serves
    every std (a noise-matched variant's std is measured in training, which a GPU does not
    repeat bitwise, so a compiled-in std would miss the compilation cache on every rerun).
    The returned config runs noise_rnn without noise unless its std is passed beside it
    (``model_step(..., hidden_noise_std=)``): never use it alone."""
    return (replace(cfg, hidden_noise_std=0.0),
            np.float32(cfg.hidden_noise_std))


def model_step(params, cfg: ModelConfig, carry, x, key, hidden_noise_std=None):
    """One step of any of the four models (see the module docstring for the order).

    Args:
      carry: ``{'rnn': H_t, 'var': o_t^var [..., D], 'first': [...]}`` (from ``init_carry``
        or a prior step).
      x: normalised input ``x_t = (joints_t, features_t)`` ``[..., D]``.
      key: PRNG key for this step (used by noise_rnn and fsrnn; ignored otherwise).
      hidden_noise_std: noise_rnn's state noise std as a traced scalar (None:
        ``cfg.hidden_noise_std``), so that one compiled program serves any value.
    Returns:
      ``(carry_{t+1}, mean [..., D], var [..., D], aux)``: ``mean``/``var`` predict
      ``x_{t+1}``; ``mean[..., :J]`` denormalised are the next joint position targets.
      ``aux`` as ``empty_aux``, with ``cell_state = H~_t``: ``cell(H~_t, x_t)`` is exactly
      ``carry_{t+1}['rnn']`` and ``(mean, var)``.
    """
    state = carry["rnn"]
    batch_shape = x.shape[:-1]
    aux = empty_aux(cfg, batch_shape)
    if cfg.model == "noise_rnn":
        state = noise_rnn_perturb(cfg, state, key, batch_shape, hidden_noise_std)
    elif cfg.model == "fsrnn":
        cell_fn = lambda p, s, inp: cell(p, cfg, s, inp)  # noqa: E731
        refined, fs_aux = foresight.refine(cell_fn, params, state, x, carry["var"], key,
                                           cfg.foresight, params.get("fmap"))
        first = carry.get("first")
        if first is None:
            state = refined
        else:  # no foresight before a variance has been predicted (module docstring)
            state = jax.tree_util.tree_map(
                lambda a, b: jnp.where(first[..., None], a, b), state, refined)
            fs_aux = {**fs_aux, "noise_std": jnp.where(first, 0.0, fs_aux["noise_std"])}
        aux.update(fs_aux)
    aux["cell_state"] = state
    state, (mean, var) = cell(params, cfg, state, x)
    return {"rnn": state, "var": var, "first": jnp.zeros(batch_shape, bool)}, mean, var, aux
