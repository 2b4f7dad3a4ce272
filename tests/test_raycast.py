"""The primitives caster (envs/raycast.py, `CameraConfig.caster="primitives"`) against mjx.ray
(`caster="mjx"`) and MuJoCo C's float64 `mj_multiRay` on the door scene at the env's 64x64
camera: demo states of every door type (reset and stepped) and random arm poses, cast against
the moving geoms, the episode-static geoms and all geoms, and shaded."""
import copy
import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest_env import expert_demos
from mujoco import mjx

from envs import camera as camera_lib
from envs import raycast
from envs.door import DoorConfig, DoorEnv
from tests import lowering

DEMO_STEPS = (0, 16, 32, 48, 63)  # reset, approach, reach/grasp, opening, opened
N_RANDOM = 12


@functools.cache
def _env() -> DoorEnv:
    return DoorEnv(DoorConfig())


@functools.cache
def _frames() -> tuple[mjx.Data, np.ndarray, np.ndarray]:
    """Posed worlds [F] (kinematics done), with their qpos [F, nq] and mocap_pos [F, 1, 3]:
    every demo at DEMO_STEPS (door joint from the recorded opening), then random arm poses
    with random door openings."""
    env, demos = _env(), expert_demos()
    init = jax.jit(jax.vmap(env.initial_data))
    data0 = init(jnp.asarray(demos["reset_keys"]), jnp.asarray(demos["door_type"]))
    qpos, mocap = [], []
    for n, k in enumerate(demos["door_type"]):
        for t in DEMO_STEPS:
            q = np.asarray(data0.qpos[n]).copy()
            q[env.arm_qadr] = demos["joints"][n, t]
            q[env.door_qadr[k]] = demos["opening"][n, t] * env.door_travel[k]
            qpos.append(q)
            mocap.append(np.asarray(data0.mocap_pos[n]))
    rng = np.random.default_rng(0)
    for i in range(N_RANDOM):
        q = np.asarray(data0.qpos[i % len(demos["door_type"])]).copy()
        q[env.arm_qadr] += rng.uniform(-0.8, 0.8, len(env.arm_qadr))
        k = i % 3
        q[env.door_qadr[k]] = rng.uniform(0, env.door_travel[k])
        qpos.append(q)
        mocap.append(np.asarray(data0.mocap_pos[i % len(demos["door_type"])]))
    qpos, mocap = np.asarray(qpos, np.float32), np.asarray(mocap, np.float32)

    blank = mjx.make_data(env.mjx_model)

    def pose(q, mp):
        d = blank.replace(qpos=q, mocap_pos=mp)
        return mjx.kinematics(env.world_model(d), d)

    return jax.jit(jax.vmap(pose))(qpos, mocap), qpos, mocap


def _bodies(which: str):
    m = _env().mj_model
    return {"moving": camera_lib.moving_bodies(m), "static": camera_lib.static_bodies(m),
            "all": None}[which]


@functools.cache
def _jax_casts(caster: str, which: str) -> tuple[np.ndarray, np.ndarray]:
    """`camera.cast` of every frame against the `which` geoms: (dist [F, H, W], geomid)."""
    env, bodies = _env(), _bodies(which)
    cfg = dataclasses.replace(env.config.camera_config, caster=caster)
    cast = jax.jit(jax.vmap(lambda d: camera_lib.cast(env.mjx_model, d, cfg, bodies)))
    dist, gid = cast(_frames()[0])
    return np.asarray(dist), np.asarray(gid)


@functools.cache
def _c_casts(which: str) -> tuple[np.ndarray, np.ndarray]:
    """mj_multiRay on every frame, the geoms of the other bodies made invisible."""
    env, bodies = _env(), _bodies(which)
    m = copy.copy(env.mj_model)
    if bodies is not None:
        hidden = ~np.isin(m.geom_bodyid, bodies)
        m.geom_rgba[hidden, 3] = 0
        m.geom_matid[hidden] = -1
    d = mujoco.MjData(m)
    out = []
    for q, mp in zip(*_frames()[1:], strict=True):
        d.qpos[:], d.mocap_pos[:] = q, mp
        mujoco.mj_kinematics(m, d)
        out.append(camera_lib.cast_mujoco(m, d, env.config.camera_config))
    return np.stack([o[0] for o in out]), np.stack([o[1] for o in out])


