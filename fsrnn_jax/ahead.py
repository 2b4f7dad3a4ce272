"""Programs compiled ahead of their first call, in background threads.

    with ahead.Pool() as pool:
        pool.submit("rnn", job)     # job(): lowers and compiles, e.g.
                                    # [low.compile() for low in multiseed.lower_training(...)]
        ...                         # the main thread goes on working
        pool.wait("rnn")            # before the first call: it then compiles nothing
    pool.stats                      # {name: Job}: wall seconds, compile_time.CompileStats

Why: XLA's compile releases the GIL, so a program whose argument shapes are known before its
first call compiles on another core while the main thread traces, runs or writes. A job lowers
a ``jax.jit`` function on argument specs (``jax.ShapeDtypeStruct``) and compiles it; the
executable lands in that function's own cache (and in the persistent compilation cache when one
is set), so the later call with arguments of those shapes, dtypes and shardings runs it. A call
that does not match compiles as usual: a mismatched job costs time, not correctness, so the
tests of each function that builds jobs check that the call after its job compiles nothing.
Eager code (operations outside any ``jax.jit``) cannot be lowered: a job for it runs the same
code on blank inputs of the planned shapes, and each operation's program lands in JAX's cache
for those shapes; such a job drops its results and shares no state with the run.
(That ``Lowered.compile`` fills the function's own cache is JAX's behaviour, not its promise:
tests/test_ahead.py checks it.)

Rules: wait for a job before the first call of its program (two threads compiling one program
both compile it); the jobs' compiles are not the calling thread's, so a block measured with
``compile_time.measure(this_thread=True)`` leaves them out and ``stats`` reports them. On a GPU
a job's autotuning times kernels on the device the main thread is using, so it may pick other
kernels than an idle device would.
"""
from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor

from fsrnn_jax import compile_time


def default_workers() -> int:
    """Half the host's cores less one, 0 to 8: XLA's own compile also uses threads, and the
    main thread needs cores of its own. On two cores that is 0, no background compile: there
    one compile keeps both cores busy, and compiling ahead did not make the tiny study faster
    (BENCHMARKS.md, "Compile time of the study")."""
    return max(0, min(8, (os.cpu_count() or 1) // 2 - 1))


@dataclasses.dataclass
class Job:
    """One finished job: when it ran in its worker (``time.perf_counter``) and its compiles."""

    started: float = 0.0
    ended: float = 0.0
    compile: compile_time.CompileStats = dataclasses.field(
        default_factory=compile_time.CompileStats)

    @property
    def seconds(self) -> float:
        return self.ended - self.started

    def to_dict(self) -> dict:
        """``wall_s`` and the ``compile_time.CompileStats`` fields."""
        return {"wall_s": round(self.seconds, 3), **self.compile.to_dict()}


def summary(jobs: Mapping[str, Job]) -> dict:
    """``{name: Job.to_dict(), ..., "total": ...}``: the total sums the number fields, and its
    ``wall_s`` is the span from the first job's start to the last one's end (jobs overlap)."""
    out = {k: j.to_dict() for k, j in jobs.items()}
    if jobs:
        total = compile_time.totals(out.values())
        total["wall_s"] = round(max(j.ended for j in jobs.values())
                                - min(j.started for j in jobs.values()), 3)
        out["total"] = total
    return out


class Pool:
    """Named compile jobs on ``workers`` threads (default ``default_workers()``; 0: none, the
    pool then does nothing); see the module docstring. ``report``: called with one line as
    each job finishes (from its worker). A job's exception is raised by ``wait`` (a failed job
    fails its caller, though compiling ahead only saves time: it is a bug to find). Closing
    drops the jobs not yet started and waits for the running ones; leaving the ``with`` on an
    exception does not wait for them (the error is reported at once; the interpreter still
    joins them at exit)."""

    def __init__(self, workers: int | None = None, report: Callable[[str], None] | None = None):
        workers = default_workers() if workers is None else workers
        if workers < 0:
            raise ValueError(f"workers must be >= 0, got {workers}")
        self._exec = ThreadPoolExecutor(workers, thread_name_prefix="compile-ahead") \
            if workers else None
        self._futures: dict[str, Future] = {}
        self._done: dict[str, Job] = {}
        self._report = report  # called with one line per finished job, from its worker

    @property
    def stats(self) -> dict[str, Job]:
        """The finished jobs, in the order submitted."""
        return {n: self._done[n] for n in self._futures if n in self._done}

    def submit(self, name: str, job: Callable[[], object]) -> None:
        """Queue ``job`` as ``name``; with 0 workers nothing is queued (each program then
        compiles at its first call, as without a pool)."""
        if name in self._futures:
            raise ValueError(f"a job named {name!r} was already submitted")
        if self._exec is None:
            return

        def run():
            t0 = time.perf_counter()
            with compile_time.measure(this_thread=True) as c:
                job()
            job_ = self._done[name] = Job(t0, time.perf_counter(), c)
            if self._report is not None:
                self._report(f"compiled ahead: {name} in {job_.seconds:.1f} s ({c.seconds:.1f} s "
                             f"compiling, {c.programs} programs)")

        self._futures[name] = self._exec.submit(run)

    def submit_all(self, jobs: Mapping[str, Callable[[], object] | None]) -> None:
        """``submit`` each named job, in order; None stands for no job (nothing to compile)."""
        for name, job in jobs.items():
            if job is not None:
                self.submit(name, job)

    def __contains__(self, name: str) -> bool:
        return name in self._futures

    def wait(self, name: str, missing_ok: bool = False) -> Job | None:
        """Blocks until job ``name`` has finished; returns its ``Job`` (raises its error).
        A name never submitted raises ``KeyError``, or with ``missing_ok`` returns None."""
        if name not in self._futures:
            if missing_ok:
                return None
            raise KeyError(f"no job named {name!r}; submitted: {sorted(self._futures)}")
        self._futures[name].result()
        return self._done[name]

    def close(self, wait: bool = True) -> None:
        if self._exec is not None:
            self._exec.shutdown(wait=wait, cancel_futures=True)

    def __enter__(self) -> Pool:
        return self

    def __exit__(self, exc_type, *_) -> None:
        self.close(wait=exc_type is None)
