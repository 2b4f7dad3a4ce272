"""Rays from one origin against a scene's primitive geoms, as dense [geoms x rays] arithmetic.

The answer of `mjx.ray` for every ray of a pinhole camera: per ray the distance along the ray
(in units of |d|) to the nearest visible geom and that geom's id, -1 and -1 on a miss. Same
geom filter (a geom without a material and rgba alpha 0, or with a material of alpha 0, is not
seen), same tie-break (types in mjx's order plane, sphere, capsule, box; ids ascending within a
type; the first of equal distances wins). Only these four types are cast; `primitives` refuses a
cast set holding any other visible type (mjx.ray skips cylinders and casts ellipsoids and meshes).

Notation: origin o [3], directions d [N, 3]; geom g has position x_g [3], rotation R_g [3, 3]
(columns: its local axes in world coordinates) and sizes s_g [3]. Every ray shares o, so the
local origin p_g = R_g^T (o - x_g) is one vector per geom and only the local direction
v = R_g^T d is per ray (three products per local axis used). Quadratics a t^2 + 2 b t + c = 0
have roots t = (-b -+ sqrt(det)) / a, kept when det >= mjMINVAL and t >= 0; every division is
mjx's safe_div n / (den + mjMINVAL [den == 0]). For spheres and capsules det = b^2 - a c is
computed by Lagrange's identity as a r^2 - |p x v|^2: no large terms cancel, so grazing rays
keep their digits (mjx.ray's float32 b^2 - a c is off by up to ~1e-4 m there, this form by
~3e-6 against MuJoCo C's float64).

* plane: t = -p_z / v_z, a hit if v_z <= -mjMINVAL (the front face), t >= 0 and, where the size
  is finite, |p_xy + t v_xy| <= s_xy.
* sphere (radius r, world frame, q = o - x): a = d.d, b = d.q, det = a r^2 - |q x d|^2; the
  nearest root.
* capsule (radius r, half-length h): side a = v_x^2 + v_y^2, b = v_x p_x + v_y p_y,
  det = a r^2 - (p_x v_y - p_y v_x)^2, kept if |p_z + t v_z| <= h; caps: spheres at z = +-h with
  a = v.v, b = v.p -+ h v_z, det = a r^2 - |(p -+ h e_z) x v|^2, a root kept on its own half
  (p_z + t v_z >= h, or <= -h) when nearer than the best so far.
* box (half-sizes s): one face per axis k, sign sigma_k = sign(p_k) where |p_k| >= s_k (a ray
  from o can only enter there; the opposite face is its exit, farther) and sign(v_k) otherwise
  (o between the two planes: only the face ahead can be crossed);
  t_k = (sigma_k s_k - p_k) / v_k, a hit if t_k >= 0 and |p_j + t_k v_j| <= s_j for j != k; the
  box's distance is the least hit t_k. mjx tests all six faces; the three left out only ever add
  a farther hit, so the least is the same, from the same formula.

The nearest geom, in tie-break order, by one of `NEAREST`:

* "reduce": two reductions over the [geoms, rays] distances (rays minor: a per-geom row is one
  contiguous vector), the least distance, then the least rank among the geoms at that distance;
* "argmin": one reduction over (distance, rank) pairs, lexicographic: t is read once, so
  XLA may compute it inside the reduction rather than store it;
* "fold": one pass over the geoms in order keeping, per ray, the distance and id so far and
  replacing them where a geom is strictly nearer; each geom is tested apart, so no [geoms, rays]
  array is built. Elementwise; its two outputs pass an optimization barrier so that XLA stores
  them instead of recomputing the cast in each of their consumers (`camera.shade` reads every
  pixel's neighbours). Faster in a GPU's fused loop, far slower on a CPU (BENCHMARKS.md);
* "fold_kernel": the fold written as one Pallas kernel (Triton on a GPU, Pallas's interpreter on
  the CPU): XLA runs the fold as many kernels (per-geom setup among them), this is one launch
  whose programs each cast a block of rays against every geom, the geoms' poses read as
  scalars, skipping a geom when no ray of the block passes within its bounding radius
  (`bounding_radius`; a line's distance from the geom's centre, |q x d|^2 <= r^2 |d|^2: the
  block's rays then all miss it). The distance formulas are the same functions (`geom_t`), on
  scalars instead of per-type columns.

All four pick the same geoms (the same first of equal distances); the distances are the same
formulas, equal within float32 rounding (XLA may contract them differently in two programs).
"""
from __future__ import annotations