@pytest.mark.parametrize("which", ["moving", "static", "all"])
def test_primitives_cast_equals_mjx_ray_and_mujoco_c(which):
    """Same geom wherever two casters both hit, hit masks equal but for grazing rays, the
    distance within 1e-5 of C's float64 one everywhere and of mjx.ray's wherever mjx.ray is
    itself within 1e-5 of C (its float32 b^2 - ac loses digits on rays grazing a sphere or
    capsule, up to ~1e-4 m)."""
    pd, pg = _jax_casts("primitives", which)
    md, mg = _jax_casts("mjx", which)
    cd, cg = _c_casts(which)
    assert pg.shape == (len(_frames()[1]), 64, 64) and pd.dtype == np.float32
    for name, og in (("mjx", mg), ("C", cg)):
        both = (pg >= 0) & (og >= 0)
        assert both.mean() > 0.05, name  # the frames do show these geoms
        np.testing.assert_array_equal(pg[both], og[both], err_msg=name)
        one = (pg >= 0) != (og >= 0)
        assert one.mean() < 1e-4, (name, one.sum())
    both = (pg >= 0) & (cg >= 0)
    np.testing.assert_allclose(pd[both], cd[both], atol=1e-5, rtol=0)
    both &= mg >= 0
    mjx_err = np.abs(md - cd)[both]
    assert np.abs(pd - md)[both][mjx_err < 1e-5].max() <= 2e-5
    assert (np.abs(pd - md)[both] <= 1e-5 + mjx_err).all()


def test_primitives_images_equal_mjx_and_mujoco_c_images():
    """The env's per-step image (static hits from reset, moving geoms per frame) through
    `shade`, by each primitives caster: within 1 pixel value of mjx.ray's and of MuJoCo C's
    on every frame; the env's own observation path with `caster="primitives"` gives that
    image (within 1: another program, other float32 rounding)."""
    env = _env()
    cfg = env.config.camera_config
    m = env.mj_model
    shade = jax.jit(jax.vmap(lambda dist, gid: camera_lib.shade(
        dist, gid, camera_lib.geom_colors(m), camera_lib.plane_geoms(m), cfg)))
    split = {}
    for caster in camera_lib.CASTERS:
        hits = camera_lib.merge_hits(_jax_casts(caster, "static"),
                                     _jax_casts(caster, "moving"))
        split[caster] = np.asarray(shade(*hits)).astype(int)
    cd, cg = _c_casts("all")
    ref_c = np.asarray(shade(cd.astype(np.float32), cg)).astype(int)
    for caster in camera_lib.NEAREST_OF:  # the primitives casters
        for name, ref in (("mjx", split["mjx"]), ("C", ref_c)):
            diff = np.abs(split[caster] - ref).reshape(len(ref), -1).max(axis=1)
            assert diff.max() <= 1, (caster, name, diff)

    env_p = DoorEnv(DoorConfig(camera=dataclasses.replace(env.config.camera,
                                                          caster="primitives")))
    observe = jax.jit(jax.vmap(lambda d: env_p.observe(d, env_p.static_hits(d))["image"]))
    data = _frames()[0]
    assert np.abs(np.asarray(observe(data)).astype(int) - split["primitives"]).max() <= 1


