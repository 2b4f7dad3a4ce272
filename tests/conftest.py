"""Shared test setup: CPU JAX with fast-compiling XLA flags (JAX_PLATFORMS=cuda runs the suite
on a GPU: tests/gpu.sh), the project's float32 matmul precision (fsrnn_jax/precision.py), a
persistent compilation cache, and shared fixtures."""
import os
import subprocess
import sys

os.environ.setdefault("JAX_PLATFORMS", "cpu")

# Compiling the door world's programs (mjx.step above all) is most of the suite's time: XLA:CPU's
# classic emitters and backend optimization level 0 without LLVM's expensive passes halve it,
# for tiny test programs that run slightly slower (docs/performance_log.md, entries 16-17). An
# XLA that does not know a flag aborts the process, so they are probed in a child first;
# subprocesses of the tests inherit them. A flag already in XLA_FLAGS keeps the value set there.
_FAST_COMPILE = ("--xla_cpu_use_fusion_emitters=false", "--xla_backend_optimization_level=0",
                 "--xla_llvm_disable_expensive_passes=true")
_missing = [f for f in _FAST_COMPILE if f.split("=")[0] not in os.environ.get("XLA_FLAGS", "")]
if os.environ["JAX_PLATFORMS"] == "cpu" and _missing:
    _flags = " ".join([os.environ.get("XLA_FLAGS", ""), *_missing]).strip()
    if subprocess.run([sys.executable, "-c", "import jax; jax.devices()"],
                      env=dict(os.environ, XLA_FLAGS=_flags), capture_output=True).returncode == 0:
        os.environ["XLA_FLAGS"] = _flags

import jax  # noqa: E402
from run_log import (  # noqa: E402,F401  (--failures-log, --outcomes-log, --resume)
    pytest_addoption,
    pytest_collection_finish,
    pytest_collection_modifyitems,
    pytest_collectreport,
    pytest_configure,
    pytest_runtest_logreport,
    pytest_sessionfinish,
    pytest_xdist_node_collection_finished,
)

from fsrnn_jax import precision  # noqa: E402

# The tests run under the policy the programs run under (FSRNN_MATMUL_PRECISION and
# FSRNN_DETERMINISTIC_OPS choose another); tests/tolerances.py follows what is in force.
precision.apply()

# Shared by the pytest-xdist workers: an entry one worker is still writing reads as a JAX warning
# and a recompile in the other, never as a wrong program.
_CACHE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".jax_cache")
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