import dataclasses
import functools
import operator

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

_T = mujoco.mjtGeom
TYPES: tuple[int, ...] = (int(_T.mjGEOM_PLANE), int(_T.mjGEOM_SPHERE), int(_T.mjGEOM_CAPSULE),
                          int(_T.mjGEOM_BOX))  # mjx.ray's order, which decides its ties
_MINVAL = mujoco.mjMINVAL
# how `cast` picks a ray's geom
NEAREST: tuple[str, ...] = ("reduce", "argmin", "fold", "fold_kernel")


@dataclasses.dataclass(frozen=True)
class Primitives:
    """The geoms a cast tests, grouped by type in `TYPES` order (static, numpy).

    ids: per type int32 [n_type], ascending geom ids. sizes: per type float32 [n_type, 3].
    finite_planes: whether any plane has a finite size (then its extent is tested).
    """

    ids: tuple[np.ndarray, ...]
    sizes: tuple[np.ndarray, ...]
    finite_planes: bool


def visible_geoms(m) -> np.ndarray:
    """bool [ngeom]: the geoms mjx.ray can report (material alpha, else rgba alpha, nonzero).
    m: an mjx.Model with concrete fields, or a mujoco.MjModel."""
    matid = np.asarray(m.geom_matid)
    rgba_alpha = np.asarray(m.geom_rgba)[:, 3]
    mat_alpha = np.asarray(m.mat_rgba)[:, 3] if m.nmat else np.ones(1)
    own = (matid != -1) | (rgba_alpha != 0)
    return own & ((matid == -1) | (mat_alpha[np.maximum(matid, 0)] != 0))


def primitives(m, bodies: np.ndarray | None = None) -> Primitives:
    """The visible geoms of `bodies` (all bodies when None), grouped for `cast`.

    Raises ValueError naming the geoms whose type is not a plane, sphere, capsule or box.
    """
    gtype = np.asarray(m.geom_type)
    chosen = visible_geoms(m)
    if bodies is not None:
        chosen &= np.isin(np.asarray(m.geom_bodyid), np.asarray(bodies))
    bad = np.nonzero(chosen & ~np.isin(gtype, TYPES))[0]
    if bad.size:
        names = ", ".join(f"geom {g} ({_T(int(gtype[g])).name})" for g in bad)
        raise ValueError(f"raycast casts plane, sphere, capsule and box geoms only; got {names}")
    size = np.asarray(m.geom_size, np.float32)
    ids = tuple(np.nonzero(chosen & (gtype == t))[0].astype(np.int32) for t in TYPES)
    planes = ids[0]
    return Primitives(ids=ids, sizes=tuple(size[i] for i in ids),
                      finite_planes=bool((size[planes, :2] > 0).any()))


def _safe_div(num: jax.Array, den: jax.Array) -> jax.Array:
    return num / (den + _MINVAL * (den == 0))


