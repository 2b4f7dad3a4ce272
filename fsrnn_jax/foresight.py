"""Uncertainty-driven foresight (Hiruma, Ito, Ogata 2024, Sec. II), self-contained.

At step ``t`` the model holds the recurrent state ``H_t`` (the state *before* reading the
current input ``x_t``) and ``o_t^var``, the variance it predicted for time ``t`` at the
previous step. ``search`` runs the whole search and returns every intermediate; ``refine``
is ``search`` followed by ``apply_choice`` and returns ``H^_t``:

1. **Noise scale** ``f(o_t^var)``, which "normalises the input values to [0.05, 0.15]".
   Statistic ``s`` = mean over output dims of ``o_t^var`` (``statistic='max'`` takes the
   max; ``dims=(a, b)`` restricts to dims ``a:b``: for the door world's inputs ``(0, 4)`` are
   the four arm joints, ``(4, 5)`` the gripper, ``(5, D)`` the image features). On a log
   scale (predicted variances span orders of magnitude),
   ``u = clip((log s - l_lo) / (l_hi - l_lo), 0, 1)`` and
   ``f = noise_min + u * (noise_max - noise_min)``.
   The bounds ``l_lo, l_hi`` (``f_map``):

   - ``'running'`` (default): the model's own range. ``l_lo`` and ``l_hi`` are running
     averages of the ``lo_pct``-th and ``hi_pct``-th percentiles of ``log s`` over the
     variances the model predicts on each training batch (past its first ``map_skip``
     predictions: the start-up transient from the zero state, the largest variances of every
     sequence, which would otherwise set ``l_hi``), kept with the parameters (as
     batch-norm keeps its statistics: ``params['fmap']``, see ``init_map`` and
     ``update_map``), saved with every checkpoint and frozen for evaluation. So ``f`` spans
     ``[noise_min, noise_max]`` over the model's own predictions, whatever the scale of its
     variance: about 5% of training steps get ``noise_min``, 5% ``noise_max``. The first
     batch sets the bounds; later ones move them by ``map_momentum``:
     ``l <- (1 - m) l + m * l_batch``. Before any batch they are ``log var_lo, log var_hi``.
   - ``'fixed'``: ``l_lo = log var_lo``, ``l_hi = log var_hi`` (1e-3 .. 0.1), one map for
     every model. A model whose statistic lies below ``var_lo`` gets ``noise_min`` on every
     step: a constant-noise foresight.

   Reading of ``N(0, f)``: by default (``as_std=False``) ``f`` is the noise **variance**, as
   in the paper's notation ``N(0, f(o_t^var))`` (the second argument of ``N`` is a variance),
   so the noise std is ``sqrt(f)`` in ``[0.22, 0.39]``; ``as_std=True`` reads ``f`` as the
   std (0.05 .. 0.15). ``noise_std`` returns the std either way.
2. **Candidates** ``H_t^k = H_t + std * eps_k``, ``eps_k ~ N(0, I)``, ``k = 0..n-1``. Which
   leaves of the state are perturbed is ``parts``: ``'hc'`` (default: ``H_t`` is the whole
   recurrent state, LSTM output ``h`` and cell ``c``), ``'h'`` or ``'c'``.
   ``include_unperturbed`` makes candidate 0 noise-free (off by default: the paper perturbs
   all ``n``).
3. **Foresight**: each candidate reads the real ``x_t`` and then runs ``horizon - 1`` more
   steps in closed loop (its own predicted mean is the next input), giving
   ``o_{t+1} .. o_{t+T}`` with ``T = horizon``. ``jax.vmap`` over candidates, ``lax.scan``
   over ``T``. The rollout sees ``stop_gradient`` params, state and input: the choice is
   discrete.
4. **Selection**: ``k* = argmin_k stat(o_{t+T}^{k,var})`` (same statistic as step 1) and
   ``H^_t = H_t + std * eps_{k*}``. ``k*`` is piecewise constant, so the gradient through
   ``H^_t`` is the gradient through ``H_t`` (the noise and ``f`` are constants), which is what
   training uses.

Shapes: ``state`` is any pytree whose leaves are ``[..., H]``; ``x`` ``[..., D]``;
``var`` ``[..., D]``; the leading ``...`` (batch) dims are shared and handled by broadcasting.
``fmap`` is ``{'log_lo': [], 'log_hi': [], 'batches': []}`` (one map per model, i.e. per
member of a vmapped study). The cell is passed in (``cell_fn(params, state, x) -> (state,
(mean, var))``), so this file does not depend on which RNN is used.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

STATISTICS = ("mean", "max")
PARTS = ("hc", "h", "c")
F_MAPS = ("running", "fixed")


@dataclass(frozen=True)
class ForesightConfig:
    """Foresight search settings; see the module docstring for the exact definitions.

    n=8, horizon=5: 8 candidates span the noise directions enough to find a lower-variance
    branch at the ambiguous moments while keeping training cost ~n*T = 40 extra cell calls a
    step (cheap for a 64-unit LSTM); 5 steps (~0.5 s at 10 Hz control) is long enough for a
    perturbation to show up in the predicted variance and short enough that closed-loop drift
    does not dominate. The paper gives only the [0.05, 0.15] range. ``f_map``: ``'running'``
    (the model's own ``lo_pct``-``hi_pct`` percentile range, tracked in training with rate
    ``map_momentum``, past each training sequence's first ``map_skip`` predictions) or
    ``'fixed'`` (``var_lo`` .. ``var_hi``, which also start the running map). ``as_std``:
    read ``f`` as the noise std instead of its variance. ``dims``: ``(a, b)`` restricts the
    statistic to output dims ``a:b`` (``None``: all).
    """

    n: int = 8
    horizon: int = 5
    noise_min: float = 0.05
    noise_max: float = 0.15
    # configs saved before the field existed ran the fixed map (fsrnn_jax.config_compat)
    f_map: str = dataclasses.field(default="running", metadata={"absent": "fixed"})
    lo_pct: float = 5.0
    hi_pct: float = 95.0
    map_momentum: float = 0.1
    # the start-up transient: 5 predictions (0.5 s), as diagnostics.TRANSIENT leaves out of its
    # windows; configs saved before the field existed counted every prediction
    map_skip: int = dataclasses.field(default=5, metadata={"absent": 0})
    var_lo: float = 1e-3
    var_hi: float = 1e-1
    as_std: bool = False
    statistic: str = "mean"
    dims: tuple[int, int] | None = None
    parts: str = "hc"
    include_unperturbed: bool = False

    def __post_init__(self):
        if self.n < 1 or self.horizon < 1:
            raise ValueError(f"foresight needs n >= 1 and horizon >= 1, got {self.n}, "
                             f"{self.horizon}")
        if self.statistic not in STATISTICS:
            raise ValueError(f"unknown foresight statistic {self.statistic!r}; "
                             f"use one of {STATISTICS}")
        if self.parts not in PARTS:
            raise ValueError(f"unknown foresight parts {self.parts!r}; use one of {PARTS}")
        if self.f_map not in F_MAPS:
            raise ValueError(f"unknown foresight f_map {self.f_map!r}; use one of {F_MAPS}")
        if not (0 < self.var_lo < self.var_hi):
            raise ValueError("foresight needs 0 < var_lo < var_hi")
        if not (0 <= self.lo_pct < self.hi_pct <= 100):
            raise ValueError(f"foresight needs 0 <= lo_pct < hi_pct <= 100, got "
                             f"{self.lo_pct}, {self.hi_pct}")
        if self.map_skip < 0:
            raise ValueError(f"foresight needs map_skip >= 0, got {self.map_skip}")
        if not (0 < self.map_momentum <= 1):
            raise ValueError(f"foresight needs 0 < map_momentum <= 1, got {self.map_momentum}")
        if not (0 <= self.noise_min <= self.noise_max):
            raise ValueError("foresight needs 0 <= noise_min <= noise_max")
        if self.dims is not None and not (len(self.dims) == 2 and 0 <= self.dims[0] < self.dims[1]):
            raise ValueError(f"foresight dims must be (a, b) with 0 <= a < b, got {self.dims}")


def variance_statistic(var, cfg: ForesightConfig):
    """Scalar summary of a variance vector: ``[..., D] -> [...]`` (mean or max over dims
    ``cfg.dims`` = ``a:b``, or over all ``D``)."""
    if cfg.dims is not None:
        if cfg.dims[1] > var.shape[-1]:
            raise ValueError(f"foresight dims {cfg.dims} exceed the {var.shape[-1]} output dims")
        var = var[..., cfg.dims[0]:cfg.dims[1]]
    return jnp.max(var, axis=-1) if cfg.statistic == "max" else jnp.mean(var, axis=-1)


# ----------------------------------------------------------------------------- noise map

def init_map(cfg: ForesightConfig) -> dict:
    """The running map before any training batch: the fixed map's bounds, no batch seen.
    ``{'log_lo': [], 'log_hi': [], 'batches': []}`` float32."""
    return {"log_lo": jnp.float32(np.log(cfg.var_lo)), "log_hi": jnp.float32(np.log(cfg.var_hi)),
            "batches": jnp.float32(0.0)}


def batch_bounds(stat, cfg: ForesightConfig, valid=None):
    """``(l_lo, l_hi)``: the ``lo_pct`` and ``hi_pct`` percentiles (linear interpolation) of
    ``log stat`` over the entries of ``stat [...]`` where ``valid [...]`` (bool; all if None)."""
    logs = jnp.log(stat)
    if valid is not None:
        logs = jnp.where(valid, logs, jnp.nan)
    lo, hi = jnp.nanpercentile(logs.reshape(-1), jnp.array([cfg.lo_pct, cfg.hi_pct]))
    return lo, hi


def update_map(fmap: dict, lo, hi, cfg: ForesightConfig) -> dict:
    """``fmap`` after one training batch with ``batch_bounds`` ``(lo, hi)``: the first batch
    sets the bounds, later ones move them by ``map_momentum``. Gradient-free."""
    lo, hi = jax.lax.stop_gradient(lo), jax.lax.stop_gradient(hi)
    m = jnp.where(fmap["batches"] > 0, cfg.map_momentum, 1.0)
    return {"log_lo": (1 - m) * fmap["log_lo"] + m * lo,
            "log_hi": (1 - m) * fmap["log_hi"] + m * hi, "batches": fmap["batches"] + 1.0}


def map_bounds(cfg: ForesightConfig, fmap: dict | None = None):
    """``(l_lo, l_hi)`` the map uses: ``fmap``'s for ``f_map='running'``, ``log var_lo``,
    ``log var_hi`` for ``'fixed'``."""
    if cfg.f_map == "fixed":
        return jnp.log(cfg.var_lo), jnp.log(cfg.var_hi)
    if fmap is None:
        raise ValueError("the running noise map needs the model's map state (params['fmap'])")
    return fmap["log_lo"], fmap["log_hi"]


def noise_scale(var, cfg: ForesightConfig, fmap: dict | None = None):
    """``f(o_t^var)``: ``[..., D] -> [...]`` in ``[noise_min, noise_max]``."""
    lo, hi = map_bounds(cfg, fmap)
    u = (jnp.log(variance_statistic(var, cfg)) - lo) / jnp.maximum(hi - lo, 1e-6)
    return cfg.noise_min + jnp.clip(u, 0.0, 1.0) * (cfg.noise_max - cfg.noise_min)


def noise_std(var, cfg: ForesightConfig, fmap: dict | None = None):
    """The noise std ``f(o_t^var)`` implies: ``[..., D] -> [...]``; ``sqrt(f)`` (default:
    ``f`` is the variance) or ``f`` itself with ``as_std=True``."""
    f = noise_scale(var, cfg, fmap)
    return f if cfg.as_std else jnp.sqrt(f)


def scale_of_std(std, cfg: ForesightConfig):
    """``f`` back from the std it implies (``noise_std``'s inverse; numpy or jax arrays)."""
    return std if cfg.as_std else std ** 2


def _leaf_name(path) -> str:
    last = path[-1]
    return str(getattr(last, "key", getattr(last, "name", last)))


def unit_noise(key, state, n: int, parts: str = "hc"):
    """Standard-normal noise for ``n`` copies of ``state``: leaves ``[n, ..., H]``.

    Leaves named ``'h'``/``'c'`` not in ``parts`` get zeros. Leaf ``i`` (in pytree flatten
    order) uses ``jax.random.fold_in(key, i)``, so the draw is reproducible from ``key``.
    """
    flat, treedef = jax.tree_util.tree_flatten_with_path(state)
    leaves = []
    for i, (path, leaf) in enumerate(flat):
        z = jax.random.normal(jax.random.fold_in(key, i), (n,) + leaf.shape, leaf.dtype)
        leaves.append(z if _leaf_name(path) in parts else jnp.zeros_like(z))
    return jax.tree_util.tree_unflatten(treedef, leaves)


def add_noise(state, noise, std):
    """``state + std * noise``; ``std`` ``[...]`` broadcasts over each leaf's last dim.
    ``noise`` leaves may have extra leading dims (candidates)."""
    return jax.tree_util.tree_map(lambda s, z: s + std[..., None] * z, state, noise)


def candidate_noise(key, state, cfg: ForesightConfig):
    """The ``n`` unit noises ``eps_k`` of one search (leaves ``[n, ..., H]``); candidate 0 is
    zero when ``include_unperturbed``. ``H_t^k = add_noise(H_t, eps, f)``."""
    z = unit_noise(key, state, cfg.n, cfg.parts)
    if cfg.include_unperturbed:
        z = jax.tree_util.tree_map(lambda a: a.at[0].set(0.0), z)
    return z


def apply_choice(state, noise, chosen, std):
    """``H^_t = H_t + std * eps_chosen``: ``noise`` leaves ``[n, ..., H]``, ``chosen`` int
    ``[...]``, ``std`` ``[...]``."""
    z_star = jax.tree_util.tree_map(
        lambda a: jnp.take_along_axis(a, jnp.asarray(chosen)[None, ..., None], axis=0)[0], noise)
    return add_noise(state, z_star, std)


def imagine(cell_fn: Callable, params, state, x, horizon: int):
    """Closed-loop foresight from one state, every step kept: read ``x`` then feed back own
    means. Returns ``(means, vars)`` ``[horizon, ..., D]`` and the states (leaves
    ``[horizon, ..., H]``); index ``k`` is ``o_{t+k+1}`` and the state that produced it."""
    def step(carry, _):
        s, inp = carry
        s, (mean, var) = cell_fn(params, s, inp)
        return (s, mean), (mean, var, s)

    _, (means, variances, states) = jax.lax.scan(step, (state, x), None, length=horizon)
    return means, variances, states


def search(cell_fn: Callable, params, state, x, var, key, cfg: ForesightConfig,
           fmap: dict | None = None) -> dict:
    """The whole foresight search at one step, every intermediate kept.

    Args:
      cell_fn: ``(params, state, x[..., D]) -> (state, (mean[..., D], var[..., D]))``.
      state: ``H_t``, pytree of ``[..., H]`` leaves.
      x: current input ``x_t`` ``[..., D]``; var: ``o_t^var`` ``[..., D]``.
      key: PRNG key; the only source of randomness.
      fmap: the model's noise-map state (``init_map``/``update_map``; needed for
        ``f_map='running'``).
    Returns a dict (``n`` candidates, ``T = horizon``):
      ``noise_std [...]``: the std ``f(o_t^var)`` implies; ``noise``: unit ``eps_k``, leaves
      ``[n, ..., H]``; ``candidates``: ``H_t + std * eps_k``, leaves ``[n, ..., H]``;
      ``mean``, ``var`` ``[n, T, ..., D]``: each candidate's imagined ``o_{t+1} .. o_{t+T}``
      (index ``k`` is ``o_{t+k+1}``; ``var[:, -1]`` is the final variance per dim);
      ``states``: the imagined states after each step, leaves ``[n, T, ..., H]``;
      ``stat [n, ...]``: the statistic of ``o_{t+T}^var`` that is minimised;
      ``chosen [...]`` int32: its argmin ``k*``.
    Everything is computed from ``stop_gradient`` inputs except ``candidates``, which carry
    the gradient of ``H_t``.
    """
    sg = jax.lax.stop_gradient
    std = sg(noise_std(var, cfg, fmap))
    z = candidate_noise(key, state, cfg)
    cands = add_noise(state, z, std)  # leaves [n, ..., H]
    means, variances, states = jax.vmap(
        lambda c: imagine(cell_fn, sg(params), c, sg(x), cfg.horizon))(sg(cands))
    stat = variance_statistic(variances[:, -1], cfg)  # [n, ...]
    chosen = jnp.argmin(stat, axis=0).astype(jnp.int32)  # [...]
    return {"noise_std": std, "noise": z, "candidates": cands, "mean": means,
            "var": variances, "states": states, "stat": stat, "chosen": chosen}


def refine(cell_fn: Callable, params, state, x, var, key, cfg: ForesightConfig,
           fmap: dict | None = None):
    """Foresight refinement ``H_t -> H^_t`` = ``search`` + ``apply_choice`` (same arguments as
    ``search``).

    Returns ``(H^_t, aux)``; ``aux`` = ``cand_var [..., n]`` (``search``'s ``stat``, candidates
    last), ``chosen [...]`` int32, ``noise_std [...]``. ``H^_t`` keeps the gradient through
    ``H_t``; the search itself is gradient-free.
    """
    found = search(cell_fn, params, state, x, var, key, cfg, fmap)
    refined = apply_choice(state, found["noise"], found["chosen"], found["noise_std"])
    aux = {"cand_var": jnp.moveaxis(found["stat"], 0, -1), "chosen": found["chosen"],
           "noise_std": found["noise_std"]}
    return refined, aux
