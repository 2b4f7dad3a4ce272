"""Losses. All reduce by the mean over every element (batch, time, dim).

``gaussian_nll`` is the stochastic RNN's objective (Murata et al. 2013): per element
``0.5*log(2*pi*v) + (y - mu)^2 / (2*v)``. The variance floor lives in the model (``softplus +
floor``), so ``v > 0`` always; the log term is deliberately not clamped (clamping it would
remove the gradient that shrinks ``v`` where the data is predictable).
"""
from __future__ import annotations

import math

import jax.numpy as jnp

LOG_2PI = math.log(2.0 * math.pi)


def gaussian_nll_elementwise(y, mean, var):
    """Per-element Gaussian negative log-likelihood. All args ``[...]``, ``var > 0``."""
    return 0.5 * (LOG_2PI + jnp.log(var)) + (y - mean) ** 2 / (2.0 * var)


def gaussian_nll(y, mean, var):
    """Mean Gaussian NLL over all elements: scalar."""
    return jnp.mean(gaussian_nll_elementwise(y, mean, var))


def mse(y, mean):
    """Mean squared error over all elements: scalar."""
    return jnp.mean((y - mean) ** 2)