def _roots(a: jax.Array, b: jax.Array, det: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Both roots of a t^2 + 2 b t + c = 0 given det = b^2 - a c, inf where missing or behind
    the origin."""
    root = jnp.sqrt(jnp.maximum(det, 0))
    t0, t1 = _safe_div(-b - root, a), _safe_div(-b + root, a)
    no = det < _MINVAL
    return jnp.where(no | (t0 < 0), jnp.inf, t0), jnp.where(no | (t1 < 0), jnp.inf, t1)


def _local_dir(R, d, axis: int):
    """v_axis = R[:, axis] . d: the local direction's component along one of the geom's axes."""
    return R[0][axis] * d[0] + R[1][axis] * d[1] + R[2][axis] * d[2]


# The per-geom distances below take every quantity as components that broadcast against the
# rays: R[i][j], p[k], q[k] and size[k] are [G, 1] columns in `cast` (G geoms of one type) or
# scalars in `fold_kernel` (one geom); d[k] is the rays' [N]. Each returns t [G, N] or [N],
# inf where the ray misses.

def plane_t(size, p, R, d, finite: bool):
    """The distance to planes (their front face; within their extent when `finite`)."""
    vz = _local_dir(R, d, 2)
    t = -_safe_div(p[2], vz)
    hit = (vz <= -_MINVAL) & (t >= 0)
    if finite:
        for k in (0, 1):
            hit &= (size[k] <= 0) | (jnp.abs(p[k] + t * _local_dir(R, d, k)) <= size[k])
    return jnp.where(hit, t, jnp.inf)


def _cross2(q, d):
    """|q x d|^2 (components)."""
    qx, qy, qz = q
    return (jnp.square(qy * d[2] - qz * d[1]) + jnp.square(qz * d[0] - qx * d[2])
            + jnp.square(qx * d[1] - qy * d[0]))


def sphere_t(size, q, d):
    """The distance to spheres (radius size[0]), in the world frame."""
    a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    b = q[0] * d[0] + q[1] * d[1] + q[2] * d[2]
    r = size[0]
    t0, t1 = _roots(a, b, a * (r * r) - _cross2(q, d))
    return jnp.where(jnp.isinf(t0), t1, t0)


def capsule_t(size, p, R, d):
    """The distance to capsules (radius size[0], half-length size[1]): side, then caps."""
    vx, vy, vz = (_local_dir(R, d, k) for k in range(3))
    px, py, pz = p
    r2, h = size[0] * size[0], size[1]  # not jnp.square: in the kernel these are constants,
    # multiplied at trace time (Triton's lowering takes no operation on constants alone)
    a = vx * vx + vy * vy
    b = vx * px + vy * py
    cross_z = px * vy - py * vx
    t0, t1 = _roots(a, b, a * r2 - jnp.square(cross_z))
    t = jnp.where(jnp.isinf(t0), t1, t0)
    t = jnp.where(jnp.abs(pz + t * vz) <= h, t, jnp.inf)
    vv = a + vz * vz
    for side in (1.0, -1.0):
        dz = pz - side * h  # the cap centre's offset, p - side h e_z
        cross2 = (jnp.square(py * vz - dz * vy) + jnp.square(dz * vx - px * vz)
                  + jnp.square(cross_z))
        t0, t1 = _roots(vv, b + vz * dz, vv * r2 - cross2)
        for root in (t0, t1):
            z = pz + root * vz
            on_half = z >= h if side > 0 else z <= -h
            t = jnp.where(on_half & (root < t), root, t)
    return t


def box_t(size, p, R, d):
    """The distance to boxes (half-sizes size): the one face per axis a ray can enter."""
    v = [_local_dir(R, d, k) for k in range(3)]
    best = None
    for k in range(3):
        pk, sk = p[k], size[k]
        toward = jnp.where(pk >= 0, sk - pk, -sk - pk)  # numerator of the face facing o
        ahead = jnp.where(v[k] >= 0, sk - pk, -sk - pk)  # ... of the face ahead of the ray
        t = _safe_div(jnp.where(jnp.abs(pk) >= sk, toward, ahead), v[k])
        hit = t >= 0
        for j in (0, 1, 2):
            if j != k:
                hit &= jnp.abs(p[j] + t * v[j]) <= size[j]
        t = jnp.where(hit, t, jnp.inf)
        best = t if best is None else jnp.minimum(best, t)
    return best


def _columns(x: jax.Array) -> tuple[jax.Array, ...]:
    """x [G, 3] -> its three [G, 1] columns."""
    return tuple(x[:, k, None] for k in range(3))


def geom_t(gtype: int, size, q, p, R, d, finite_planes: bool):
    """The distance to one group of geoms of type `gtype` (components as above)."""
    if gtype == TYPES[0]:
        return plane_t(size, p, R, d, finite_planes)
    if gtype == TYPES[1]:
        return sphere_t(size, q, d)
    if gtype == TYPES[2]:
        return capsule_t(size, p, R, d)
    return box_t(size, p, R, d)


def _local_origins(ids: np.ndarray, geom_xpos: jax.Array, geom_xmat: jax.Array,
                   origin: jax.Array):
    """The rotations R [G, 3, 3], q = o - x [G, 3] and p = R^T q [G, 3] of geoms `ids`."""
    xmat = jnp.asarray(geom_xmat, jnp.float32)[ids]
    q = origin - jnp.asarray(geom_xpos, jnp.float32)[ids]
    # R^T q as multiply-adds: a dot would be a kernel of its own per group (XLA fuses no dot
    # into the elementwise cast)
    p = xmat[:, 0] * q[:, 0, None] + xmat[:, 1] * q[:, 1, None] + xmat[:, 2] * q[:, 2, None]
    return xmat, q, p


def _fold_in(best: tuple[jax.Array, jax.Array], t: jax.Array, gid: int
             ) -> tuple[jax.Array, jax.Array]:
    """The (distance, id) so far with one more geom's distances `t`: it replaces them only where
    strictly nearer, so the first of equal distances stays."""
    nearer = t < best[0]
    return jnp.where(nearer, t, best[0]), jnp.where(nearer, gid, best[1])


def _misses(best: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array]:
    """A fold's (distance, id) with -1 and -1 where every distance was inf."""
    miss = jnp.isinf(best[0])
    return jnp.where(miss, -1.0, best[0]), jnp.where(miss, -1, best[1])


def _fold(ts: list, ids: np.ndarray) -> tuple[jax.Array, jax.Array]:
    """Per ray the nearest of the distances ``ts`` (one per geom, in tie-break order, inf on a
    miss) and its id. (dist, id), -1 and -1 on a miss."""
    best = ts[0], jnp.full(ts[0].shape, ids[0], jnp.int32)
    for t, gid in zip(ts[1:], ids[1:], strict=True):
        best = _fold_in(best, t, gid)
    return _misses(best)


def bounding_radius(gtype: int, size) -> float:
    """The radius of a sphere about a geom's centre that holds the geom (inf for a plane):
    a sphere's radius, a capsule's radius plus half-length, a box's half-diagonal."""
    size = np.asarray(size, np.float64)
    if gtype == TYPES[0]:
        return np.inf
    if gtype == TYPES[1]:
        return float(size[0])
    if gtype == TYPES[2]:
        return float(size[0] + size[1])
    if gtype == TYPES[3]:
        return float(np.linalg.norm(size))
    raise ValueError(f"raycast.bounding_radius: geom type {gtype} is not one of {TYPES}")


def _passes_near(q, d, radius: float) -> jax.Array:
    """Whether any of the rays d (components [N]) from o passes within `radius` of a geom's
    centre (q = o - x, scalars): |q x d|^2 <= r^2 |d|^2 for some ray, the line's distance, so
    a geom of that bounding radius that no ray passes near is hit by none. The radius is
    widened by 1e-3 relative and 1e-6 m, over float32 rounding: the test may only err towards
    casting."""
    r2 = np.float32((radius * (1 + 1e-3) + 1e-6) ** 2)
    return jnp.min(_cross2(q, d) - r2 * (d[0] * d[0] + d[1] * d[1] + d[2] * d[2])) <= 0


# The fold kernel's (rays per program, warps), powers of two as Triton's blocks: chosen
# together by a sweep on a GPU (performance log, entry 38; `benchmarks.kernel_blocks`)
KERNEL_BLOCK: tuple[int, int] = (256, 4)


def check_block(block, name: str) -> tuple[int, int]:
    """A kernel's (items per program, warps) as ints, or a one-line ValueError: two integers
    (numpy's too; no bool or float), both powers of two, at most 32 warps."""
    def integer(b):
        if isinstance(b, bool | np.bool_):
            raise TypeError
        return operator.index(b)

    try:
        if not isinstance(block, tuple | list) or len(block) != 2:
            raise TypeError
        out = tuple(integer(b) for b in block)
    except TypeError:
        out = None
    if out is None or not all(b >= 1 and pow2(b) == b for b in out) or out[1] > 32:
        raise ValueError(f"{name} must be (items per program, warps), powers of two with at "
                         f"most 32 warps, got {block!r}")
    return out


def triton_call(body, args: tuple, *, grid, in_specs, out_specs, out_shape, warps: int,
                name: str, synced: bool = False):
    """``pl.pallas_call(body, ...)(*args)``: a Triton kernel on ``warps`` warps in a program
    lowered for CUDA, Pallas's interpreter (the same body, for the tests) in one lowered for
    the CPU; chosen by the platform the program is lowered for, not the default backend. (JAX
    deprecates Pallas's Triton backend for Mosaic GPU, and warns when lowering it.) The one
    launch of the project's kernels (the cast's here, the camera's shading, encoder forms).
    ``synced``: the body takes ``sync``, a function that waits for the program's threads and
    makes their memory writes visible to each other (Triton's barrier; nothing in the
    interpreter, where a program's operations run in order)."""
    def call(interpret: bool):
        kernel = body if not synced else functools.partial(
            body, sync=(lambda: None) if interpret else pl_triton.debug_barrier)
        return pl.pallas_call(
            kernel, grid=grid, in_specs=in_specs, out_specs=out_specs, out_shape=out_shape,
            interpret=interpret,
            compiler_params=None if interpret else pl_triton.CompilerParams(
                num_warps=warps, num_stages=1),
            name=name)(*args)

    return jax.lax.platform_dependent(cpu=lambda: call(True), cuda=lambda: call(False))


def _pack(q: jax.Array, p: jax.Array, xmat: jax.Array) -> jax.Array:
    """Per geom q [3], p [3], R row-major [9] -> one vector [G * 15]; `_unpack` reads a geom's."""
    return jnp.concatenate([q, p, xmat.reshape(-1, 9)], axis=1).reshape(-1)


def _unpack(x: list) -> tuple:
    """One geom's 15 packed scalars -> (q, p, R) as components."""
    return tuple(x[0:3]), tuple(x[3:6]), (tuple(x[6:9]), tuple(x[9:12]), tuple(x[12:15]))


_PACKED = 15  # scalars per geom in `_pack`


def pow2(n: int) -> int:
    """The least power of two >= n (1 for n <= 1): the size of a Triton block."""
    return 1 << max(0, int(n) - 1).bit_length()


def _fold_kernel(prims: Primitives, geom_xpos, geom_xmat, origin, dT, kernel_block
                 ) -> tuple[jax.Array, jax.Array]:
    """The fold as one Pallas kernel: each program casts a block of rays against every geom in
    turn that a ray of the block passes near, its per-geom quantities scalars read from one
    packed vector, and keeps the nearest. dT [3, N]; kernel_block (rays per program, warps),
    the rays capped at N's power of two. On the CPU it runs in Pallas's interpreter (the same
    body, for the tests)."""
    n = dT.shape[1]
    ids = np.concatenate(prims.ids)
    geoms = [(gtype, size) for gtype, sizes in zip(TYPES, prims.sizes, strict=True)
             for size in sizes]
    xmat, q, p = _local_origins(ids, geom_xpos, geom_xmat, origin)
    packed = _pack(q, p, xmat)  # [G * 15]
    # Both inputs sized as powers of two, as Triton's blocks are (the scalar and row loads'
    # lowering does not ask for it; the GPU's measured kernel had it). The padded rays are
    # cut off below.
    packed = jnp.pad(packed, (0, pow2(packed.size) - packed.size))
    per_program, warps = kernel_block
    block = min(per_program, pow2(n))
    n_pad = -(-n // block) * block
    rays = jnp.pad(dT, ((0, 1), (0, n_pad - n)))  # [4, n_pad]

    def body(packed_ref, rays_ref, dist_ref, id_ref):
        d = tuple(rays_ref[k, :] for k in range(3))
        best = jnp.full(d[0].shape, jnp.inf), jnp.full(d[0].shape, ids[0], jnp.int32)
        for g, (gtype, size) in enumerate(geoms):
            q, p, R = _unpack([packed_ref[_PACKED * g + k] for k in range(_PACKED)])

            def fold_in(best, gtype=gtype, size=size, q=q, p=p, R=R, g=g):
                t = geom_t(gtype, tuple(np.float32(v) for v in size), q, p, R, d,
                           prims.finite_planes)
                return _fold_in(best, t, ids[g])

            radius = bounding_radius(gtype, size)
            # a geom that none of the block's rays passes near is skipped: the block's rays
            # all miss it (screen-space culling; most geoms cover few blocks)
            best = fold_in(best) if np.isinf(radius) else jax.lax.cond(
                _passes_near(q, d, radius), fold_in, lambda best: best, best)
        dist_ref[...], id_ref[...] = _misses(best)

    dist, gid = triton_call(
        body, (packed, rays), grid=(n_pad // block,),
        in_specs=[pl.BlockSpec((packed.size,), lambda i: (0,)),
                  pl.BlockSpec((4, block), lambda i: (0, i))],
        out_specs=[pl.BlockSpec((block,), lambda i: (i,))] * 2,
        out_shape=[jax.ShapeDtypeStruct((n_pad,), jnp.float32),
                   jax.ShapeDtypeStruct((n_pad,), jnp.int32)],
        warps=warps, name="raycast_fold")
    return dist[:n], gid[:n]


def cast(prims: Primitives, geom_xpos: jax.Array, geom_xmat: jax.Array, origin: jax.Array,
         dirs: jax.Array, nearest: str = "reduce", kernel_block: tuple[int, int] = KERNEL_BLOCK
         ) -> tuple[jax.Array, jax.Array]:
    """Nearest hit of every ray o + t d (t >= 0) among `prims`' geoms (module docstring).

    Args:
      prims: the geoms to test (`primitives`; static).
      geom_xpos: float [ngeom, 3] and geom_xmat: float [ngeom, 3, 3], the geoms' world poses
        (mjx.Data fields after kinematics).
      origin: float [3], the rays' common origin.
      dirs: float [N, 3], the ray directions (unit, for distances in metres).
      nearest: one of `NEAREST` (module docstring; static).
      kernel_block: "fold_kernel"'s (rays per program, warps) (static).
    Returns:
      dist float32 [N], -1 on a miss; geomid int32 [N], -1 on a miss.
    """
    if nearest not in NEAREST:
        raise ValueError(f"raycast.cast: nearest must be one of {NEAREST}, got {nearest!r}")
    kernel_block = check_block(kernel_block, "raycast.cast: kernel_block")
    dT = jnp.asarray(dirs, jnp.float32).T  # [3, N]
    origin = jnp.asarray(origin, jnp.float32)
    n = dT.shape[1]
    if n == 0 or not any(ids.size for ids in prims.ids):
        return jnp.full(n, -1.0, jnp.float32), jnp.full(n, -1, jnp.int32)
    if nearest == "fold_kernel":
        return _fold_kernel(prims, geom_xpos, geom_xmat, origin, dT, kernel_block)
    groups = []  # (type, ids [G], sizes [G, 3]) in tie-break order
    for gtype, ids, size in zip(TYPES, prims.ids, prims.sizes, strict=True):
        if nearest == "fold":  # one geom per group: every row is its own expression, with
            # the fold as its only consumer
            groups += [(gtype, ids[i:i + 1], size[i:i + 1]) for i in range(ids.size)]
        elif ids.size:
            groups.append((gtype, ids, size))
    d = (dT[0], dT[1], dT[2])
    rows = []
    for gtype, ids, size in groups:
        xmat, q, p = _local_origins(ids, geom_xpos, geom_xmat, origin)
        rows.append(geom_t(gtype, _columns(jnp.asarray(size)), _columns(q), _columns(p),
                           tuple(_columns(xmat[:, i]) for i in range(3)), d,
                           prims.finite_planes))
    ids = np.concatenate(prims.ids)  # geoms in tie-break order
    if nearest == "fold":
        return jax.lax.optimization_barrier(_fold([row[0] for row in rows], ids))
    t = jnp.concatenate(rows)  # [G, N]
    # Both outputs end in a reduction over geoms: XLA would fuse (recompute) an elementwise
    # tail into every consumer of the hits, e.g. each shifted copy in `camera.shade`.
    if nearest == "argmin":
        rank = jax.lax.broadcasted_iota(jnp.int32, t.shape, 0)

        def nearer(a, b):  # (distance, rank) pairs: the lesser distance, then the lesser rank
            take_b = (b[0] < a[0]) | ((b[0] == a[0]) & (b[1] < a[1]))
            return jnp.where(take_b, b[0], a[0]), jnp.where(take_b, b[1], a[1])

        last = (jnp.float32(jnp.inf), jnp.int32(t.shape[0]))  # the pairs' identity
        best_t, first = jax.lax.reduce((t, rank), last, nearer, (0,))
    else:
        best_t = jnp.min(t, axis=0)
        rank = jnp.arange(t.shape[0], dtype=jnp.int32)[:, None]
        first = jnp.min(jnp.where(t == best_t, rank, t.shape[0] - 1), axis=0)
    miss = jnp.isinf(best_t)
    return jnp.where(miss, -1.0, best_t), jnp.where(miss, -1, jnp.asarray(ids)[first])
