"""Door world physics and observations: MJX against MuJoCo C, locks, grasp, images, errors."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tolerances
from conftest_env import c_rollout, cross_replay, expert_demos, small_env

from envs import mjc_reference
from envs.door import DoorConfig, DoorEnv, door_type_index, rollout_actions
from envs.physics import PhysicsConfig


@pytest.fixture(scope="module")
def env():
    return small_env()


def test_properties(env):
    assert env.num_joints == env.action_size == 5
    assert env.joint_names == ("yaw", "shoulder", "elbow", "wrist", "finger")
    assert env.joint_low.shape == env.joint_high.shape == (5,)
    assert np.all(env.joint_low < env.joint_high)
    # Contact-free scene with a material (mjx.ray needs one) and few geoms.
    m = env.mj_model
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)
    assert m.nmat >= 1 and m.ngeom <= 20


def test_config_roundtrip_through_json():
    import json
    cfg = DoorConfig(image_size=24, physics=PhysicsConfig(substeps=5, solver_loop="fixed"))
    d = json.loads(json.dumps(cfg.to_dict()))
    assert d["physics"]["substeps"] == 5 and "substeps" not in d
    assert DoorConfig.from_dict(d) == cfg
    assert cfg.timestep == cfg.control_dt / 5 and cfg.substeps == 5
    # the flat layout of files written before the physics knobs were nested reads the same
    flat = {k: v for k, v in d.items() if k != "physics"} | d["physics"]
    assert DoorConfig.from_dict(flat) == cfg


@pytest.mark.parametrize("field, bad", [("substeps", 0), ("substep_unroll", 1.5),
                                        ("solver_iterations", True), ("ls_iterations", -1)])
def test_bad_physics_config_raises(field, bad):
    with pytest.raises(ValueError, match=f"PhysicsConfig.{field} must be an int >= 1"):
        PhysicsConfig(**{field: bad})


def test_unknown_door_type_raises(env):
    key = jax.random.PRNGKey(0)
    for bad in ("revolving", 3, -1, 1.5):
        with pytest.raises(ValueError, match="push"):
            jax.eval_shape(lambda k, bad=bad: env.reset(k, bad), key)
    assert int(door_type_index("slide")) == 2 and int(door_type_index(np.int64(1))) == 1


def test_wrong_action_shape_raises_at_trace_time(env):
    state = jax.eval_shape(lambda k: env.reset(k, "push"), jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"\(5,\)"):
        jax.eval_shape(env.step, state, jnp.zeros(4))
    with pytest.raises(ValueError, match=r"\(5,\)"):
        jax.eval_shape(env.step, state, jnp.zeros((2, 5)))
    ok = jax.eval_shape(env.step, state, jnp.zeros(5))
    assert ok.obs["image"].shape == (16, 16, 3) and ok.obs["image"].dtype == jnp.uint8
    assert ok.obs["joints"].shape == (5,) and ok.obs["joints"].dtype == jnp.float32


def test_state_has_no_door_type_in_obs(env):
    state = jax.eval_shape(lambda k: env.reset(k, 0), jax.random.PRNGKey(0))
    assert set(state.obs) == {"image", "joints"}
    assert set(state.metrics) == {"opening", "success"}
    assert {"door_type", "grasped", "step", "key"} <= set(state.info)


@pytest.mark.parametrize("demo", [0, 2, 4])  # demo 0 of push, pull, slide
def test_mjx_matches_mujoco_c_on_demo(env, demo):
    """Same model and controls, grasp rule re-implemented on MuJoCo C: states agree."""
    demos, rep = expert_demos(), cross_replay()
    k = int(demos["door_type"][demo])
    row = 3 * demo + k
    state = env.reset(jnp.asarray(demos["reset_keys"][demo]), k)
    ref = c_rollout(env, demos["reset_keys"][demo], k, demos["actions"][demo],
                    np.asarray(state.data.mocap_pos), np.asarray(state.data.qpos))
    np.testing.assert_array_equal(ref["grasped"], rep["grasped"][row])
    assert ref["grasped"].any()
    np.testing.assert_allclose(rep["qpos"][row], ref["qpos"], atol=5e-3)
    # The door really opened in the reference simulation too.
    assert ref["qpos"][-1, env.door_qadr[k]] > 0.5 * env.door_travel[k]


def test_mjx_matches_mujoco_c_on_blocked_door(env):
    """Push demo replayed on the pull door: MJX and C agree while the arm is blocked."""
    demos, rep = expert_demos(), cross_replay()
    demo, k = 0, 1
    state = env.reset(jnp.asarray(demos["reset_keys"][demo]), k)
    ref = c_rollout(env, demos["reset_keys"][demo], k, demos["actions"][demo],
                    np.asarray(state.data.mocap_pos), np.asarray(state.data.qpos))
    np.testing.assert_allclose(rep["qpos"][3 * demo + k], ref["qpos"], atol=5e-3)
    # the C copy of the reset state (used by the benchmark's C loops): same locks and pose
    d = mjc_reference.mujoco_data(env, state.data)
    assert [bool(d.eq_active[lock]) for lock in env.lock_ids] == [j != k for j in range(3)]
    assert not d.eq_active[env.grasp_id]
    np.testing.assert_array_equal(d.qpos, np.asarray(state.data.qpos))
    np.testing.assert_allclose(d.xpos, np.asarray(state.data.xpos), atol=1e-5)


def test_each_door_opens_only_under_its_own_demo(env):
    rep = cross_replay()
    own = rep["source"] == rep["replay_type"]
    final_open = rep["opening"][:, -1]
    assert np.all(final_open[own] > 0.6), final_open[own]
    assert np.all(rep["success"][own] == 1)
    assert np.all(rep["opening"][~own].max(axis=1) < 0.05), rep["opening"][~own].max(axis=1)
    assert np.all(rep["success"][~own] == 0)


def test_blocked_door_is_stable_and_stops_the_arm(env):
    rep = cross_replay()
    own = rep["source"] == rep["replay_type"]
    assert np.isfinite(rep["qpos"]).all() and np.isfinite(rep["final_qpos"]).all()
    door_q = rep["qpos"][:, :, env.door_qadr]  # [B, T, 3]
    travel = env.door_travel
    for b in range(len(own)):
        free = rep["replay_type"][b]
        locked = [j for j in range(3) if j != free]
        # Locks and limits hold: small violation even while the arm pushes.
        assert np.abs(door_q[b][:, locked]).max() < 5e-3
        assert door_q[b][:, free].min() > -5e-3
        assert door_q[b][:, free].max() < travel[free] + 5e-3
    # Tracking error: measured joints after step t against the target sent at step t.
    err = np.abs(rep["joints"][:, 1:, :4] - rep["actions"][:, :-1, :4]).max(axis=(1, 2))
    assert np.all(err[own] < 0.05), err[own]  # free motion and own door: close to target
    assert np.all(err[~own] > 0.1), err[~own]  # blocked: the arm really is stopped
    assert np.all(rep["grasped"][~own].any(axis=1))  # it was holding the handle


@pytest.mark.parametrize("on_close", [True, False])
def test_a_closed_gripper_that_arrives_does_not_grasp(env, on_close):
    """A push demo with the gripper closed from the start: it reaches the handle closed. The
    grasp engages only when the gripper closes within the radius (``grasp_on_close``), so it
    never grasps; the older rule grasps on arrival. MuJoCo C's rule agrees step by step."""
    demos = expert_demos()
    cfg = dataclasses.replace(env.config, grasp_on_close=on_close)
    world = env if on_close else DoorEnv(cfg)
    actions = demos["actions"][0].copy()
    actions[:, -1] = 0.0                                     # finger target: closed throughout
    key = jnp.asarray(demos["reset_keys"][0])
    rep = jax.jit(lambda a: rollout_actions(world, key, 0, a))(jnp.asarray(actions))
    state = world.reset(key, 0)
    ref = c_rollout(world, demos["reset_keys"][0], 0, actions,
                    np.asarray(state.data.mocap_pos), np.asarray(state.data.qpos))
    np.testing.assert_array_equal(np.asarray(rep["grasped"]), ref["grasped"])
    if on_close:
        assert not np.asarray(rep["grasped"]).any() and float(rep["success"]) == 0.0
    else:
        assert np.asarray(rep["grasped"]).any()
    # the demo itself (gripper open on arrival, closing at the handle) grasps and opens
    assert demos["grasped"][0].any() and demos["success"][0] == 1.0


