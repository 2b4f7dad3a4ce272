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
* ``lowering_seconds``: jaxpr -> StableHLO lowering of those programs (not XLA's time);
* ``names``: the programs' names (``jit(name)``), in order (``to_dict``: how many of each),
  and ``durations``: each one's backend seconds (``to_dict``: ``name_seconds``, summed per
  name, so a phase's compile can be read program by program).

Listeners are process-wide: a block counts every compile in the process while it is open,
including other threads' (``this_thread=True``: only those of the thread that opened it; JAX
reports a compile on the thread that compiles). Blocks nest (each has its own listeners).
"""
from __future__ import annotations

import collections
import dataclasses
import threading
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
    names: list[str] = dataclasses.field(default_factory=list)
    durations: list[float] = dataclasses.field(default_factory=list)

    def to_dict(self) -> dict:
        per_name: dict[str, float] = collections.defaultdict(float)
        for name, seconds in zip(self.names, self.durations, strict=True):
            per_name[name] += seconds
        out = {k: v for k, v in dataclasses.asdict(self).items() if k != "durations"}
        return {**out, "names": dict(collections.Counter(self.names)),
                "name_seconds": {k: round(v, 3) for k, v in per_name.items()}}


def totals(blocks) -> dict:
    """The number fields of several ``to_dict`` results, summed (the per-name dicts left
    out)."""
    blocks = list(blocks)
    fields = [f for f, v in (blocks[0] if blocks else {}).items() if not isinstance(v, dict)]
    return {f: sum(b[f] for b in blocks) for f in fields}


# Open blocks, as an immutable tuple replaced under the lock (copy on write): JAX calls its
# listeners in a loop over a list, and a block that removed its own listener while another
# thread was inside that loop could make it skip the next one, so this module registers one
# pair of listeners, once, and they dispatch to a snapshot of the open blocks.
_blocks: tuple[tuple[CompileStats, int | None], ...] = ()
_lock = threading.Lock()
_registered = False


def _open_blocks():
    thread = threading.get_ident()
    return [s for s, only in _blocks if only is None or only == thread]


def _on_duration(event: str, seconds: float, fun_name: str = "", **_) -> None:
    for stats in _open_blocks():
        if event == BACKEND_COMPILE:
            with _lock:  # a name and its seconds stay paired when threads compile at once
                stats.seconds += seconds
                stats.programs += 1
                stats.names.append(fun_name)
                stats.durations.append(seconds)
        elif event == LOWERING:
            with _lock:
                stats.lowering_seconds += seconds


def _on_event(event: str, **_) -> None:
    for stats in _open_blocks():
        with _lock:  # blocks open to every thread take events from several at once
            if event == CACHE_HIT:
                stats.cache_hits += 1
            elif event == CACHE_WRITE:
                stats.cache_writes += 1


@contextmanager
def measure(this_thread: bool = False) -> Iterator[CompileStats]:
    """Sums the compiles of the `with` block into the yielded `CompileStats` (filled in as
    they happen; complete when the block exits); ``this_thread``: only the opening thread's."""
    global _blocks, _registered
    stats = CompileStats()
    entry = (stats, threading.get_ident() if this_thread else None)
    with _lock:
        if not _registered:
            monitoring.register_event_duration_secs_listener(_on_duration)
            monitoring.register_event_listener(_on_event)
            _registered = True
        _blocks = _blocks + (entry,)
    try:
        yield stats
    finally:
        with _lock:
            _blocks = tuple(b for b in _blocks if b is not entry)
