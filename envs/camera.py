"""A fixed pinhole camera rendered inside jit by ray casting (`mjx.ray`, vmapped over pixels).

The image is a pure function of (model, data): one ray per pixel finds the nearest geom; the
pixel takes that geom's colour (material rgba if it has a material, else geom rgba), shaded by

* a Lambert term from surface normals estimated by finite differences of the hit points (cheap,
  needs no per-geom normal code; at silhouettes the one-sided difference with the smaller depth
  jump is used so edges stay clean),
* a procedural checkerboard on the floor plane (a depth cue for the arm's height),
* linear depth fog towards the background colour.

Misses get the background colour. Everything is jnp/np, so it runs under jit and vmap on CPU
and GPU. Cost is one ray per pixel against every visible geom: keep the scene's geom count small.

The renderer is two halves: `cast` (rays -> per-pixel hit distance and geom id) and `shade`
(a pure function of those hits -> uint8 image). `cast` can test a subset of bodies: geoms that
cannot move within an episode (welded to the world or to a mocap body, whose placement is set
at reset; `static_bodies`) are cast once per episode, and each step casts only the moving ones
and keeps the nearer hit (`merge_hits`); the image is the same as one cast against all geoms.
`cast_mujoco` casts the same rays with MuJoCo C's `mj_multiRay`, so a MuJoCo C simulation gets
the same image through the same `shade` (used by the benchmark's reference loop; equality
tested in tests/test_bench.py).

`CameraConfig.caster` picks how `cast` finds the hits: "mjx" (one `mjx.ray` per pixel) or
"primitives" (envs/raycast.py: all pixels against the scene's plane, sphere, capsule and box
geoms as dense arithmetic; the same geoms and distances, within float32 rounding, and faster;
tests/test_raycast.py), which picks each ray's nearest geom by two reductions over the geoms;
"primitives_argmin" and "primitives_fold" are the same caster picking it by one reduction over
(distance, rank) pairs or in one elementwise pass, and "primitives_kernel" the pass as one
Pallas kernel (`raycast.NEAREST`; the same geoms, other programs).

`CameraConfig.shader` picks how `shade_hits` turns one or more casts into the image: "xla"
(`merge_hits`, then `shade` on whole frames, the neighbours by shifting) or "kernel" (both in
one Pallas kernel, Triton on a GPU and Pallas's interpreter on the CPU, each pixel's neighbours
read by index: the merged hits, points and normals are never stored). Both run the same
per-pixel formulas (`_shade_pixels`); images equal within 1 pixel value (float32 rounding).
"""
from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.experimental import pallas as pl
from mujoco import mjx

from envs import raycast

# the primitives casters' ways of picking each ray's nearest geom (`raycast.NEAREST`)
NEAREST_OF = {"primitives": "reduce", "primitives_argmin": "argmin", "primitives_fold": "fold",
              "primitives_kernel": "fold_kernel"}