def _shade_reference(dist, gid, colors, planes, cfg) -> np.ndarray:
    """`camera.shade` as its module docstring states it, in NumPy float64, pixel by pixel
    (neighbours by index, no shifted arrays). uint8 [H, W, 3]."""
    dirs = camera_lib.ray_directions(cfg).astype(np.float64)
    H, W = gid.shape
    depth = np.where(gid >= 0, dist, 1e3).astype(np.float64)
    pts = np.asarray(cfg.pos, np.float64) + dirs * depth[..., None]
    light = np.asarray(cfg.light_dir, np.float64) / np.linalg.norm(cfg.light_dir)
    out = np.empty((H, W, 3))
    for i in range(H):
        for j in range(W):
            if gid[i, j] < 0:
                out[i, j] = cfg.background
                continue
            diffs = []  # along the image's columns, then its rows
            for k, n, nxt, prv in ((j, W, (i, j + 1), (i, j - 1)),
                                   (i, H, (i + 1, j), (i - 1, j))):
                fwd = k == 0 or (k != n - 1 and abs(depth[nxt] - depth[i, j])
                                 <= abs(depth[i, j] - depth[prv]))
                diffs.append(pts[nxt] - pts[i, j] if fwd else pts[i, j] - pts[prv])
            normal = np.cross(*diffs)
            normal /= np.linalg.norm(normal) + 1e-12
            if normal @ dirs[i, j] > 0:
                normal = -normal
            rgb = colors[gid[i, j]] * (cfg.ambient + (1 - cfg.ambient)
                                       * np.clip(normal @ light, 0, 1))
            if cfg.checker_size > 0 and gid[i, j] in planes:
                cell = (np.floor(pts[i, j, 0] / cfg.checker_size)
                        + np.floor(pts[i, j, 1] / cfg.checker_size))
                rgb = rgb * (1 + (1 if cell % 2 == 0 else -1) * cfg.checker_contrast)
            fog = np.clip((depth[i, j] - cfg.fog_near) / (cfg.fog_far - cfg.fog_near), 0, 1)
            out[i, j] = rgb * (1 - fog) + np.asarray(cfg.background) * fog
    return np.clip(np.round(out * 255), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("shader", camera_lib.SHADERS)
def test_shade_equals_a_pixel_by_pixel_reference(shader):
    """`shade`, and the shading kernel, against the shading computed one pixel at a time in
    float64: within 1 pixel value on demo and random frames."""
    env = _env()
    m = env.mj_model
    cfg = dataclasses.replace(env.config.camera_config, shader=shader)
    colors, planes = camera_lib.geom_colors(m), camera_lib.plane_geoms(m)
    shade = jax.jit(jax.vmap(lambda d, g: camera_lib.shade_hits([(d, g)], colors, planes, cfg)))
    frames = np.arange(0, len(_frames()[1]), 7)  # every door type, reset to opened, random poses
    # all geoms; the moving ones alone: misses, the image border among them
    for which in ("all", "moving"):
        dist, gid = _jax_casts("primitives", which)
        images = np.asarray(shade(dist[frames], gid[frames])).astype(int)
        for f, image in zip(frames, images, strict=True):
            ref = _shade_reference(dist[f], gid[f], colors.astype(np.float64), planes, cfg)
            assert np.abs(image - ref).max() <= 1, (which, f)


def test_shading_kernel_equals_shade_on_merged_hits():
    """The env's per-step image (static hits from reset, moving geoms per frame) by the
    shading kernel, which merges the two casts itself, against `merge_hits` then `shade`:
    within 1 pixel value on every frame, at the env's 64x64 camera and at a 20x28 one
    (neither side a power of two, rows and columns unequal: the kernel pads the frame and
    finds each pixel's neighbours by index), by mjx.ray's and by the primitives' hits."""
    env = _env()
    m = env.mj_model
    colors, planes = camera_lib.geom_colors(m), camera_lib.plane_geoms(m)
    small = dataclasses.replace(env.config.camera_config, height=20, width=28)
    for cfg in (env.config.camera_config, small):
        for caster in ("mjx", "primitives"):
            cfg = dataclasses.replace(cfg, caster=caster)
            cast = jax.jit(jax.vmap(lambda d, cfg=cfg: (
                camera_lib.cast(env.mjx_model, d, cfg, _bodies("static")),
                camera_lib.cast(env.mjx_model, d, cfg, _bodies("moving")))))
            hits = cast(_frames()[0])
            images = {}
            for shader in camera_lib.SHADERS:
                c = dataclasses.replace(cfg, shader=shader)
                shade = jax.jit(jax.vmap(lambda s, v, c=c: camera_lib.shade_hits(
                    [s, v], colors, planes, c)))
                images[shader] = np.asarray(shade(*hits)).astype(int)
            assert images["kernel"].shape == (len(_frames()[1]), cfg.height, cfg.width, 3)
            diff = np.abs(images["kernel"] - images["xla"])
            assert diff.max() <= 1, (cfg.height, caster, diff.max())
            assert (diff > 0).mean() < 1e-3, (cfg.height, caster, (diff > 0).mean())


@pytest.mark.parametrize("shader", camera_lib.SHADERS)
def test_merging_keeps_the_first_cast_on_equal_distances(shader):
    """Two casts hitting every pixel at the same distance with different geoms: the image is
    the first cast's (`merge_hits`: the second replaces a hit only when strictly nearer), and
    where the first misses, the second's."""
    cfg = camera_lib.CameraConfig(height=6, width=10, shader=shader, checker_size=0.0)
    colors = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], np.float32)
    dist = np.full((6, 10), 1.5, np.float32)
    first = np.zeros((6, 10), np.int32)
    first[:, 7:] = -1  # misses on the right
    shade = jax.jit(lambda hits: camera_lib.shade_hits(hits, colors, np.array([], np.int32), cfg))
    image = np.asarray(shade([(dist, first), (dist, np.ones_like(first))]))
    expected = np.asarray(shade([(dist, np.where(first >= 0, 0, 1).astype(np.int32))]))
    np.testing.assert_array_equal(image, expected)
    assert (image[:, :7] != image[:, 7:8]).any(axis=-1).all()  # the two geoms' colours differ


