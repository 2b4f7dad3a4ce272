"""Analysis of trained models' hidden dynamics: PCA of hidden-state trajectories (paper
Fig. 3) and per-time-step Lyapunov exponents (paper Fig. 4).

Model-independent: PCA works on any ``[..., D]`` state array, and the Lyapunov functions take
any pure ``step_fn(h, u) -> h_next`` (close over the model's params). See
``fsrnn_jax.analysis.lyapunov`` for the choice of map (driven vs closed loop).

Plain-numpy companions on recorded episodes: ``fsrnn_jax.analysis.events`` (grasp, door-motion
onset, re-grasp, recovery, stalled / moving / holding steps) and
``fsrnn_jax.analysis.attractors``
(nearest door-type attractor of the online hidden state after the grasp).
"""
from fsrnn_jax.analysis.lyapunov import (
    LyapunovResult,
    default_frame,
    lyapunov_along,
    lyapunov_spectrum,
)
from fsrnn_jax.analysis.pca import PCA, fit_pca, inverse_transform, transform

__all__ = [
    "PCA",
    "fit_pca",
    "transform",
    "inverse_transform",
    "LyapunovResult",
    "lyapunov_spectrum",
    "lyapunov_along",
    "default_frame",
]