CASTERS: tuple[str, ...] = ("mjx", *NEAREST_OF)
# how `shade_hits` turns the hits into the image (module docstring)
SHADERS: tuple[str, ...] = ("xla", "kernel")


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Pinhole camera and shading parameters (lengths in metres, colours in [0, 1])."""

    height: int = 64
    width: int = 64
    # Above, behind and to the hinge side of the robot (the arm is seen in profile), looking at
    # the door: the whole frame is in view, and swings (x motion of the free edge) and slides
    # (y motion) both move the panel and handle across the image.
    pos: tuple[float, float, float] = (-0.45, -0.65, 0.95)
    lookat: tuple[float, float, float] = (0.42, -0.17, 0.33)
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fovy_deg: float = 50.0
    background: tuple[float, float, float] = (0.80, 0.86, 0.93)
    light_dir: tuple[float, float, float] = (-0.4, -0.6, 1.0)  # towards the light
    ambient: float = 0.35
    fog_near: float = 1.0
    fog_far: float = 3.5
    checker_size: float = 0.1  # floor checker period / 2; 0 disables
    checker_contrast: float = 0.12
    caster: str = "mjx"  # how `cast` finds the hits, one of CASTERS (module docstring)
    shader: str = "xla"  # how `shade_hits` shades them, one of SHADERS (module docstring)
    # the kernels' (items per program, warps): rays of caster "primitives_kernel", pixels of
    # shader "kernel" (both swept on a GPU, performance log entries 38 and 41)
    cast_block: tuple[int, int] = raycast.KERNEL_BLOCK
    shade_block: tuple[int, int] = (256, 4)

    def __post_init__(self):
        if self.caster not in CASTERS:
            raise ValueError(f"CameraConfig.caster must be one of {CASTERS}, got "
                             f"{self.caster!r}")
        if self.shader not in SHADERS:
            raise ValueError(f"CameraConfig.shader must be one of {SHADERS}, got "
                             f"{self.shader!r}")
        for name in ("cast_block", "shade_block"):  # as tuples: the config stays hashable
            object.__setattr__(self, name, raycast.check_block(getattr(self, name),
                                                               f"CameraConfig.{name}"))


def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@functools.lru_cache(maxsize=16)
def ray_directions(cfg: CameraConfig) -> np.ndarray:
    """Unit world-frame ray directions, row-major from the top-left pixel. Shape [H, W, 3]."""
    pos, lookat, up = (np.asarray(x, np.float64) for x in (cfg.pos, cfg.lookat, cfg.up))
    fwd = _normalize(lookat - pos)
    right = _normalize(np.cross(fwd, up))
    true_up = np.cross(right, fwd)
    half_h = np.tan(np.deg2rad(cfg.fovy_deg) / 2)
    half_w = half_h * cfg.width / cfg.height
    # Pixel centres in normalised image coordinates.
    u = (np.arange(cfg.width) + 0.5) / cfg.width * 2 - 1
    v = 1 - (np.arange(cfg.height) + 0.5) / cfg.height * 2
    uu, vv = np.meshgrid(u * half_w, v * half_h)
    dirs = fwd + uu[..., None] * right + vv[..., None] * true_up
    return _normalize(dirs).astype(np.float32)


def _geom_colors(m: mjx.Model) -> np.ndarray:
    """Per-geom RGB [ngeom, 3]: material colour when the geom has one, else geom rgba."""
    matid = np.asarray(m.geom_matid)
    geom_rgb = np.asarray(m.geom_rgba)[:, :3]
    mat_rgb = np.asarray(m.mat_rgba)[:, :3] if m.nmat else np.zeros((1, 3))
    return np.where((matid >= 0)[:, None], mat_rgb[np.maximum(matid, 0)], geom_rgb)


# a miss's depth: far away, so that it never wins the one-sided difference test
_MISS_DEPTH = 1e3


def _one_sided(p, p_next, p_prev, depth, depth_next, depth_prev, first, last) -> tuple:
    """Per pixel the forward or backward difference of hit points along one image axis, the
    one whose depth jump is smaller (no smearing across silhouettes); at the image's first and
    last pixel the inward one, the only one there. Points are 3-tuples of components; every
    argument is an array of one shape (or broadcasts to it). Returns the difference's
    components."""
    fwd_d, bwd_d = jnp.abs(depth_next - depth), jnp.abs(depth - depth_prev)
    use_fwd = ((fwd_d <= bwd_d) | first) & ~last
    return tuple(jnp.where(use_fwd, n - c, c - b) for c, n, b in zip(p, p_next, p_prev,
                                                                        strict=True))


def _components(x: jax.Array) -> tuple[jax.Array, ...]:
    """x [..., k] -> its k components [...]."""
    return tuple(x[..., k] for k in range(x.shape[-1]))


def _one_sided_diff(p: jax.Array, depth: jax.Array, axis: int) -> tuple[jax.Array, ...]:
    """`_one_sided` along an image axis of whole frames, the neighbours by shifting.

    p: [H, W, 3], depth: [H, W]. Returns the difference's components, [H, W] each.

    The points themselves are shifted: building the neighbours' points from shifted depths and
    ray directions gives the same bits, faster on a CPU but slower on a GPU (performance log,
    entry 32).
    """
    def shift(x, k):
        return jnp.roll(x, k, axis=axis)

    n = p.shape[axis]
    shape = [1, 1]
    shape[axis] = n
    idx = jnp.arange(n).reshape(shape)
    return _one_sided(_components(p), _components(shift(p, -1)), _components(shift(p, 1)),
                      depth, shift(depth, -1), shift(depth, 1), idx == 0, idx == n - 1)


def _round_half_even(x: jax.Array) -> jax.Array:
    """`jnp.round` (halves to even) from floor, for the shading kernel, which has no round:
    x - floor(x) is exact for x >= 0 (the shading's values; on (-1, 0) only the sign of a zero
    result can differ, which the uint8 conversion removes)."""
    r = jnp.floor(x)
    frac = x - r
    odd = r - 2.0 * jnp.floor(0.5 * r)
    return r + jnp.where((frac > 0.5) | ((frac == 0.5) & (odd == 1.0)), 1.0, 0.0)


def _on_planes(gid: jax.Array, planes: np.ndarray) -> jax.Array:
    """Whether each pixel's geom is one of the (static) `planes`."""
    on = jnp.zeros(gid.shape, bool)
    for p in np.asarray(planes).tolist():
        on = on | (gid == p)
    return on


