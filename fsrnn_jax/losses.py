"""Losses. All reduce by the mean over every element (batch, time, dim).

``gaussian_nll`` is the stochastic RNN's objective (Murata et al. 2013): per element
``0.5*log(2*pi*v) + (y - mu)^2 / (2*v)``. The variance floor lives in the model (``softplus +
floor``), so ``v > 0`` always; the log term is deliberately not clamped (clamping it would
remove the gradient that shrinks ``v`` where the data is predictable).

``beta``: the beta-NLL of Seitzer et al. (ICLR 2022), each element's NLL weighted by
``stop_gradient(v) ** beta``. With ``beta = 0`` (the plain NLL) the mean's gradient is
``(mu - y) / v``: where the model has made ``v`` large its mean stops learning, and the
likelihood can be met by a wide variance instead of a fit (a switch such as the gripper's
closing predicted as a broad band). ``beta = 1`` gives the mean the MSE's gradient; 0.5 is
the paper's compromise. The weight is a constant, so the loss still has its minimum at the
true mean and variance.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

LOG_2PI = math.log(2.0 * math.pi)


def gaussian_nll_elementwise(y, mean, var, beta: float = 0.0):
    """Per-element Gaussian negative log-likelihood (``beta``-weighted, see the module
    docstring). All args ``[...]``, ``var > 0``."""
    nll = 0.5 * (LOG_2PI + jnp.log(var)) + (y - mean) ** 2 / (2.0 * var)
    if beta == 0.0:
        return nll
    return jax.lax.stop_gradient(var) ** beta * nll


def gaussian_nll(y, mean, var, beta: float = 0.0):
    """Mean (``beta``-weighted) Gaussian NLL over all elements: scalar."""
    return jnp.mean(gaussian_nll_elementwise(y, mean, var, beta))


def mse(y, mean):
    """Mean squared error over all elements: scalar."""
    return jnp.mean((y - mean) ** 2)