def test_replay_is_deterministic(env):
    """Replaying a demo's actions from its reset key reproduces the recorded joints."""
    demos, rep = expert_demos(), cross_replay()
    rows = 3 * np.arange(len(demos["door_type"])) + demos["door_type"]
    np.testing.assert_allclose(rep["joints"][rows], demos["joints"], atol=1e-5)
    # Images come from a differently fused XLA program: allow rare off-by-one rounding (on a
    # GPU also a few edge pixels, tests/tolerances.py).
    tolerances.assert_images_match(rep["images"][rows], demos["images"], max_diff=1,
                                   max_fraction=1e-3)


def test_reset_images_identical_across_types_and_differ_once_door_moves(env):
    demos = expert_demos()
    per_type = len(demos["door_type"]) // 3
    for i in range(per_type):
        push, pull, slide = (demos["images"][k * per_type + i] for k in range(3))
        np.testing.assert_array_equal(push[0], pull[0])
        np.testing.assert_array_equal(push[0], slide[0])
        # Door moved: the three types look different at the end, and differ from the start.
        final = [x[-1].astype(int) for x in (push, pull, slide)]
        for a in range(3):
            assert np.abs(final[a] - push[0]).mean() > 2.0
            for b in range(a + 1, 3):
                assert np.abs(final[a] - final[b]).mean() > 2.0