def _shade_pixels(p, du, dv, d, depth, hit, rgb, on_plane, cfg: CameraConfig) -> tuple:
    """The pixels' colour from their hit points, the points' differences along the image's
    columns and rows, ray directions, depths, whether hit, their geoms' RGB and whether those
    are planes (module docstring): the uint8 channels. Vectors are 3-tuples of components, all
    arrays of one shape; shared by `shade` and the shading kernel."""
    normal = (du[1] * dv[2] - du[2] * dv[1], du[2] * dv[0] - du[0] * dv[2],
              du[0] * dv[1] - du[1] * dv[0])
    norm = jnp.sqrt(normal[0] * normal[0] + normal[1] * normal[1] + normal[2] * normal[2])
    normal = tuple(c / (norm + 1e-12) for c in normal)
    # Face the camera (the sign of the cross product depends on the image axes).
    away = normal[0] * d[0] + normal[1] * d[1] + normal[2] * d[2] > 0
    normal = tuple(jnp.where(away, -c, c) for c in normal)

    light = _normalize(np.asarray(cfg.light_dir, np.float64)).astype(np.float32)
    lambert = jnp.clip(normal[0] * light[0] + normal[1] * light[1] + normal[2] * light[2],
                       0.0, 1.0)
    shading = cfg.ambient + (1.0 - cfg.ambient) * lambert
    rgb = tuple(c * shading for c in rgb)

    if cfg.checker_size > 0:
        cell = jnp.floor(p[0] / cfg.checker_size) + jnp.floor(p[1] / cfg.checker_size)
        sign = jnp.where(jnp.mod(cell, 2) == 0, 1.0, -1.0)
        checker = 1.0 + jnp.where(on_plane, sign * cfg.checker_contrast, 0.0)
        rgb = tuple(c * checker for c in rgb)

    fog = jnp.clip((depth - cfg.fog_near) / (cfg.fog_far - cfg.fog_near), 0.0, 1.0)
    background = np.asarray(cfg.background, np.float32)
    rgb = tuple(jnp.where(hit, c * (1 - fog) + b * fog, b)
                for c, b in zip(rgb, background, strict=True))
    return tuple(jnp.clip(_round_half_even(c * 255.0), 0, 255).astype(jnp.uint8) for c in rgb)


def geom_colors(m) -> np.ndarray:
    """Per-geom RGB [ngeom, 3] (float32) of an mjx.Model or a mujoco.MjModel."""
    return _geom_colors(m).astype(np.float32)


def plane_geoms(m) -> np.ndarray:
    """Ids of the plane geoms (checkerboarded), int32 [n_planes], of an mjx or C model."""
    return np.nonzero(np.asarray(m.geom_type) == mujoco.mjtGeom.mjGEOM_PLANE)[0].astype(np.int32)


def static_bodies(m) -> np.ndarray:
    """Ids of the bodies whose geoms do not move within an episode: welded to the world or
    to a mocap body (placed at reset, then fixed). int32 [n], of an mjx or C model."""
    weld = np.asarray(m.body_weldid)
    mocap = np.asarray(m.body_mocapid)
    return np.nonzero((weld == 0) | (mocap[weld] >= 0))[0].astype(np.int32)


def moving_bodies(m) -> np.ndarray:
    """The complement of `static_bodies`: int32 [n]."""
    return np.setdiff1d(np.arange(m.nbody), static_bodies(m)).astype(np.int32)