def test_kernels_give_the_same_image_at_other_blocks():
    """The per-step camera with both kernels at other (items per program, warps) than the
    default: the same geoms on every pixel (the cast kernel's culling is per block) and the
    same image within 1 pixel value, on a few test frames."""
    env = _env()
    base = dataclasses.replace(env.config.camera_config, caster="primitives_kernel",
                               shader="kernel")
    data = jax.tree.map(lambda x: x[::9], _frames()[0])
    hits = jax.vmap(lambda d: camera_lib.cast(env.mjx_model, d, base, _bodies("static")))(data)
    out = {}
    for block in ((256, 4), (64, 1), (1024, 8)):
        cfg = dataclasses.replace(base, cast_block=block, shade_block=block)
        run = jax.jit(jax.vmap(lambda d, h, cfg=cfg: (
            camera_lib.cast(env.mjx_model, d, cfg, _bodies("moving"))[1],
            camera_lib.render_split(env.mjx_model, d, h, cfg))))
        out[block] = [np.asarray(x).astype(int) for x in run(data, hits)]
    for block, (gid, image) in out.items():
        np.testing.assert_array_equal(gid, out[(256, 4)][0], err_msg=str(block))
        assert np.abs(image - out[(256, 4)][1]).max() <= 1, block


def test_round_half_even_is_jnp_round():
    """The shading kernel's rounding (no round in Triton) against `jnp.round` on halves, their
    neighbouring floats and random values over the shading's range."""
    halves = np.arange(0, 600, dtype=np.float32) / 2
    x = np.concatenate([halves, np.nextafter(halves, np.float32(-1)),
                        np.nextafter(halves, np.float32(300)),
                        np.random.default_rng(0).uniform(-2, 300, 10_000).astype(np.float32)])
    np.testing.assert_array_equal(np.asarray(camera_lib._round_half_even(jnp.asarray(x))),
                                  np.asarray(jnp.round(jnp.asarray(x))))


@pytest.mark.parametrize("which", ["moving", "static", "all"])
@pytest.mark.parametrize("caster", ["primitives_argmin", "primitives_fold",
                                    "primitives_kernel"])
def test_other_nearest_picks_the_same_geoms_as_the_reductions(caster, which):
    """`caster="primitives_argmin"` (one reduction over (distance, rank) pairs),
    "primitives_fold" (one elementwise pass over the geoms) and "primitives_kernel" (that pass
    as one Pallas kernel) against "primitives" (two reductions): the same geom on every pixel
    of every frame, distances within float32 rounding (the same formulas; XLA may contract
    them differently in two programs)."""
    rd, rg = _jax_casts("primitives", which)
    fd, fg = _jax_casts(caster, which)
    np.testing.assert_array_equal(fg, rg)
    # the kernel's program computes each geom's quantities as scalars, not per-type columns,
    # and contracts them otherwise: on the 2-core CPU 3 of 172,032 distances 1.7e-6 apart
    np.testing.assert_allclose(fd, rd, rtol=1e-5 if caster == "primitives_kernel" else 1e-6,
                               atol=0)


_TIES = {  # geoms whose nearest point to a ray straight down from (0, 0, 2) is at z = 0.5
    "plane": '<geom type="plane" pos="0 0 0.5" size="0 0 1" rgba="1 1 1 1"/>',
    "sphere": '<geom type="sphere" size="0.5" rgba="1 0 0 1"/>',
    "capsule": '<geom type="capsule" size="0.25 0.25" rgba="0 1 0 1"/>',
    "box": '<geom type="box" pos="0 0 0.25" size="0.25 0.25 0.25" rgba="0 0 1 1"/>',
}


@pytest.mark.parametrize("kinds", [("box", "capsule", "sphere", "plane"),
                                   ("box", "capsule", "sphere"), ("box", "capsule"),
                                   ("sphere", "sphere", "box", "box")])