def test_different_keys_give_different_worlds(env):
    demos = expert_demos()
    assert not np.array_equal(demos["images"][0, 0], demos["images"][1, 0])
    assert not np.allclose(demos["joints"][0, 0], demos["joints"][1, 0])


def test_render_shape_and_content_at_other_size():
    """A non-square-free sanity check of the camera: the scene is in view at 24x24."""
    from envs import camera
    env24 = DoorEnv(DoorConfig(image_size=24))
    data = jax.jit(env24.initial_data)(jax.random.PRNGKey(1), jnp.int32(0))
    img = np.asarray(jax.jit(lambda d: camera.render(env24.mjx_model, d,
                                                     env24.config.camera_config))(data))
    assert img.shape == (24, 24, 3) and img.dtype == np.uint8
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 20  # shaded, not a flat fill
    door_blue = (img[..., 2] > img[..., 0] + 40)
    robot_orange = (img[..., 0] > img[..., 2] + 60)
    assert door_blue.mean() > 0.05 and robot_orange.mean() > 0.005


def test_unrolled_substeps_give_the_same_physics():
    """substep_unroll only changes the loop's shape: the state after a step is the same."""
    phys = PhysicsConfig(substeps=2)  # unroll 2 compiles two substep bodies, not 4
    cfg = DoorConfig(render=False, physics=phys)
    action = jnp.asarray([0.1, 0.7, -1.7, 0.9, 0.01])
    out = []
    for unroll in (1, 2):
        env = DoorEnv(DoorConfig(render=False,
                                 physics=dataclasses.replace(phys, substep_unroll=unroll)))
        state = jax.jit(lambda k, env=env: env.step(env.reset(k, 1), action))(
            jax.random.PRNGKey(0))
        out.append(np.asarray(state.data.qpos))
    np.testing.assert_allclose(out[0], out[1], atol=1e-6)
    start = DoorEnv(cfg).reset(jax.random.PRNGKey(0), 1).data.qpos
    assert np.abs(out[0] - np.asarray(start)).max() > 1e-3


