"""Uncertainty-driven foresight (Hiruma, Ito, Ogata 2024, Sec. II), self-contained.

At step ``t`` the model holds the recurrent state ``H_t`` (the state *before* reading the
current input ``x_t``) and ``o_t^var``, the variance it predicted for time ``t`` at the
previous step. ``search`` runs the whole search and returns every intermediate; ``refine``
is ``search`` followed by ``apply_choice`` and returns ``H^_t``:

1. **Noise scale** ``f(o_t^var)``. Statistic ``s`` = mean over output dims of ``o_t^var``
   (``statistic='max'`` takes the max; ``dims=(a, b)`` restricts to dims ``a:b``: for the door
   world's inputs ``(0, 4)`` are the four arm joints, ``(4, 5)`` the gripper, ``(5, D)`` the
   image features). The map is fixed, identical in training and evaluation and independent
   of batch composition: ``u = clip((log s - log var_lo) / (log var_hi - log var_lo), 0, 1)``
   and ``f = noise_min + u * (noise_max - noise_min)``, i.e. into ``[0.05, 0.15]``. Log scale
   because predicted variances span orders of magnitude. The default bounds ``var_lo=1e-3``,
   ``var_hi=0.1`` (std 0.03 .. 0.3 in units where joints span [-0.9, 0.9]) are one map for
   every model; ``calibrate`` instead derives them from a model's own range of the statistic
   (percentiles of its predictions on the demonstrations), to be frozen after training.
   ``f`` is used as the noise **std** (``as_std=True``): the state ``h`` is tanh-bounded, so
   std 0.05..0.15 is a visible but not destructive push; ``as_std=False`` treats it as the
   variance (std = sqrt f) as in a literal ``N(0, f)``.
2. **Candidates** ``H_t^k = H_t + f * eps_k``, ``eps_k ~ N(0, I)``, ``k = 0..n-1``. Which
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
   ``H^_t = H_t + f * eps_{k*}``. ``k*`` is piecewise constant, so the gradient through
   ``H^_t`` is the gradient through ``H_t`` (the noise and ``f`` are constants), which is what
   training uses.

Shapes: ``state`` is any pytree whose leaves are ``[..., H]``; ``x`` ``[..., D]``;
``var`` ``[..., D]``; the leading ``...`` (batch) dims are shared and handled by broadcasting.
The cell is passed in (``cell_fn(params, state, x) -> (state, (mean, var))``), so this file
does not depend on which RNN is used.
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


@dataclass(frozen=True)
class ForesightConfig:
    """Foresight search settings; see the module docstring for the exact definitions.

    n=8, horizon=5: 8 candidates span the noise directions enough to find a lower-variance
    branch at the ambiguous moments while keeping training cost ~n*T = 40 extra cell calls a
    step (cheap for a 64-unit LSTM); 5 steps (~0.5 s at 10 Hz control) is long enough for a
    perturbation to show up in the predicted variance and short enough that closed-loop drift
    does not dominate. The paper gives only the [0.05, 0.15] range. ``var_lo``, ``var_hi``:
    the noise map's bounds (the fixed defaults, or a model's own from ``calibrated``).
    ``dims``: ``(a, b)`` restricts the statistic to output dims ``a:b`` (``None``: all).
    """

    n: int = 8
    horizon: int = 5
    noise_min: float = 0.05
    noise_max: float = 0.15
    var_lo: float = 1e-3
    var_hi: float = 1e-1
    as_std: bool = True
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
        if not (0 < self.var_lo < self.var_hi):
            raise ValueError("foresight needs 0 < var_lo < var_hi")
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


def calibrate(stat_values, lo_pct: float = 5.0, hi_pct: float = 95.0) -> tuple[float, float]:
    """``(var_lo, var_hi)`` = the ``lo_pct`` and ``hi_pct`` percentiles (numpy's linear
    interpolation) of ``stat_values`` (any shape, e.g. ``variance_statistic`` of a trained
    model's predicted ``o^var`` on its demonstrations ``[N, T]``): the noise map then spans
    the model's own range of the statistic. Use ``calibrated`` to put them in a config."""
    s = np.asarray(stat_values, np.float64).ravel()
    if s.size == 0 or not np.all(np.isfinite(s)) or s.min() <= 0:
        raise ValueError("calibrate needs a non-empty set of finite, positive statistics")
    if not (0 <= lo_pct < hi_pct <= 100):
        raise ValueError(f"calibrate needs 0 <= lo_pct < hi_pct <= 100, got {lo_pct}, {hi_pct}")
    lo, hi = (float(v) for v in np.percentile(s, [lo_pct, hi_pct]))
    if not lo < hi:
        raise ValueError(f"calibrate: the {lo_pct}th and {hi_pct}th percentiles coincide ({lo})")
    return lo, hi


def calibrated(cfg: ForesightConfig, stat_values, lo_pct: float = 5.0,
               hi_pct: float = 95.0) -> ForesightConfig:
    """``cfg`` with ``var_lo, var_hi = calibrate(stat_values, lo_pct, hi_pct)``."""
    var_lo, var_hi = calibrate(stat_values, lo_pct, hi_pct)
    return dataclasses.replace(cfg, var_lo=var_lo, var_hi=var_hi)


def noise_std(var, cfg: ForesightConfig):
    """``f(o_t^var)`` as a standard deviation: ``[..., D] -> [...]``, in [noise_min, noise_max]
    (or its square root when ``as_std=False``)."""
    s = variance_statistic(var, cfg)
    u = (jnp.log(s) - jnp.log(cfg.var_lo)) / (jnp.log(cfg.var_hi) - jnp.log(cfg.var_lo))
    f = cfg.noise_min + jnp.clip(u, 0.0, 1.0) * (cfg.noise_max - cfg.noise_min)
    return f if cfg.as_std else jnp.sqrt(f)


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


def search(cell_fn: Callable, params, state, x, var, key, cfg: ForesightConfig) -> dict:
    """The whole foresight search at one step, every intermediate kept.

    Args:
      cell_fn: ``(params, state, x[..., D]) -> (state, (mean[..., D], var[..., D]))``.
      state: ``H_t``, pytree of ``[..., H]`` leaves.
      x: current input ``x_t`` ``[..., D]``; var: ``o_t^var`` ``[..., D]``.
      key: PRNG key; the only source of randomness.
    Returns a dict (``n`` candidates, ``T = horizon``):
      ``noise_std [...]``: ``f(o_t^var)``; ``noise``: unit ``eps_k``, leaves ``[n, ..., H]``;
      ``candidates``: ``H_t + f * eps_k``, leaves ``[n, ..., H]``;
      ``mean``, ``var`` ``[n, T, ..., D]``: each candidate's imagined ``o_{t+1} .. o_{t+T}``
      (index ``k`` is ``o_{t+k+1}``; ``var[:, -1]`` is the final variance per dim);
      ``states``: the imagined states after each step, leaves ``[n, T, ..., H]``;
      ``stat [n, ...]``: the statistic of ``o_{t+T}^var`` that is minimised;
      ``chosen [...]`` int32: its argmin ``k*``.
    Everything is computed from ``stop_gradient`` inputs except ``candidates``, which carry
    the gradient of ``H_t``.
    """
    sg = jax.lax.stop_gradient
    std = sg(noise_std(var, cfg))
    z = candidate_noise(key, state, cfg)
    cands = add_noise(state, z, std)  # leaves [n, ..., H]
    means, variances, states = jax.vmap(
        lambda c: imagine(cell_fn, sg(params), c, sg(x), cfg.horizon))(sg(cands))
    stat = variance_statistic(variances[:, -1], cfg)  # [n, ...]
    chosen = jnp.argmin(stat, axis=0).astype(jnp.int32)  # [...]
    return {"noise_std": std, "noise": z, "candidates": cands, "mean": means,
            "var": variances, "states": states, "stat": stat, "chosen": chosen}


def refine(cell_fn: Callable, params, state, x, var, key, cfg: ForesightConfig):
    """Foresight refinement ``H_t -> H^_t`` = ``search`` + ``apply_choice`` (same arguments as
    ``search``).

    Returns ``(H^_t, aux)``; ``aux`` = ``cand_var [..., n]`` (``search``'s ``stat``, candidates
    last), ``chosen [...]`` int32, ``noise_std [...]``. ``H^_t`` keeps the gradient through
    ``H_t``; the search itself is gradient-free.
    """
    found = search(cell_fn, params, state, x, var, key, cfg)
    refined = apply_choice(state, found["noise"], found["chosen"], found["noise_std"])
    aux = {"cand_var": jnp.moveaxis(found["stat"], 0, -1), "chosen": found["chosen"],
           "noise_std": found["noise_std"]}
    return refined, aux
