"""compile_time.measure on tiny programs: a new program, the in-memory cache, the persistent
cache (conftest.py's directory)."""
import jax
import jax.numpy as jnp

from fsrnn_jax import compile_time


def test_counts_a_new_program_and_not_an_in_memory_hit():
    f = jax.jit(lambda x: jnp.sin(x) * 3.0 + 1.0)
    x = jnp.arange(7.0)
    with compile_time.measure() as first:
        f(x).block_until_ready()
    assert first.programs == 1 and first.seconds > 0 and first.lowering_seconds > 0
    d = first.to_dict()
    assert d["names"] == {"jit(<lambda>)": 1} and "durations" not in d
    assert d["name_seconds"] == {"jit(<lambda>)": round(first.seconds, 3)}
    with compile_time.measure() as again:
        f(x).block_until_ready()
    assert again == compile_time.CompileStats()


def test_nested_blocks_both_count_and_the_listeners_go():
    f = jax.jit(lambda x: jnp.cos(x) - 2.0)
    x5, x6, x9 = jnp.ones(5), jnp.ones(6), jnp.ones(9)   # made outside: no programs of theirs
    with compile_time.measure() as outer:
        with compile_time.measure() as inner:
            f(x5).block_until_ready()
        f(x6).block_until_ready()                 # another shape: another program
    assert (inner.programs, outer.programs) == (1, 2)
    assert outer.seconds >= inner.seconds > 0
    # per name: both programs of f summed; totals leave the per-name dicts out
    assert outer.to_dict()["name_seconds"] == {"jit(<lambda>)": round(outer.seconds, 3)}
    assert compile_time.totals([inner.to_dict(), outer.to_dict()])["programs"] == 3
    assert set(compile_time.totals([inner.to_dict()])) == {
        "seconds", "programs", "cache_hits", "cache_writes", "lowering_seconds"}
    f(x9).block_until_ready()
    assert outer.programs == 2                    # closed blocks count nothing more


def test_a_persistent_cache_hit_is_a_program_and_a_hit():
    g = lambda x: jnp.tanh(x) @ jnp.tanh(x).T + 0.25  # noqa: E731
    x = jnp.ones((3, 4))
    key = "jax_persistent_cache_min_compile_time_secs"
    old = getattr(jax.config, key)
    jax.config.update(key, 0.0)  # a tiny program is written too
    try:
        with compile_time.measure() as first:      # compiled and written, or read if there
            jax.jit(g)(x).block_until_ready()
        jax.clear_caches()
        with compile_time.measure() as hit:
            jax.jit(g)(x).block_until_ready()
    finally:
        jax.config.update(key, old)
    assert first.programs == 1 and first.cache_hits + first.cache_writes == 1
    assert (hit.programs, hit.cache_hits, hit.cache_writes) == (1, 1, 0)