def test_nearest_keeps_the_first_of_equal_distances(kinds):
    """Geoms tied at one distance, exactly (every quantity a small power of two), listed
    against mjx.ray's order (later types first), and two coincident geoms of one type: every
    way of picking the nearest geom reports mjx.ray's choice, the earliest type, the lowest
    id within it, on rays through the tie and around it."""
    bodies = "".join(f'<body>{"<joint/>" if n == 0 else ""}{_TIES[k]}</body>'
                     for n, k in enumerate(kinds))
    mj = mujoco.MjModel.from_xml_string(
        f"<mujoco><asset><material name='unused'/></asset><worldbody>{bodies}"
        "</worldbody></mujoco>")
    m = mjx.put_model(mj)
    d = mjx.kinematics(m, mjx.make_data(m))
    origin = jnp.array([0.0, 0.0, 2.0], jnp.float32)
    xy = np.array([[0.0, 0.0], [0.05, 0.0], [0.0, -0.08], [0.1, 0.1], [0.6, 0.0]])
    dirs = np.concatenate([xy, -np.ones((len(xy), 1))], -1)
    dirs = jnp.asarray(dirs / np.linalg.norm(dirs, axis=-1, keepdims=True), jnp.float32)
    ref_t, ref = jax.vmap(lambda v: mjx.ray(m, d, origin, v))(dirs)
    ref_t, ref = np.asarray(ref_t), np.asarray(ref)
    first = min(range(len(kinds)), key=lambda g: (raycast.TYPES.index(mj.geom_type[g]), g))
    assert ref[0] == first and ref_t[0] == 1.5  # the tie, resolved as the module says
    prims = raycast.primitives(m)
    for nearest in raycast.NEAREST:
        t, gid = raycast.cast(prims, d.geom_xpos, d.geom_xmat, origin, dirs, nearest)
        np.testing.assert_array_equal(np.asarray(gid), ref, err_msg=nearest)
        assert np.asarray(t)[0] == 1.5, nearest
    with pytest.raises(ValueError, match="nearest must be one of"):
        raycast.cast(prims, d.geom_xpos, d.geom_xmat, origin, dirs, "sort")


@pytest.mark.parametrize("caster", camera_lib.CASTERS)
def test_camera_cast_hands_each_caster_its_way_of_picking(caster, monkeypatch):
    """`camera.cast` passes each primitives caster's `nearest` and the camera's kernel block
    to `raycast.cast` (and mjx's never reaches it)."""
    seen = []
    real = raycast.cast

    def spy(*args):
        seen.append(args[-2:])
        return real(*args)

    monkeypatch.setattr(raycast, "cast", spy)
    env = _env()
    cfg = dataclasses.replace(env.config.camera_config, caster=caster, cast_block=(128, 2))
    jax.eval_shape(jax.vmap(lambda d: camera_lib.cast(env.mjx_model, d, cfg)), _frames()[0])
    assert seen == ([] if caster == "mjx" else [(camera_lib.NEAREST_OF[caster], (128, 2))])


def test_nothing_to_cast_is_all_misses():
    """No visible geom to test, or no ray: every way of picking the nearest geom reports
    misses, -1 and -1, of the rays' shape."""
    mj = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body><joint/><geom size="0.1" rgba="0 0 0 0"/></body>'
        "</worldbody></mujoco>")
    m = mjx.put_model(mj)
    d = mjx.kinematics(m, mjx.make_data(m))
    origin = jnp.array([0.0, 0.0, 1.0], jnp.float32)
    down = jnp.array([[0.0, 0.0, -1.0]] * 3, jnp.float32)
    for nearest in raycast.NEAREST:
        for prims, dirs in ((raycast.primitives(m), down),
                            (raycast.primitives(m, np.array([0, 1])), down[:0])):
            t, gid = raycast.cast(prims, d.geom_xpos, d.geom_xmat, origin, dirs, nearest)
            np.testing.assert_array_equal(np.asarray(t), -np.ones(len(dirs)), err_msg=nearest)
            np.testing.assert_array_equal(np.asarray(gid), -np.ones(len(dirs)), err_msg=nearest)


