"""The CAE encoder's convolutions in one Pallas kernel: `benchmarks.encoder_forms`'s ``fused``.

`cae`'s encoder is L stride-2 4x4 SAME convolutions, each followed by a ReLU; for an even side
s the padding is one pixel each side and output pixel (oy, ox) reads input pixels
(2 oy + ky - 1, 2 ox + kx - 1), ky, kx in 0..3. Written as a matrix product per layer,

    y[q, o] = relu(b[o] + sum_r P[q, r] K[r, o]),   r = (4 ky + kx) C + ci,
    P[q, r] = x[2 oy + ky - 1, 2 ox + kx - 1, ci]   (0 outside the image),
    K[r, o] = kernel[ky, kx, ci, o]                 (the HWIO kernel reshaped to [16 C, O]),

with x the image / 255 for the first layer. XLA runs each layer as its own kernels (cuDNN's
convolution and layout conversions), writing every layer's output to memory and reading it
back (the bytes: BENCHMARKS.md, the encoder forms' table). Here one program per image runs
the L layers in turn: for a block of output pixels q and a chunk of rows r at a time it
gathers P by index from the layer's input (the uint8 image, or the previous layer's output)
and accumulates P K on tensor cores (float32 accumulation; float32 inputs are TF32 products
unless the matmul precision in force is "highest", as XLA's convolutions), adds the bias in
float32, applies the ReLU, rounds to the compute dtype and stores the block. A layer's output
is a scratch output that the same program reads back after a barrier, so that it can be read
from the cache, with no kernel launch, layout conversion or separate cast between the layers.
What it costs against XLA's: docs/performance_log.md, "The encoder's convolutions in one
kernel".

On the CPU the same body runs in Pallas's interpreter (`raycast.triton_call`), for the tests.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from envs import raycast


def convs(images, layers_params: list[dict], dt, block: int = 64, chunk: int = 64,
          warps: int = 4) -> jax.Array:
    """uint8 images [N, H, W, 3] -> the last convolution's activations [N, H_L W_L C_L] in
    ``dt``, pixel-major (row (y W_L + x) C_L + c, as `cae`'s flatten). ``layers_params``: each
    convolution's ``{'kernel' [4, 4, C, O], 'bias' [O]}`` (flax's). ``block`` output pixels and
    ``chunk`` rows of P per product, on ``warps`` warps. Blocks are powers of two (Triton's): a
    layer's output is stored as [pixels padded to whole blocks, channels padded to a power of
    two >= 16], so that every store is whole and in bounds; the padding is never read (the
    gathers are masked by position and channel)."""
    n, h, w, c = images.shape
    if h != w or h % 2 ** len(layers_params):
        raise ValueError(f"images must be square with sides divisible by "
                         f"{2 ** len(layers_params)}, got {h}x{w}")
    # float32 products as XLA's at the matmul precision in force: full float32 at "highest",
    # TF32 tensor cores otherwise (Triton's default)
    full = jax.config.jax_default_matmul_precision in ("highest", "float32")
    precision = jax.lax.Precision.HIGHEST if full else None
    layers, ins, side, chans, stride = [], [], h, c, c  # stride: input values per pixel
    for conv in layers_params:
        k, b = conv["kernel"], conv["bias"]
        o, rows, m = k.shape[-1], 16 * chans, (side // 2) ** 2
        kc, blk = min(chunk, raycast.pow2(rows)), min(block, raycast.pow2(m))
        rows_pad, o_pad, m_pad = -(-rows // kc) * kc, max(16, raycast.pow2(o)), -(-m // blk) * blk
        ins.append(jnp.pad(k.astype(dt).reshape(rows, o), ((0, rows_pad - rows), (0, o_pad - o))))
        ins.append(jnp.pad(b.astype(jnp.float32), (0, o_pad - o)))
        layers.append((side, chans, stride, kc, rows_pad, blk, m_pad, o_pad))
        side, chans, stride = side // 2, o, o_pad
    outs = [jax.ShapeDtypeStruct((n * m_pad * o_pad,), dt) for *_, m_pad, o_pad in layers]

    def body(x_ref, *refs, sync):
        w_refs, y_refs, img = refs[:2 * len(layers)], refs[2 * len(layers):], pl.program_id(0)
        src, size_in = x_ref, h * w * c  # size_in: input values per image
        for li, (s, ci, stride, kc, rows_pad, blk, m_pad, o_pad) in enumerate(layers):
            k_ref, b_ref, dst, so = w_refs[2 * li], w_refs[2 * li + 1], y_refs[li], s // 2
            col = jnp.arange(o_pad, dtype=jnp.int32)[None, :]
            for p0 in range(0, m_pad, blk):
                q = p0 + jnp.arange(blk, dtype=jnp.int32)
                oy, ox = (q // so)[:, None], (q % so)[:, None]
                acc = jnp.zeros((blk, o_pad), jnp.float32)
                for r0 in range(0, rows_pad, kc):
                    r = r0 + jnp.arange(kc, dtype=jnp.int32)
                    tap, cin = (r // ci)[None, :], (r % ci)[None, :]
                    iy, ix = 2 * oy + tap // 4 - 1, 2 * ox + tap % 4 - 1
                    ok = ((iy >= 0) & (iy < s) & (ix >= 0) & (ix < s) & (q < so * so)[:, None]
                          & (r < 16 * ci)[None, :])
                    # masked lanes read index 0 and drop the value (in bounds; no masked load)
                    at = jnp.where(ok, img * size_in + (iy * s + ix) * stride + cin, 0)
                    v = src[at].astype(jnp.float32)
                    v = jnp.where(ok, v / 255.0 if li == 0 else v, 0.0).astype(dt)  # as cae's
                    acc += pl_triton.dot(v, k_ref[pl.ds(r0, kc), :], precision=precision)
                y = jax.nn.relu(acc + b_ref[...][None, :]).astype(dt)
                dst[img * (m_pad * o_pad) + q[:, None] * o_pad + col] = y
            sync()  # this layer's output, written by all the program's threads, is read next
            src, size_in = dst, m_pad * o_pad

    args = (images.reshape(-1), *ins)
    y = raycast.triton_call(
        body, args, grid=(n,), in_specs=[pl.BlockSpec(a.shape, lambda i, r=a.ndim: (0,) * r)
                                         for a in args],
        out_specs=[pl.BlockSpec(o.shape, lambda i: (0,)) for o in outs], out_shape=outs,
        warps=warps, name="encoder_convs", synced=True)
    *_, m_pad, o_pad = layers[-1]
    return y[-1].reshape(n, m_pad, o_pad)[:, :side * side, :chans].reshape(n, -1)
