"""Shared test setup: CPU JAX with fast-compiling XLA flags, a persistent compilation cache, and
shared fixtures."""
import os
import subprocess
import sys

os.environ.setdefault("JAX_PLATFORMS", "cpu")

# XLA's CPU fusion emitters compile the door world's programs (mjx.step above all) much more
# slowly than the classic emitters, for the same run time, and compiling is most of the suite's
# time (docs/performance_log.md). An XLA that does not know the flag aborts the process, so it
# is probed in a child first; subprocesses of the tests inherit it.
_FAST_COMPILE = "--xla_cpu_use_fusion_emitters=false"
if os.environ["JAX_PLATFORMS"] == "cpu" and _FAST_COMPILE not in os.environ.get("XLA_FLAGS", ""):
    _flags = f"{os.environ.get('XLA_FLAGS', '')} {_FAST_COMPILE}".strip()
    if subprocess.run([sys.executable, "-c", "import jax; jax.devices()"],
                      env=dict(os.environ, XLA_FLAGS=_flags), capture_output=True).returncode == 0:
        os.environ["XLA_FLAGS"] = _flags

import jax  # noqa: E402

# Shared by the pytest-xdist workers: an entry one worker is still writing reads as a JAX warning
# and a recompile in the other, never as a wrong program.
_CACHE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".jax_cache")
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