def test_primitives_refuses_other_geom_types():
    xml = """<mujoco><worldbody>
      <geom type="plane" size="1 1 0.1"/>
      <body name="a"><geom type="cylinder" size="0.1 0.2"/></body>
      <body name="b"><geom type="ellipsoid" size="0.1 0.2 0.3" rgba="1 1 1 0"/>
                     <geom type="box" size="0.1 0.1 0.1"/></body>
    </worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    with pytest.raises(ValueError, match=r"geom 1 \(mjGEOM_CYLINDER\)"):
        raycast.primitives(m)
    # the invisible ellipsoid is never reported, so it is left out rather than refused
    prims = raycast.primitives(m, np.array([0, 2]))
    assert [i.tolist() for i in prims.ids] == [[0], [], [], [3]] and prims.finite_planes
    with pytest.raises(ValueError, match="caster must be one of"):
        camera_lib.CameraConfig(caster="warp")
    with pytest.raises(ValueError, match="shader must be one of"):
        camera_lib.CameraConfig(shader="gl")
    for bad in ((256,), (96, 4), (256, 64), (256.0, 4), (True, 4), "256,4"):
        with pytest.raises(ValueError, match="cast_block must be .items per program, warps"):
            camera_lib.CameraConfig(cast_block=bad)
    with pytest.raises(ValueError, match="shade_block must be"):
        camera_lib.CameraConfig(shade_block=(0, 4))
    assert camera_lib.CameraConfig(cast_block=[128, 2]).cast_block == (128, 2)  # as from JSON
    with pytest.raises(ValueError, match="geom type 5 is not one of"):
        raycast.bounding_radius(5, [0.1, 0.1, 0.1])
    cfg = camera_lib.CameraConfig(height=4, width=6)
    with pytest.raises(ValueError, match="no hits to shade"):
        camera_lib.shade_hits([], np.ones((1, 3)), np.array([], np.int32), cfg)
    with pytest.raises(ValueError, match=r"hits must be \[H, W\] = \(4, 6\) each"):
        camera_lib.shade_hits([(np.ones((6, 4)), np.zeros((6, 4), np.int32))], np.ones((1, 3)),
                              np.array([], np.int32), cfg)


def test_bounding_radius_holds_each_geom():
    """A sphere's radius, a capsule's radius plus half-length, a box's half-diagonal (by hand),
    a plane's inf; and no point of a geom lies outside: box corners, capsule cap tips."""
    T = raycast.TYPES
    assert raycast.bounding_radius(T[1], [0.25, 0, 0]) == 0.25
    assert raycast.bounding_radius(T[2], [0.5, 2.0, 0]) == 2.5
    assert raycast.bounding_radius(T[3], [1.0, 2.0, 2.0]) == 3.0
    assert np.isinf(raycast.bounding_radius(T[0], [1.0, 1.0, 0.1]))
    rng = np.random.default_rng(0)
    for s in rng.uniform(0.01, 1.0, (100, 3)):
        corners = np.stack(np.meshgrid(*[[-x, x] for x in s]), -1).reshape(-1, 3)
        assert np.linalg.norm(corners, axis=1).max() <= raycast.bounding_radius(T[3], s) + 1e-12
        assert s[0] + s[1] <= raycast.bounding_radius(T[2], s)  # the tip: h + r along the axis


def test_kernel_culling_skips_only_geoms_no_ray_of_its_block_hits():
    """The cast kernel skips a geom for a block of rays when none passes within its bounding
    radius (`raycast._passes_near`). On the door's frames, every (block, moving geom) pair it
    would skip is one where XLA's distances miss on every ray of the block; and it skips most
    pairs (what it saves)."""
    env = _env()
    cfg = env.config.camera_config
    prims = raycast.primitives(env.mjx_model, _bodies("moving"))
    data = _frames()[0]
    dirs = jnp.asarray(camera_lib.ray_directions(cfg).reshape(-1, 3))
    block = cfg.cast_block[0]  # the kernel's rays per program, in its (row-major) order
    assert dirs.shape[0] % block == 0
    blocks = tuple(dirs[:, k].reshape(-1, block) for k in range(3))  # [blocks, block] each
    origin = jnp.asarray(cfg.pos, jnp.float32)
    skipped = pairs = 0
    for f in range(0, len(_frames()[1]), 3):
        for gtype, ids, sizes in zip(raycast.TYPES, prims.ids, prims.sizes, strict=True):
            for gid, size in zip(ids, sizes, strict=True):
                R, q, p = (x[0] for x in raycast._local_origins(
                    np.array([gid]), data.geom_xpos[f], data.geom_xmat[f], origin))
                t = raycast.geom_t(gtype, tuple(size), tuple(q), tuple(p),
                                   tuple(tuple(row) for row in R), tuple(b.ravel() for b in blocks),
                                   prims.finite_planes)
                hit = np.isfinite(np.asarray(t)).reshape(-1, block).any(axis=1)
                near = np.asarray(jax.vmap(lambda *d, q=q, gtype=gtype, size=size: (
                    raycast._passes_near(tuple(q), d, raycast.bounding_radius(gtype, size))))(
                    *blocks))
                assert not (hit & ~near).any(), (f, gid)
                skipped += int((~near).sum())
                pairs += near.size
    assert skipped / pairs > 0.5, skipped / pairs