def test_render_qpos_gives_the_recorded_frames(env):
    """A demo's own frames from its replayed qpos and door placement alone (kinematics and the
    one-pass camera; the episode drew them with the split camera after each step)."""
    demos, rep = expert_demos(), cross_replay()
    demo = 4  # a slide demo: the door moves in the frame
    k = int(demos["door_type"][demo])
    mocap = jax.jit(env.initial_data)(jnp.asarray(demos["reset_keys"][demo]), k).mocap_pos
    render = jax.jit(jax.vmap(env.render_qpos, in_axes=(0, None)))
    frames = np.asarray(render(jnp.asarray(rep["qpos"][3 * demo + k]), mocap))
    assert frames.shape == demos["images"][demo].shape and frames.dtype == np.uint8
    tolerances.assert_images_match(frames, demos["images"][demo], max_diff=1)
    assert np.abs(demos["images"][demo][-1].astype(int) - demos["images"][demo][0]).max() > 50
    with pytest.raises(ValueError, match="render_qpos needs qpos"):
        env.render_qpos(jnp.zeros(3), mocap)


def test_episode_frames_are_the_one_pass_camera_bitwise(env):
    """Batched reset + steps: each frame (episode-static geoms cast at reset, moving ones per
    step) equals `camera.render` of the same data, which casts every geom."""
    from envs import camera
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    types = jnp.arange(3, dtype=jnp.int32)
    reach = jnp.asarray([0.3, -0.4, 0.5, 0.3, -0.04])
    actions = jnp.asarray(env.config.start_pose) + jnp.asarray([[0.5], [1.0]]) * reach  # [2, J]

    def episodes(keys, types):  # scan over the batched step: frames and data [T + 1, B, ...]
        state = jax.vmap(env.reset)(keys, types)

        def body(s, a):
            s = jax.vmap(env.step, (0, None))(s, a)
            return s, (s.obs["image"], s.data)

        _, (images, datas) = jax.lax.scan(body, state, actions)
        first = jax.tree_util.tree_map(lambda x: x[None], (state.obs["image"], state.data))
        return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), first,
                                      (images, datas))

    images, datas = jax.jit(episodes)(keys, types)               # [T + 1, 3, H, W, 3], data
    render = jax.jit(jax.vmap(jax.vmap(
        lambda d: camera.render(env.mjx_model, d, env.config.camera_config))))
    np.testing.assert_array_equal(np.asarray(images), np.asarray(render(datas)))
    assert np.abs(np.asarray(images[-1], int) - np.asarray(images[0], int)).max() > 50


def test_static_cast_keeps_the_planes_test_out_of_constant_folding(env):
    """The floor is an infinite plane: its in-rectangle test is all-true at compile time, and
    XLA folded its reduction over the whole batch (tens of seconds at evaluation batches).
    With the plane's size behind a barrier the compiled batched cast still holds that
    reduction (a pred-valued reduce); the per-step cast, which tests no plane, has no
    barrier."""
    import re
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    data = jax.jit(jax.vmap(env.initial_data))(keys, jnp.zeros(2, jnp.int32))
    hlo = jax.jit(jax.vmap(env.static_hits)).lower(data).compile().as_text()
    assert re.search(r"= pred\[[0-9,]+\]\S* reduce\(", hlo)
    state = jax.eval_shape(jax.vmap(env.reset), keys, jnp.zeros(2, jnp.int32))
    step = jax.jit(jax.vmap(env.step)).lower(state, jax.ShapeDtypeStruct((2, 5), jnp.float32))
    assert "optimization_barrier" not in step.as_text()
