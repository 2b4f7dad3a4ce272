"""fsrnn_jax.packing: a pytree packed into one buffer per dtype comes back bitwise."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsrnn_jax import packing


def _tree():
    k = jax.random.split(jax.random.PRNGKey(3), 4)
    return {"a": jax.random.normal(k[0], (3, 4)), "b": (jnp.arange(5, dtype=jnp.int32),
                                                         jnp.asarray(True)),
            "c": [jax.random.randint(k[1], (2, 2, 3), 0, 255).astype(jnp.uint8),
                  jax.random.normal(k[2], ()), jax.random.PRNGKey(7)],
            "d": jnp.zeros((0, 3))}  # an empty leaf keeps its shape


def test_roundtrip_is_bitwise_and_one_buffer_per_dtype():
    tree = _tree()
    spec = packing.pack_spec(tree)
    bufs = packing.pack(tree, spec)
    assert spec.dtypes == ("bool", "float32", "int32", "uint32", "uint8")
    assert [b.dtype.name for b in bufs] == list(spec.dtypes)
    assert [b.size for b in bufs] == list(spec.buffer_sizes) == [1, 12 + 1, 5, 2, 12]
    back = packing.unpack(bufs, spec)
    assert jax.tree_util.tree_structure(back) == jax.tree_util.tree_structure(tree)
    for x, y in zip(jax.tree_util.tree_leaves(tree), jax.tree_util.tree_leaves(back), strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_packed_step_under_jit_equals_the_plain_step():
    tree = _tree()
    spec = packing.pack_spec(tree)

    def step(t):  # touches every dtype
        return jax.tree_util.tree_map(
            lambda x: ~x if x.dtype == jnp.bool_ else x + jnp.ones((), x.dtype), t)

    plain = jax.jit(step)(tree)
    packed = jax.jit(lambda b: packing.pack(step(packing.unpack(b, spec)), spec))(
        packing.pack(tree, spec))
    for x, y in zip(jax.tree_util.tree_leaves(plain),
                    jax.tree_util.tree_leaves(packing.unpack(packed, spec)), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_mismatches_raise():
    tree = _tree()
    spec = packing.pack_spec(tree)
    with pytest.raises(ValueError, match="structure differs"):
        packing.pack({"a": tree["a"]}, spec)
    bad = dict(tree, a=tree["a"].astype(jnp.float16))
    with pytest.raises(ValueError, match="does not match"):
        packing.pack(bad, spec)
    with pytest.raises(ValueError, match="buffers for a spec"):
        packing.unpack(packing.pack(tree, spec)[:2], spec)
    with pytest.raises(ValueError, match="typed PRNG key"):
        packing.pack_spec({"k": jax.random.key(0)})
    with pytest.raises(ValueError, match="must be an array"):
        packing.pack_spec({"x": 1.0})
