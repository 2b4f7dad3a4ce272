"""What a comparison may allow on the backend the suite runs on, so that one test holds on the
CPU and on a GPU without being any weaker on the CPU.

On the CPU every float32 matmul is full float32, and the tests' tolerances are the CPU's. On a
GPU at the project's default matmul precision (fsrnn_jax/precision.py) XLA computes float32
matmuls and convolutions with TF32 (~1e-3 relative error per product), and a batched and an
unbatched program can differ at that level (XLA may lower one small product to float32
multiply-adds in one and to a TF32 GEMM in the other): a function computed two ways differed
by up to 1.8e-4 on an H100. Three helpers keep the tests' meaning there:

- ``full_float32()``: a test that compares two computations of one function (a vectorised one
  and a Python-loop reference, a fused program and a stepped one) runs both inside it, so that
  on a GPU both are full float32 ("highest") and the comparison tests the algorithm, not the
  precision; on the CPU it changes nothing (not even a retrace). ``tol`` then gives the CPU's
  tolerance with a floor for a GPU's other kernels and summation orders.
- ``assert_retrained_equal``: the results of one training run twice, bitwise on the CPU; on a
  GPU the convolution gradients' summation order varies between runs (README,
  "Reproducibility"), so two trainings end close, not equal.
- ``assert_images_match``: rendered frames, exact (or within the CPU's bound) except, on a GPU
  only, a stated small number of edge pixels, whose ray meets another geom (or crosses a
  checker edge) after a float32 rounding difference in the geometry: every other value is held
  to the CPU's bound.
"""
from __future__ import annotations

import contextlib
import math

import jax
import numpy as np

ON_CPU = jax.default_backend() == "cpu"
# A GPU's float32 kernels sum in other orders than the CPU's (and than each other):
# relative differences of a few float32 ulps, far below this floor.
GPU_FLOAT32_RTOL = 1e-5
# Edge pixels a GPU comparison may spend: this fraction of the frames' pixels, at least
# GPU_EDGE_PIXELS_MIN (an H100 at TF32 showed "a few" per demo).
GPU_EDGE_FRACTION = 1e-3
GPU_EDGE_PIXELS_MIN = 8
# Two trainings of one CAE on a GPU (2 epochs, the tiny study's) gave features a median 1.2e-5
# apart over the values its failing comparison printed (H200; the largest was not printed); a
# CAE trained on other images, or not at all, is ~0.1 off.
GPU_RETRAINED_ATOL = 1e-3


def full_float32():
    """Context: float32 matmuls at 'highest' on a GPU; nothing on the CPU (already there)."""
    return contextlib.nullcontext() if ON_CPU else jax.default_matmul_precision("highest")


def tol(rtol: float = 0.0, atol: float = 0.0) -> dict:
    """``assert_allclose`` keywords for a comparison made inside ``full_float32``: the given
    (CPU) tolerance on the CPU; on a GPU with ``rtol`` at least ``GPU_FLOAT32_RTOL``."""
    if ON_CPU:
        return {"rtol": rtol, "atol": atol}
    return {"rtol": max(rtol, GPU_FLOAT32_RTOL), "atol": atol}


def assert_retrained_equal(got, want) -> None:
    """Arrays computed by two runs of one training: equal on the CPU, within
    ``GPU_RETRAINED_ATOL`` on a GPU."""
    if ON_CPU:
        np.testing.assert_array_equal(got, want)
    else:
        np.testing.assert_allclose(got, want, rtol=0, atol=GPU_RETRAINED_ATOL)


def edge_allowance(n_pixels: int) -> int:
    """Pixels that may differ beyond the CPU's bound: 0 on the CPU; on a GPU
    ``GPU_EDGE_FRACTION`` of ``n_pixels``, at least ``GPU_EDGE_PIXELS_MIN``."""
    if ON_CPU:
        return 0
    return max(GPU_EDGE_PIXELS_MIN, math.ceil(GPU_EDGE_FRACTION * n_pixels))


def assert_images_match(got, want, max_diff: int = 0, max_fraction: float = 1.0,
                        edge_pixels: int | None = None) -> None:
    """uint8 frames ``[..., H, W, C]`` equal up to the CPU's bound, except edge pixels.

    The CPU's bound: every channel value within ``max_diff`` of ``want``, and at most
    ``max_fraction`` of the values differing at all. On a GPU, up to ``edge_pixels`` pixels
    (default ``edge_allowance`` of the frames' pixel count) may differ by any amount; they are
    left out, and all other values are held to the CPU's bound. Fails naming the counts.
    """
    got, want = np.asarray(got), np.asarray(want)
    assert got.shape == want.shape, (got.shape, want.shape)
    diff = np.abs(got.astype(np.int64) - want.astype(np.int64))
    per_pixel = diff.max(axis=-1)                                   # [..., H, W]
    allowed = edge_allowance(per_pixel.size) if edge_pixels is None else edge_pixels
    edges = per_pixel > max_diff
    n_edges = int(edges.sum())
    assert n_edges <= allowed, (
        f"{n_edges} of {per_pixel.size} pixels differ by more than {max_diff} (largest "
        f"{int(diff.max())}); {allowed} edge pixels allowed on this backend "
        f"({jax.default_backend()})")
    rest = diff[~edges]                                             # [n_kept, C]
    frac = float((rest > 0).mean()) if rest.size else 0.0
    assert frac <= max_fraction, (
        f"{frac:.2e} of the values (edge pixels left out) differ, at most {max_fraction:.1e} "
        f"allowed")