def test_kernel_with_culling_equals_the_kernel_without(monkeypatch):
    """The cast kernel with its culling and with every geom cast (`_passes_near` always
    true): the same geoms on every pixel of every test frame and geom set, the distances within
    float32 rounding (the interpreter's program compiles the cond's branches apart; grazing
    rays' distances move most, by up to 7e-7 relative on this CPU)."""
    def cast_all(which):
        env = _env()
        cfg = dataclasses.replace(env.config.camera_config, caster="primitives_kernel")
        cast = jax.jit(jax.vmap(lambda d: camera_lib.cast(env.mjx_model, d, cfg, _bodies(which))))
        return [np.asarray(x) for x in cast(_frames()[0])]

    culled = {which: cast_all(which) for which in ("moving", "all")}
    # always true, but traced: the geoms stay inside the kernel's cond, as with the culling
    monkeypatch.setattr(raycast, "_passes_near", lambda q, d, radius: jnp.min(d[0]) < jnp.inf)
    for which, (dist, gid) in culled.items():
        full_dist, full_gid = cast_all(which)
        np.testing.assert_array_equal(gid, full_gid, err_msg=which)
        np.testing.assert_allclose(dist, full_dist, rtol=1e-5, atol=0, err_msg=which)


def test_culling_keeps_grazing_rays_of_any_length():
    """`_passes_near` on single rays aimed from far and near at the points of a geom on its
    bounding sphere (box corners, capsule tips, sphere surface points), with directions of
    lengths 0.01 to 100, geoms of 0.1 mm to 0.5 m: every ray that hits the geom passes near
    it."""
    rng = np.random.default_rng(0)
    n = 2_000  # rays per geom size
    T = raycast.TYPES
    near = jax.jit(jax.vmap(lambda q, d, r: raycast._passes_near(
        tuple(q), tuple(x[None] for x in d), r), in_axes=(0, 0, None)), static_argnums=2)
    for gtype in T[1:]:
        for size in rng.uniform(1e-4, 0.5, (8, 3)).astype(np.float32):
            R = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0].astype(np.float32)  # columns: axes
            x = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
            o = x + rng.normal(size=(n, 3)) * rng.uniform(0.05, 20, (n, 1))
            if gtype == T[3]:  # a random corner
                local = size * rng.choice([-1.0, 1.0], (n, 3))
            elif gtype == T[2]:  # a tip
                local = np.zeros((n, 3))
                local[:, 2] = (size[1] + size[0]) * rng.choice([-1.0, 1.0], n)
            else:
                u = rng.normal(size=(n, 3))
                local = size[0] * u / np.linalg.norm(u, axis=1, keepdims=True)
            d = (x + np.einsum("nij,nj->ni", R, local) - o) * rng.uniform(0.01, 100, (n, 1))
            q, d = (o - x).astype(np.float32), d.astype(np.float32)
            p = np.einsum("nji,nj->ni", R, q)

            def cols(a):
                return tuple(a[..., k] for k in range(3))

            t = raycast.geom_t(gtype, tuple(size), cols(q), cols(p),
                               tuple(cols(R[:, i]) for i in range(3)), cols(d), False)
            hits = np.isfinite(np.asarray(t))
            assert hits.mean() > 0.2, (gtype, size, hits.mean())  # aimed rays mostly hit
            ok = np.asarray(near(q, d, raycast.bounding_radius(gtype, size)))
            assert ok[hits].all(), (gtype, size, int((~ok & hits).sum()))