def _hide_plane_sizes(m: mjx.Model, bodies: np.ndarray | None) -> mjx.Model:
    """The model with its tested plane geoms' sizes behind an optimization barrier.

    An infinite plane (size 0 0) makes mjx's in-rectangle test, ``all((size <= 0) | ...)``, a
    compile-time constant; broadcast to the batch ([..., H*W, n_planes, 2]) its reduction is
    constant-folded by XLA at compile time (tens of seconds at evaluation batch sizes). The
    barrier is an identity, so the test's value (true) and the image are unchanged; casts that
    test no plane keep their constant sizes.
    """
    planes = plane_geoms(m)
    if bodies is not None:
        planes = planes[np.isin(np.asarray(m.geom_bodyid)[planes], np.asarray(bodies))]
    if not planes.size:
        return m
    size = m.geom_size.at[planes].set(jax.lax.optimization_barrier(m.geom_size[planes]))
    return m.replace(geom_size=size)


def cast(m: mjx.Model, d: mjx.Data, cfg: CameraConfig = CameraConfig(),
         bodies: np.ndarray | None = None) -> tuple[jax.Array, jax.Array]:
    """The ray-cast half of `render`: every pixel's ray by `cfg.caster`, one `mjx.ray` per
    pixel (vmapped) or `raycast.cast` over all pixels at once.

    bodies: optional static int array; only geoms of these bodies are tested (the ray cost is
    per geom tested, so casting the episode-static bodies once per episode saves their share).
    Returns (dist float32 [H, W], -1 where nothing is hit; geomid int32 [H, W], -1 on a miss),
    the same convention as MuJoCo C's `mj_multiRay` (see `cast_mujoco`).

    The rays' changes of frame run in full float32 whatever the matmul precision in force
    (fsrnn_jax/precision.py): at TF32, a GPU's default, each ray direction is rounded to 10
    mantissa bits, a hit point moves by about a millimetre and `shade`'s finite-difference
    normals, checkerboard and silhouettes with it; and since XLA lowers these small products
    to different kernels in a batched and an unbatched program, the same state rendered in
    each differed (a TF32 emulation on the CPU: 10% of a 16x16 frame's values, a few pixels by
    up to 133). They are 3x3 rotations: tensor cores have nothing to speed up.
    """
    with jax.default_matmul_precision("highest"):
        return _cast(m, d, cfg, bodies)


def _cast(m: mjx.Model, d: mjx.Data, cfg: CameraConfig, bodies: np.ndarray | None
          ) -> tuple[jax.Array, jax.Array]:
    dirs = jnp.asarray(ray_directions(cfg))  # [H, W, 3]
    origin = jnp.asarray(cfg.pos, jnp.float32)
    if cfg.caster in NEAREST_OF:
        dist, gid = raycast.cast(raycast.primitives(m, bodies), d.geom_xpos, d.geom_xmat,
                                 origin, dirs.reshape(-1, 3), NEAREST_OF[cfg.caster],
                                 cfg.cast_block)
        return dist.reshape(cfg.height, cfg.width), gid.reshape(cfg.height, cfg.width)
    exclude = [-1] if bodies is None else [int(b) for b in np.setdiff1d(
        np.arange(m.nbody), np.asarray(bodies))]
    m = _hide_plane_sizes(m, bodies)
    dist, gid = jax.vmap(lambda v: mjx.ray(m, d, origin, v, bodyexclude=exclude))(
        dirs.reshape(-1, 3))
    return dist.reshape(cfg.height, cfg.width), gid.reshape(cfg.height, cfg.width)


def merge_hits(a: tuple[jax.Array, jax.Array], b: tuple[jax.Array, jax.Array]
               ) -> tuple[jax.Array, jax.Array]:
    """Per pixel the nearer of two casts over disjoint geom sets ((dist, geomid) [H, W] each,
    -1 on a miss): the cast over their union."""
    (da, ga), (db, gb) = a, b
    take_b = (gb >= 0) & ((ga < 0) | (db < da))
    return jnp.where(take_b, db, da), jnp.where(take_b, gb, ga)


