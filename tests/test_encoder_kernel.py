"""fsrnn_jax.encoder_kernel through `cae.encode` (``CAEConfig.convs="kernel"``): the features
are XLA's (float32 within its rounding, bfloat16 within the dtype's), on frames whose sides and
channel counts are and are not powers of two (the kernel pads its blocks), and the gradient
through it is XLA's. On the CPU the kernel runs in Pallas's interpreter; the CUDA lowering is
tested in test_encoder_forms (form ``fused``)."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsrnn_jax import cae
from tests import tolerances


def frames(key, shape):
    return jax.random.randint(jax.random.PRNGKey(key), shape, 0, 256).astype(jnp.uint8)


@pytest.mark.parametrize("cfg", [
    cae.CAEConfig(image_size=16),  # every block whole (16 channels and up)
    cae.CAEConfig(image_size=24, channels=(16, 20)),  # 12x12 and 6x6 outputs, 20 channels
    cae.CAEConfig(image_size=16, feature_dim=4, channels=(8, 8))])  # fewer than 16 channels
def test_kernel_convolutions_give_xlas_features(cfg):
    images = frames(0, (2, 3, cfg.image_size, cfg.image_size, 3))  # lead dims kept
    params = cae.init_params(jax.random.PRNGKey(1), cfg)
    kern = dataclasses.replace(cfg, convs="kernel")
    with tolerances.full_float32():
        ref = np.asarray(cae.encode(params, cfg, images))
        got = np.asarray(cae.encode(params, kern, images))
        got_bf = np.asarray(cae.encode(params, dataclasses.replace(kern, dtype="bfloat16"),
                                       images))
    assert got.shape == (2, 3, cfg.feature_dim) and np.abs(ref).max() > 0.05
    np.testing.assert_allclose(got, ref, **tolerances.tol(atol=1e-5))
    assert 0 < np.abs(got_bf - ref).max() <= 0.02


def test_gradient_through_the_kernel_is_xlas():
    """`cae.train_step`'s loss differentiated with the kernel's convolutions: the same gradient
    as with XLA's (the kernel's is XLA's, taken at the same parameters)."""
    cfg = cae.CAEConfig(image_size=16, feature_dim=4, channels=(8, 16))
    images = frames(2, (4, 16, 16, 3))
    params = cae.init_params(jax.random.PRNGKey(3), cfg)
    with tolerances.full_float32():
        ref = jax.grad(cae.recon_loss)(params, cfg, images)
        got = jax.grad(cae.recon_loss)(params, dataclasses.replace(cfg, convs="kernel"), images)
    assert float(jnp.abs(ref["encoder"]["Conv_0"]["kernel"]).max()) > 0
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ref), strict=True):
        np.testing.assert_allclose(a, b, **tolerances.tol(atol=1e-6, rtol=1e-4))


def test_unknown_convolutions_are_refused():
    with pytest.raises(ValueError, match="convs 'winograd' must be one of"):
        cae.CAEConfig(convs="winograd")