def test_fold_kernel_equals_the_fold_on_a_random_scene():
    """The Pallas fold against XLA's on scenes of two geoms of every cast type, finite planes
    among them, in random poses, with 1500 rays (more than one program's block and not a
    multiple of it, so the padded rays are cut off): the same geom on every ray, distances
    within 1e-5 m."""
    shapes = ('type="plane" size="0.6 0.4 0.1"', 'type="sphere" size="0.15"',
              'type="capsule" size="0.08 0.2"', 'type="box" size="0.1 0.2 0.05"')
    rng = np.random.default_rng(0)
    origin = jnp.array([0.0, -1.5, 1.0], jnp.float32)
    dirs = rng.normal(size=(1500, 3)) * [0.4, 0.0, 0.3] + [0.0, 1.0, -0.6]
    dirs = jnp.asarray(dirs / np.linalg.norm(dirs, axis=-1, keepdims=True), jnp.float32)
    seen = set()
    for _ in range(3):
        geoms = "".join(
            f'<geom {shape} rgba="1 1 1 1" pos="{" ".join(map(str, rng.uniform(-0.5, 0.5, 3)))}"'
            f' quat="{" ".join(map(str, rng.normal(size=4)))}"/>' for shape in shapes * 2)
        m = mjx.put_model(mujoco.MjModel.from_xml_string(
            f"<mujoco><worldbody>{geoms}<body><joint/>"  # mjx needs a degree of freedom
            '<geom size="0.1" rgba="0 0 0 0"/></body></worldbody></mujoco>'))  # unseen
        d = mjx.kinematics(m, mjx.make_data(m))
        prims = raycast.primitives(m)
        assert prims.finite_planes and [i.size for i in prims.ids] == [2, 2, 2, 2]
        ft, fg = (np.asarray(x) for x in raycast.cast(prims, d.geom_xpos, d.geom_xmat, origin,
                                                      dirs, "fold"))
        kt, kg = (np.asarray(x) for x in raycast.cast(prims, d.geom_xpos, d.geom_xmat, origin,
                                                      dirs, "fold_kernel"))
        assert kt.shape == (1500,) and kg.dtype == np.int32
        np.testing.assert_array_equal(kg, fg)
        # 1e-5 m, the casters' bound against C's float64: random poses give near-grazing rays,
        # whose distances two programs' float32 roundings move by a few 1e-6
        np.testing.assert_allclose(kt, ft, rtol=0, atol=1e-5)
        seen |= set(fg.tolist())
    assert seen == set(range(-1, 8)), seen  # every geom, and misses, were cast


def test_camera_kernels_lower_to_two_triton_kernels_for_a_gpu():
    """The env's per-step camera with both kernels (`caster="primitives_kernel"`,
    `shader="kernel"`), vmapped, lowered for CUDA (as the fold kernel's test): a
    cast kernel and a shading kernel, no interpreter loop, the image's shape and dtype."""
    env = _env()
    cfg = dataclasses.replace(env.config.camera_config, caster="primitives_kernel",
                              shader="kernel")
    blank = mjx.make_data(env.mjx_model)
    data = jax.tree.map(lambda x: jnp.stack([x] * 3), mjx.kinematics(env.mjx_model, blank))
    hits = jax.vmap(env.static_hits)(data)
    render = jax.jit(jax.vmap(lambda d, h: camera_lib.render_split(env.mjx_model, d, h, cfg)))
    text, outs = lowering.cuda_module(render, data, hits)
    assert text.count(f"custom_call @{lowering.TRITON}") == 2
    assert "stablehlo.while" not in text
    assert [(o.shape, o.dtype) for o in outs] == [((3, 64, 64, 3), jnp.uint8)]


def test_fold_kernel_lowers_to_one_triton_kernel_for_a_gpu():
    """The GPU's path: the camera's per-step cast with `caster="primitives_kernel"`, vmapped,
    lowered for CUDA (`tests.lowering`: on any host up to jax 0.10) is one Triton kernel, and no
    interpreter loop."""
    env = _env()
    cfg = dataclasses.replace(env.config.camera_config, caster="primitives_kernel")
    bodies = camera_lib.moving_bodies(env.mj_model)
    cast = jax.jit(jax.vmap(lambda d: camera_lib.cast(env.mjx_model, d, cfg, bodies)))
    blank = mjx.make_data(env.mjx_model)
    data = jax.tree.map(lambda x: jnp.stack([x] * 3), mjx.kinematics(env.mjx_model, blank))
    text, outs = lowering.cuda_module(cast, data)
    assert text.count(f"custom_call @{lowering.TRITON}") == 1
    assert "stablehlo.while" not in text
    assert [o.shape for o in outs] == [(3, 64, 64)] * 2