def cast_mujoco(mj_model: mujoco.MjModel, mj_data: mujoco.MjData,
                cfg: CameraConfig = CameraConfig()) -> tuple[np.ndarray, np.ndarray]:
    """`cast` for MuJoCo C: the same rays through `mujoco.mj_multiRay` (float64, host).

    `mj_data` needs current kinematics (e.g. after `mj_forward` / `mj_kinematics`).
    Returns (dist float64 [H, W], -1 on a miss; geomid int32 [H, W], -1 on a miss).
    """
    dirs = ray_directions(cfg).reshape(-1, 3).astype(np.float64)
    n = dirs.shape[0]
    geomid = np.empty(n, np.int32)
    dist = np.empty(n, np.float64)
    mujoco.mj_multiRay(mj_model, mj_data, np.asarray(cfg.pos, np.float64), dirs.ravel(), None,
                       1, -1, geomid, dist, None, n, mujoco.mjMAXVAL)
    return dist.reshape(cfg.height, cfg.width), geomid.reshape(cfg.height, cfg.width)


def shade(dist: jax.Array, geomid: jax.Array, colors: jax.Array, planes: np.ndarray,
          cfg: CameraConfig = CameraConfig()) -> jax.Array:
    """The shading half of `render`, a pure function of one frame's ray hits.

    Args:
      dist: float [H, W] hit distance along each pixel's ray, -1 (or any value) on a miss.
      geomid: int [H, W] geom hit, -1 on a miss.
      colors: float [ngeom, 3] per-geom RGB in [0, 1] (`geom_colors`).
      planes: int [n] ids of plane geoms (`plane_geoms`; static, numpy).
      cfg: the camera (static).
    Returns:
      uint8 image [H, W, 3].
    """
    dirs = jnp.asarray(ray_directions(cfg))  # [H, W, 3]
    origin = jnp.asarray(cfg.pos, jnp.float32)
    dist = jnp.asarray(dist, jnp.float32)
    gid = jnp.asarray(geomid, jnp.int32)
    hit = gid >= 0

    depth = jnp.where(hit, dist, _MISS_DEPTH)
    points = origin + dirs * depth[..., None]  # [H, W, 3]
    du = _one_sided_diff(points, depth, axis=1)
    dv = _one_sided_diff(points, depth, axis=0)
    rgb = _components(jnp.asarray(colors, jnp.float32)[jnp.maximum(gid, 0)])
    return jnp.stack(_shade_pixels(_components(points), du, dv, _components(dirs), depth, hit,
                                   rgb, _on_planes(gid, planes), cfg), axis=-1)


