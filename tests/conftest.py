"""Shared test setup: CPU JAX, a persistent compilation cache, and shared fixtures."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

# Shared by the pytest-xdist workers: an entry one worker is still writing reads as a JAX warning
# and a recompile in the other, never as a wrong program.
_CACHE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".jax_cache")
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
