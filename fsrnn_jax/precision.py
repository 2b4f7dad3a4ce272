"""The float32 matmul precision and XLA's deterministic GPU ops: the project's policy, in one place.

Two settings decide what a float32 program computes on a GPU:

- **matmul precision** (``jax_default_matmul_precision``, every float32 matmul and convolution
  that names no precision of its own): ``"default"`` is XLA's choice, TF32 tensor cores on
  NVIDIA cards since Ampere (inputs rounded to 10 mantissa bits, about 1e-3 relative error per
  product; a batched and an unbatched program can even differ, since XLA may lower one small
  product to float32 multiply-adds in one and to a TF32 GEMM in the other); ``"highest"`` is
  full float32 on every backend. On the CPU both compute in float32. MuJoCo Playground
  recommends ``"highest"`` for MJX on such cards (its README's note on Ampere GPUs).
- **deterministic ops** (XLA's ``--xla_gpu_deterministic_ops=true``): the same program gives
  bitwise the same result on every run (no atomics in scatters and reductions, deterministic
  algorithms only); off by default, as in XLA. It is an XLA flag, so it must be in ``XLA_FLAGS``
  before the backend starts.

``POLICY`` is the project's choice of the first (README, "Running on a GPU", says why, with
the numbers of ``python -m benchmarks.precision``); ``apply`` puts both in force for this
process. Every entry point calls it: importing ``fsrnn_jax.cli`` does (every command in
``experiments/`` and ``benchmarks/``), as do ``tests/conftest.py`` and the notebooks. Library
code never does: a program that imports ``fsrnn_jax`` keeps its own settings unless it calls
``apply``.

Environment (read by ``apply``):

    FSRNN_MATMUL_PRECISION=default|highest    unset: JAX's own JAX_DEFAULT_MATMUL_PRECISION
                                              where that is set, else POLICY
    FSRNN_DETERMINISTIC_OPS=1                 adds --xla_gpu_deterministic_ops=true to XLA_FLAGS
"""
from __future__ import annotations

import os
from collections.abc import Mapping

import jax

PRECISIONS: tuple[str, ...] = ("default", "highest")
# The policy: XLA's default until a measurement says otherwise (README, "Running on a GPU").
POLICY = "default"

ENV_PRECISION = "FSRNN_MATMUL_PRECISION"
ENV_DETERMINISTIC = "FSRNN_DETERMINISTIC_OPS"
DETERMINISTIC_FLAG = "--xla_gpu_deterministic_ops=true"
_JAX_ENV = "JAX_DEFAULT_MATMUL_PRECISION"

_TRUE, _FALSE = ("1", "true", "yes", "on"), ("", "0", "false", "no", "off")


def matmul_precision(environ: Mapping[str, str] | None = None) -> str:
    """The matmul precision asked for: ``FSRNN_MATMUL_PRECISION``; else JAX's own
    ``JAX_DEFAULT_MATMUL_PRECISION`` (kept, so a user who set it is not overruled; any value
    JAX accepts); else ``POLICY``."""
    environ = os.environ if environ is None else environ
    value = environ.get(ENV_PRECISION, "").strip().lower()
    if not value:
        return environ.get(_JAX_ENV, "").strip().lower() or POLICY
    if value not in PRECISIONS:
        raise ValueError(f"{ENV_PRECISION}={value!r}: choose one of {', '.join(PRECISIONS)}")
    return value


def deterministic_ops(environ: Mapping[str, str] | None = None) -> bool:
    """Whether ``FSRNN_DETERMINISTIC_OPS`` asks for XLA's deterministic ops."""
    environ = os.environ if environ is None else environ
    value = environ.get(ENV_DETERMINISTIC, "").strip().lower()
    if value not in _TRUE + _FALSE:
        raise ValueError(f"{ENV_DETERMINISTIC}={value!r}: use 1 (on) or 0 (off)")
    return value in _TRUE


def xla_flags(flags: str, deterministic: bool) -> str:
    """``flags`` (an ``XLA_FLAGS`` value) with the deterministic-ops flag added when asked for
    and absent; a value already there (``=true`` or ``=false``) is kept."""
    name = DETERMINISTIC_FLAG.split("=")[0]
    if not deterministic or any(f.split("=")[0] == name for f in flags.split()):
        return flags
    return " ".join([flags, DETERMINISTIC_FLAG]).strip()


def _backend_started() -> bool:
    from jax._src import xla_bridge  # no public API tells whether the backend has started
    return bool(getattr(xla_bridge, "backends_are_initialized", lambda: True)())


def apply(environ: Mapping[str, str] | None = None) -> dict:
    """Put the policy (or the environment's choice) in force for this process: the matmul
    precision, and the deterministic-ops flag in ``os.environ['XLA_FLAGS']``. Call it before
    the first computation: a flag asked for after the backend has started (and not already in
    ``XLA_FLAGS``) raises ``ValueError``. Returns ``in_force()``."""
    environ = os.environ if environ is None else environ
    precision = matmul_precision(environ)
    flags = os.environ.get("XLA_FLAGS", "")
    wanted = xla_flags(flags, deterministic_ops(environ))
    if wanted != flags:
        if _backend_started():
            raise ValueError(f"{ENV_DETERMINISTIC}: the JAX backend has already started; set "
                             f"XLA_FLAGS={DETERMINISTIC_FLAG} before the first computation")
        os.environ["XLA_FLAGS"] = wanted
    jax.config.update("jax_default_matmul_precision", None if precision == "default"
                      else precision)
    return in_force()


def in_force() -> dict:
    """What this process runs with, for the records a run writes: ``{'matmul_precision':
    'default' | 'highest' | another jax value, 'deterministic_ops': bool}``."""
    value = jax.config.jax_default_matmul_precision
    name = DETERMINISTIC_FLAG.split("=")[0]
    det = [f.split("=", 1)[1].lower() if "=" in f else "true"
           for f in os.environ.get("XLA_FLAGS", "").split() if f.split("=")[0] == name]
    return {"matmul_precision": "default" if value in (None, "default") else str(value),
            "deterministic_ops": bool(det) and det[-1] in _TRUE}


def describe(state: Mapping | None = None) -> str:
    """One line for a table's notes, e.g. 'float32 matmuls: default (XLA's; TF32 on recent
    NVIDIA GPUs); XLA deterministic ops: off'."""
    s = in_force() if state is None else state
    p = s["matmul_precision"]
    what = {"default": "default (XLA's; TF32 on recent NVIDIA GPUs)",
            "highest": "highest (full float32)"}.get(p, p)
    return (f"float32 matmuls: {what}; XLA deterministic ops: "
            f"{'on' if s['deterministic_ops'] else 'off'}")
