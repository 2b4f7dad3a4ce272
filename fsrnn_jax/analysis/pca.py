"""Principal component analysis of hidden-state trajectories (paper Fig. 3).

Intended use: fit the PCA on the hidden states the model produces on the *demonstrations*
(teacher-forced or as recorded), then project the hidden states of *online* (closed-loop)
trajectories with the same fitted map, so demo and online trajectories share one coordinate
system::

    pca = fit_pca(demo_states, n_components=3, mask=demo_mask)   # demo_states [n, T, D]
    demo_xy = transform(pca, demo_states)                          # [n, T, 3]
    online_xy = transform(pca, online_states)                      # [m, T', 3]

Conventions (all deterministic, so figures are reproducible):

- The PCA is computed by a thin SVD of the centred data matrix ``X - mean`` (``[N, D]``).
- ``explained_variance`` uses the unbiased ``N - 1`` normalisation, the same as
  ``numpy.cov`` and scikit-learn; ``explained_variance_ratio`` is relative to the total
  variance of *all* ``D`` directions (not just the kept ``k``).
- Sign convention: each component (row of ``components``) is flipped so that its entry of
  largest absolute value is positive (scikit-learn's ``svd_flip`` on ``V``). Ties in
  ``|loading|`` resolve to the first such index.
- ``mask`` (optional, same leading shape as ``states``) removes padded time steps of
  variable-length sequences from the fit; masked rows neither move the mean nor the axes.

Everything is ``jax.numpy`` and jit-compatible (``n_components`` is static); the ``PCA``
record is a frozen dataclass registered as a pytree, so it can be passed through ``jit``.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

__all__ = ["PCA", "fit_pca", "transform", "inverse_transform"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PCA:
    """A fitted PCA.

    Attributes:
      mean: ``[D]`` mean of the fitted data.
      components: ``[k, D]`` orthonormal principal axes, in decreasing variance order.
      explained_variance: ``[k]`` variance of the data along each axis (``N - 1``
        normalisation), i.e. the eigenvalues of the sample covariance.
      explained_variance_ratio: ``[k]`` ``explained_variance / total variance``.
    """

    mean: jax.Array
    components: jax.Array
    explained_variance: jax.Array
    explained_variance_ratio: jax.Array

    @property
    def n_components(self) -> int:
        return self.components.shape[0]


def _flip_signs(components: jax.Array) -> jax.Array:
    """Make the largest-|loading| entry of each row positive. ``[k, D] -> [k, D]``."""
    idx = jnp.argmax(jnp.abs(components), axis=1)
    lead = jnp.take_along_axis(components, idx[:, None], axis=1)  # [k, 1]
    signs = jnp.where(lead < 0, -1.0, 1.0).astype(components.dtype)
    return components * signs


def fit_pca(
    states: jax.Array,
    n_components: int = 2,
    mask: jax.Array | None = None,
) -> PCA:
    """Fit a PCA to ``states``.

    Args:
      states: ``[..., D]``; every leading index is one sample (e.g. ``[n_seq, T, D]`` hidden
        states of all demonstrations, all time steps).
      n_components: number ``k`` of axes kept, ``1 <= k <= D`` (static).
      mask: optional ``[...]`` (the leading shape of ``states``) of bools / 0-1 weights;
        samples with mask 0 are ignored (padding). The effective sample count is
        ``sum(mask)`` and must be at least 2.

    Returns:
      ``PCA`` with ``mean [D]``, ``components [k, D]``, ``explained_variance [k]``,
      ``explained_variance_ratio [k]``.
    """
    states = jnp.asarray(states)
    if not jnp.issubdtype(states.dtype, jnp.floating):
        states = states.astype(jnp.float32)
    d = states.shape[-1]
    if not 1 <= n_components <= d:
        raise ValueError(f"n_components must be in [1, {d}], got {n_components}")
    x = states.reshape(-1, d)  # [N, D]
    if mask is None:
        w = jnp.ones((x.shape[0],), x.dtype)
    else:
        mask = jnp.asarray(mask)
        if mask.shape != states.shape[:-1]:
            raise ValueError(f"mask shape {mask.shape} != leading shape {states.shape[:-1]}")
        w = mask.reshape(-1).astype(x.dtype)
    n = jnp.sum(w)
    mean = jnp.sum(w[:, None] * x, axis=0) / n
    # Rows with zero weight become zero rows: they add no singular mass.
    xc = jnp.sqrt(w)[:, None] * (x - mean)
    _, s, vt = jnp.linalg.svd(xc, full_matrices=False)  # s [min(N, D)], vt [min(N, D), D]
    var = s**2 / (n - 1.0)
    total = jnp.sum(var)
    k = n_components
    if vt.shape[0] < k:  # fewer samples than requested axes: pad with zeros
        raise ValueError(f"need at least {k} samples to fit {k} components, got {vt.shape[0]}")
    components = _flip_signs(vt[:k])
    return PCA(
        mean=mean,
        components=components,
        explained_variance=var[:k],
        explained_variance_ratio=var[:k] / total,
    )


def transform(pca: PCA, x: jax.Array) -> jax.Array:
    """Project ``x [..., D]`` onto the fitted axes: ``[..., k]``."""
    x = jnp.asarray(x)
    return (x - pca.mean) @ pca.components.T


def inverse_transform(pca: PCA, z: jax.Array) -> jax.Array:
    """Map projections ``z [..., k]`` back to state space ``[..., D]`` (best rank-k
    reconstruction)."""
    return jnp.asarray(z) @ pca.components + pca.mean