def _shade_kernel(hits: Sequence[tuple[jax.Array, jax.Array]], colors: jax.Array,
                  planes: np.ndarray, cfg: CameraConfig) -> jax.Array:
    """`shade` of the merged `hits` as one Pallas kernel: each program shades a block of
    pixels, reading every hit set at each pixel and its four neighbours by index (the merge
    done per read), so the merged hits, points and normals are never stored. On the CPU it runs
    in Pallas's interpreter (the same body, for the tests). uint8 [H, W, 3]."""
    H, W = cfg.height, cfg.width
    n = H * W
    n_pad = raycast.pow2(n)  # every input a power of two, as the cast kernel's
    pixels, warps = cfg.shade_block
    block = min(pixels, n_pad)
    flat = []
    for dist, gid in hits:
        flat += [jnp.pad(jnp.asarray(dist, jnp.float32).reshape(-1), (0, n_pad - n)),
                 jnp.pad(jnp.asarray(gid, jnp.int32).reshape(-1), (0, n_pad - n),
                         constant_values=-1)]
    dirs = np.zeros((4, n_pad), np.float32)  # [4 * n_pad]: component k of pixel i at k n_pad + i
    dirs[:3, :n] = ray_directions(cfg).reshape(-1, 3).T
    rgb = jnp.asarray(colors, jnp.float32).reshape(-1)  # geom g's channel c at 3 g + c
    rgb = jnp.pad(rgb, (0, raycast.pow2(rgb.size) - rgb.size))
    origin = np.asarray(cfg.pos, np.float32)

    def body(*refs):
        hit_refs, (dirs_ref, rgb_ref), out_refs = refs[:len(flat)], refs[len(flat):-3], refs[-3:]
        pix = pl.program_id(0) * block + jnp.arange(block, dtype=jnp.int32)
        row, col = pix // W, pix % W

        def at(idx):  # the merged hit at pixels idx: (depth, geom, ray direction, point)
            dist, gid = functools.reduce(merge_hits, [
                (hit_refs[2 * j][idx], hit_refs[2 * j + 1][idx]) for j in range(len(hits))])
            depth = jnp.where(gid >= 0, dist, _MISS_DEPTH)
            d = tuple(dirs_ref[k * n_pad + idx] for k in range(3))
            return depth, gid, d, tuple(o + dk * depth for o, dk in zip(origin, d, strict=True))

        def step(ok, k):  # the neighbour k pixels on where it is in the frame, else the pixel;
            # clipped for the padding's pixels, whose right neighbour may be past the end (the
            # interpreter would not say so; a GPU would read out of bounds)
            return at(jnp.minimum(jnp.where(ok, pix + k, pix), n_pad - 1))

        depth, gid, d, p = at(pix)
        left, right = step(col > 0, -1), step(col < W - 1, 1)
        up, down = step(row > 0, -W), step(row < H - 1, W)
        du = _one_sided(p, right[3], left[3], depth, right[0], left[0], col == 0, col == W - 1)
        dv = _one_sided(p, down[3], up[3], depth, down[0], up[0], row == 0, row == H - 1)
        g = jnp.maximum(gid, 0)
        rgb = tuple(rgb_ref[3 * g + c] for c in range(3))
        out = _shade_pixels(p, du, dv, d, depth, gid >= 0, rgb, _on_planes(gid, planes), cfg)
        for ref, channel in zip(out_refs, out, strict=True):
            ref[...] = channel

    args = (*flat, jnp.asarray(dirs.reshape(-1)), rgb)
    channels = raycast.triton_call(
        body, args, grid=(n_pad // block,),
        in_specs=[pl.BlockSpec((x.size,), lambda i: (0,)) for x in args],
        out_specs=[pl.BlockSpec((block,), lambda i: (i,))] * 3,
        out_shape=[jax.ShapeDtypeStruct((n_pad,), jnp.uint8)] * 3,
        warps=warps, name="camera_shade")
    return jnp.stack([c[:n] for c in channels], axis=-1).reshape(H, W, 3)


def shade_hits(hits: Sequence[tuple[jax.Array, jax.Array]], colors: jax.Array,
               planes: np.ndarray, cfg: CameraConfig = CameraConfig()) -> jax.Array:
    """The image of the union of casts over disjoint geom sets, by `cfg.shader`: "xla" merges
    them (`merge_hits`) and calls `shade`; "kernel" does both in one Pallas kernel (Triton on a
    GPU), the same formulas (`_shade_pixels`), within float32 rounding.

    hits: (dist, geomid) [H, W] per cast, -1 on a miss; colors, planes, cfg: as `shade`'s.
    Returns uint8 [H, W, 3].
    """
    if not hits:
        raise ValueError("camera.shade_hits: no hits to shade (give at least one cast)")
    shapes = {tuple(np.shape(x)) for hit in hits for x in hit}
    if shapes != {(cfg.height, cfg.width)}:
        raise ValueError(f"camera.shade_hits: hits must be [H, W] = {(cfg.height, cfg.width)} "
                         f"each (the camera's), got shapes {sorted(shapes)}")
    if cfg.shader == "kernel":
        return _shade_kernel(hits, colors, planes, cfg)
    return shade(*functools.reduce(merge_hits, hits), colors, planes, cfg)


def render(m: mjx.Model, d: mjx.Data, cfg: CameraConfig = CameraConfig()) -> jax.Array:
    """Renders the scene from the fixed camera: `shade_hits([cast(m, d, cfg)], ...)`.

    Args:
      m: MJX model (static geometry and colours).
      d: MJX data with up-to-date kinematics (geom_xpos / geom_xmat), e.g. after
        `mjx.kinematics`.
      cfg: camera configuration (hashable, static).

    Returns:
      uint8 image [H, W, 3].
    """
    return shade_hits([cast(m, d, cfg)], geom_colors(m), plane_geoms(m), cfg)


def render_split(m: mjx.Model, d: mjx.Data, static_hits: tuple[jax.Array, jax.Array],
                 cfg: CameraConfig = CameraConfig()) -> jax.Array:
    """`render` with the episode-static geoms' hits given (``cast(m, d0, cfg,
    static_bodies(m))`` at reset): casts only the moving bodies. uint8 [H, W, 3]."""
    hits = [static_hits, cast(m, d, cfg, moving_bodies(m))]
    return shade_hits(hits, geom_colors(m), plane_geoms(m), cfg)
