"""Compile time inside a block of code, from JAX's own monitoring events.

    with compile_time.measure() as c:
        run_phase()
    c.seconds, c.programs, c.cache_hits

Counted per program that reaches XLA (an in-memory cache hit of `jax.jit` never does):

* ``seconds``: the backend compile duration (``/jax/core/compile/backend_compile_duration``),
  which spans XLA's compile or, on a persistent-cache hit, reading the cached executable;
* ``programs``: how many programs went through that step (compiled or read from the cache);
* ``cache_hits``: of those, read from the persistent compilation cache;
* ``cache_writes``: programs compiled and written to it (programs below the cache's
  minimum compile time are compiled but not written, so they count in neither);
* ``lowering_seconds``: jaxpr -> StableHLO lowering of those programs (not XLA's time).

Listeners are process-wide: a block counts every compile in the process while it is open,
including other threads'. Blocks nest (each has its own listeners).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from contextlib import contextmanager

from jax import monitoring

BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"
LOWERING = "/jax/core/compile/jaxpr_to_mlir_module_duration"
CACHE_HIT = "/jax/compilation_cache/cache_hits"
CACHE_WRITE = "/jax/compilation_cache/cache_misses"  # recorded when an entry is written


@dataclasses.dataclass
class CompileStats:
    """Compile totals of one block (see the module docstring)."""

    seconds: float = 0.0
    programs: int = 0
    cache_hits: int = 0
    cache_writes: int = 0
    lowering_seconds: float = 0.0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@contextmanager
def measure() -> Iterator[CompileStats]:
    """Sums the compiles of the `with` block into the yielded `CompileStats` (filled in as
    they happen; complete when the block exits)."""
    stats = CompileStats()

    def on_duration(event: str, seconds: float, **_) -> None:
        if event == BACKEND_COMPILE:
            stats.seconds += seconds
            stats.programs += 1
        elif event == LOWERING:
            stats.lowering_seconds += seconds

    def on_event(event: str, **_) -> None:
        if event == CACHE_HIT:
            stats.cache_hits += 1
        elif event == CACHE_WRITE:
            stats.cache_writes += 1

    monitoring.register_event_duration_secs_listener(on_duration)
    monitoring.register_event_listener(on_event)
    try:
        yield stats
    finally:
        monitoring.unregister_event_duration_listener(on_duration)
        monitoring.unregister_event_listener(on_event)
