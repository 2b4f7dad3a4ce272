"""A program lowered for CUDA on any host, for the tests of Pallas's Triton kernels.

``jax.export`` lowers for a platform the process need not have: on a CPU host the kernels'
bodies go through Pallas's Triton lowering, which refuses an operation it cannot express (the
compile to GPU code is not reached). From jax 0.11 that lowering asks the GPU for its
properties, so a process without one (the suite's default, JAX_PLATFORMS=cpu, even on a GPU
host) cannot lower; such a test is then skipped with that reason, and runs under
``bash tests/gpu.sh``.
"""
import jax
import pytest

TRITON = "__gpu$xla.gpu.triton"  # XLA's custom call for a Pallas Triton kernel


def cuda_module(fn, *args) -> tuple[str, list]:
    """(the MLIR text, the output avals) of ``fn(*args)`` exported for CUDA."""
    try:
        exported = jax.export.export(fn, platforms=["cuda"], disabled_checks=[
            jax.export.DisabledSafetyCheck.custom_call(TRITON)])(*args)
    except RuntimeError as e:
        if "No supported GPU devices found" not in str(e):
            raise
        pytest.skip(f"jax {jax.__version__} lowers Pallas's Triton kernels only in a process "
                    "with a GPU")
    return exported.mlir_module(), list(exported.out_avals)
