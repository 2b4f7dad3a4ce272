"""The junction world and its expert: walls and exits, the hidden type, the demos, the
one-step ambiguity at the junction, purity under jit/vmap, pictures and the figure."""
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import junction_expert as expert
from envs.junction import TYPES, JunctionConfig, JunctionEnv, batched_rollout_actions, type_index
from fsrnn_jax.analysis import events
from fsrnn_jax.normalize import JointNormalizer

PER_TYPE = 5  # the paper's count
SEED = 0


@functools.cache
def env() -> JunctionEnv:
    return JunctionEnv()


@functools.cache
def demos() -> dict:
    return expert.make_demos(env(), jax.random.PRNGKey(SEED), PER_TYPE)


@functools.cache
def cross_replay() -> dict:
    """Every demo's actions replayed from its reset key on every type: row 3 n + k is demo n
    on type k; adds 'source' and 'replay_type' [B]."""
    d = demos()
    N = len(d["door_type"])
    keys = np.repeat(d["reset_keys"], 3, axis=0)
    types = np.tile(np.arange(3, dtype=np.int32), N)
    actions = np.repeat(d["actions"], 3, axis=0)
    out = jax.device_get(jax.jit(batched_rollout_actions(env()))(keys, types, actions))
    out = {k: np.asarray(v) for k, v in out.items()}
    out["source"] = np.repeat(d["door_type"], 3)
    out["replay_type"] = types
    return out


def _reference_step(pos, target, exit_type, cfg):
    """Slow reference of one control step in plain numpy (float64): the speed-limited move,
    then the nearest point of the approach and the open exit found by sampling both segments
    densely (no shared code with the env)."""
    L = cfg.arm_length
    target = np.clip(target, -L, L)
    d = target - pos
    dist = np.linalg.norm(d)
    q = target if dist <= cfg.max_step else pos + d * cfg.max_step / dist
    s = np.linspace(0.0, L, 200_001)[:, None]
    ends = {0: (0.0, L), 1: (L, 0.0), 2: (0.0, -L)}
    pts = np.concatenate([s * np.array([-1.0, 0.0]), s * np.array(ends[exit_type])])
    return pts[np.argmin(np.sum((pts - q) ** 2, axis=1))]


# ----------------------------------------------------------------------------- API and config

def test_properties_and_bounds():
    e = env()
    assert e.num_joints == e.action_size == 4
    assert e.joint_names == ("x", "y", "vx", "vy")
    L, v = e.config.arm_length, e.config.max_speed
    np.testing.assert_allclose(e.joint_low, [-L, -L, -v, -v])
    np.testing.assert_allclose(e.joint_high, [L, L, v, v])
    assert TYPES == ("left", "straight", "right")
    # the demos normalise into the model's range
    norm = JointNormalizer.from_bounds(e.joint_low, e.joint_high)
    x = np.asarray(norm.normalize(jnp.asarray(demos()["joints"])))
    assert x.min() >= -0.9 - 1e-5 and x.max() <= 0.9 + 1e-5


def test_config_roundtrip_and_errors():
    cfg = JunctionConfig(demo_steps=40, start_noise=0.02)
    assert JunctionConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ValueError, match="unknown keys"):
        JunctionConfig.from_dict({"image_size": 8, "camera": {}})
    for kw, match in ((dict(max_step=0.0), "max_step must be > 0"),
                      (dict(demo_steps=0), "demo_steps must be an int >= 1"),
                      (dict(start_x=0.1), "start range"),
                      (dict(success_opening=1.5), "success_opening")):
        with pytest.raises(ValueError, match=match):
            JunctionConfig(**kw)
    with pytest.raises(ValueError, match="wait_steps must be an int >= 0"):
        expert.ExpertConfig(wait_steps=-1)
    with pytest.raises(ValueError, match="approach_steps=2 is too few"):
        expert.make_demos(env(), jax.random.PRNGKey(0), 1, expert.ExpertConfig(approach_steps=2))


def test_bad_type_and_action_raise():
    e = env()
    key = jax.random.PRNGKey(0)
    for bad in ("up", 3, -1, 1.5):
        with pytest.raises(ValueError, match="left"):
            jax.eval_shape(lambda k, bad=bad: e.reset(k, bad), key)
    assert int(type_index("right")) == 2 and int(type_index(np.int64(1))) == 1
    state = jax.eval_shape(lambda k: e.reset(k, "left"), key)
    for shape in ((2,), (2, 4)):
        with pytest.raises(ValueError, match=r"\(4,\)"):
            jax.eval_shape(e.step, state, jnp.zeros(shape))


def test_state_layout():
    state = env().reset(jax.random.PRNGKey(0), 0)
    assert set(state.obs) == {"joints"}  # no camera, and no type
    assert state.obs["joints"].shape == (4,) and state.obs["joints"].dtype == jnp.float32
    assert set(state.metrics) == {"opening", "success"}
    assert {"door_type", "grasped", "step", "key"} <= set(state.info)
    assert state.data.qpos.shape == (4,) and state.data.mocap_pos.shape == (1, 3)


# ----------------------------------------------------------------------------- dynamics

def _at_junction(e, exit_type):
    """A state at rest at the junction (the demos' branch state) for this type."""
    s = e.reset(jax.random.PRNGKey(1), exit_type)
    return s.replace(data=s.data.replace(qpos=jnp.zeros(4, jnp.float32)))


def test_closed_exit_stops_the_body_at_the_junction_open_exit_lets_it_through():
    e = env()
    step = jax.jit(e.step)
    L, s = e.config.arm_length, e.config.max_step
    for k in range(3):
        for push in range(3):
            state = _at_junction(e, k)
            direction = np.array([[0, 1], [1, 0], [0, -1]][push], np.float32)
            for n in range(6):  # push at full speed (and beyond it) along exit `push`
                target = np.concatenate([direction * 2 * s * (n + 1), [0, 0]])
                state = step(state, jnp.asarray(target, jnp.float32))
                j = np.asarray(state.obs["joints"])
                if push != k:  # stopped at the mouth, exactly the branch state
                    np.testing.assert_array_equal(j, np.zeros(4))
                    assert float(state.metrics["opening"]) == 0.0
                    assert bool(state.info["grasped"])
            if push == k:
                np.testing.assert_allclose(j[:2], L * direction, atol=1e-6)  # at the far end
                assert float(state.metrics["opening"]) == 1.0
                assert float(state.metrics["success"]) == 1.0
            else:
                assert float(state.metrics["success"]) == 0.0


def test_speed_limit_and_walls():
    e = env()
    step = jax.jit(e.step)
    cfg = e.config
    state = e.reset(jax.random.PRNGKey(2), 1)
    p0 = np.asarray(state.obs["joints"][:2])
    # a far target straight ahead: exactly max_step, velocity = max_speed
    j = np.asarray(step(state, jnp.asarray([0.9, 0.0, 0.0, 0.0])).obs["joints"])
    np.testing.assert_allclose(j[0] - p0[0], cfg.max_step, rtol=1e-5)
    np.testing.assert_allclose(j[2], cfg.max_speed, rtol=1e-4)
    # a target off the corridor: the wall keeps the body on it (y stays 0) and slides it
    j = np.asarray(step(state, jnp.asarray([p0[0] + 0.1, 0.5, 0.0, 0.0])).obs["joints"])
    assert j[1] == 0.0 and j[0] > p0[0]
    # backwards past the corridor's end: stopped at it
    for _ in range(5):
        state = step(state, jnp.asarray([-5.0, 0.0, 0.0, 0.0]))
    assert float(state.obs["joints"][0]) == -cfg.arm_length
    assert not bool(state.info["grasped"])


def test_step_matches_a_slow_reference():
    """Random positions on the map and random targets: the env's step against a numpy
    reference that finds the nearest free point by sampling the corridors."""
    e = env()
    cfg = e.config
    rng = np.random.default_rng(0)
    L = cfg.arm_length
    n = 300
    k = rng.integers(0, 3, n)
    along = rng.uniform(0, L, n)
    on_exit = rng.random(n) < 0.5  # start on the approach or on the open exit
    dirs = np.array([[0, 1], [1, 0], [0, -1]], float)
    pos = np.where(on_exit[:, None], along[:, None] * dirs[k],
                   along[:, None] * np.array([-1.0, 0.0]))
    pos[rng.random(n) < 0.15] = 0.0  # some at the junction
    targets = pos + rng.normal(0, 0.3, (n, 2))
    targets[rng.random(n) < 0.1] *= 4  # some beyond the map

    def one(p, t, kk):
        s = _at_junction(e, kk)
        s = s.replace(data=s.data.replace(qpos=jnp.concatenate([p, jnp.zeros(2)])))
        return e.step(s, jnp.concatenate([t, jnp.zeros(2)])).obs["joints"]

    got = np.asarray(jax.jit(jax.vmap(one))(jnp.asarray(pos, jnp.float32),
                                            jnp.asarray(targets, jnp.float32),
                                            jnp.asarray(k, jnp.int32)))
    ref = np.stack([_reference_step(pos[i].astype(np.float32).astype(float),
                                    targets[i].astype(np.float32).astype(float), int(k[i]), cfg)
                    for i in range(n)])
    np.testing.assert_allclose(got[:, :2], ref, atol=2e-5)
    np.testing.assert_allclose(got[:, 2:], (ref - pos) / cfg.control_dt, atol=2e-3)


def test_reset_and_step_are_pure_and_batch_independent():
    e = env()
    keys = jax.random.split(jax.random.PRNGKey(4), 6)
    types = jnp.asarray([0, 1, 2, 0, 1, 2], jnp.int32)
    actions = jax.random.uniform(jax.random.PRNGKey(5), (6, 4), minval=-1, maxval=1)

    def run(k, d, a):
        s = e.reset(k, d)
        return e.step(e.step(s, a), a)

    batched = jax.jit(jax.vmap(run))(keys, types, actions)
    again = jax.jit(jax.vmap(run))(keys, types, actions)
    for i in range(6):
        single = run(keys[i], types[i], actions[i])  # eager, unbatched
        row = [leaf[i] for leaf in jax.tree_util.tree_leaves(batched)]
        for a, b in zip(jax.tree_util.tree_leaves(single), row, strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
    for a, b in zip(jax.tree_util.tree_leaves(batched), jax.tree_util.tree_leaves(again),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(batched.info["step"][0]) == 2


# ----------------------------------------------------------------------------- hidden type

def test_type_never_reaches_the_observation():
    e = env()
    keys = jax.random.split(jax.random.PRNGKey(6), 8)
    obs = jax.jit(jax.vmap(jax.vmap(lambda k, d: e.reset(k, d).obs["joints"], (None, 0)),
                           (0, None)))(keys, jnp.arange(3, dtype=jnp.int32))  # [8, 3, 4]
    obs = np.asarray(obs)
    np.testing.assert_array_equal(obs, np.repeat(obs[:, :1], 3, axis=1))
    assert len(np.unique(obs[:, 0, 0])) == 8  # the key moves the start
    # stepped with the same actions, the types stay identical until the junction is left
    d = demos()
    td = expert.departure_step()
    for i in range(PER_TYPE):
        rows = [k * PER_TYPE + i for k in range(3)]
        for r in rows[1:]:
            np.testing.assert_array_equal(d["joints"][r, :td + 1], d["joints"][rows[0], :td + 1])
            np.testing.assert_array_equal(d["actions"][r, :td], d["actions"][rows[0], :td])
        nxt = d["joints"][rows, td + 1]
        assert min(np.abs(nxt[a] - nxt[b]).max() for a in range(3) for b in range(a)) > 0.3


# ----------------------------------------------------------------------------- expert

def test_demos_succeed_with_the_door_worlds_layout():
    d = demos()
    N, T = 3 * PER_TYPE, env().config.demo_steps
    assert d["joints"].shape == d["actions"].shape == (N, T, 4)
    assert d["joints"].dtype == d["actions"].dtype == np.float32
    assert d["opening"].shape == d["grasped"].shape == (N, T) and d["grasped"].dtype == bool
    assert d["reset_keys"].shape == (N, 2) and d["reset_keys"].dtype == np.uint32
    np.testing.assert_array_equal(d["door_type"], np.repeat(np.arange(3), PER_TYPE))
    assert "images" not in d
    assert np.all(d["success"] == 1), expert.summarize(d)
    assert np.all(d["opening"][:, 0] == 0) and np.all(d["opening"][:, -1] == 1)
    # the action is the next observation: a model that predicts it reproduces the demo
    np.testing.assert_allclose(d["actions"][:, :-1], d["joints"][:, 1:], atol=1e-5)
    # constant approach speed, then at rest at the junction, then full speed
    cfg, ecfg = env().config, expert.ExpertConfig()
    v = np.linalg.norm(d["joints"][:, :, 2:], axis=-1)
    na, td = ecfg.approach_steps, expert.departure_step(ecfg)
    np.testing.assert_allclose(v[:, 1:na + 1], v[:, 1:2].repeat(na, 1), rtol=1e-4)
    assert np.all(v[:, na + 1:td + 1] == 0)
    np.testing.assert_allclose(v[:, td + 1], cfg.max_speed, rtol=1e-4)
    # replay from the stored key: the same episodes, each succeeding on its own type only
    rep = cross_replay()
    own = rep["source"] == rep["replay_type"]
    np.testing.assert_allclose(rep["joints"][own], d["joints"], atol=1e-6)
    assert np.all(rep["success"][own] == 1) and np.all(rep["success"][~own] == 0)


def test_a_body_stopped_by_a_closed_exit_is_in_the_branch_state():
    d, rep = demos(), cross_replay()
    td = expert.departure_step()
    own = rep["source"] == rep["replay_type"]
    wrong = rep["joints"][~own]  # [B, T, 4]: the demo's actions on a closed exit
    assert np.all(rep["opening"][~own] == 0)
    # from the departure on the body stays at the junction at rest: the branch observation
    branch = d["joints"][0, td]
    np.testing.assert_array_equal(branch, np.zeros(4))
    np.testing.assert_array_equal(wrong[:, td:], np.zeros_like(wrong[:, td:]))
    # the events of the diagnostics: grasped from arrival on; stalled after the demos' onset
    ecfg = expert.ExpertConfig()
    g = events.grasp_steps(d["grasped"][:, 1:])  # events read the state after step t
    np.testing.assert_array_equal(g, ecfg.approach_steps - 1)
    ev = events.episode_events_batch(d["grasped"][:, 1:], d["opening"][:, 1:], d["success"])
    np.testing.assert_array_equal(ev["onset"], td)
    np.testing.assert_array_equal(ev["delay"], ecfg.wait_steps + 1)
    assert not ev["recovery"].any() and not ev["regrasp"].any()
    never = np.zeros_like(rep["opening"][~own][:, 1:])                  # a closed exit: no success
    stalled = events.step_classes(rep["grasped"][~own][:, 1:], rep["opening"][~own][:, 1:],
                                  never)["stalled"]
    # stalled from the first step at which the demos are moving (their onset is the last
    # step before the events' stalled window opens)
    assert td + 1 == g[0] + events.STALL_AFTER_GRASP
    assert stalled[:, td + 1:].all() and not stalled[:, :td + 1].any()
    opened = d["opening"][:, 1:] >= JunctionConfig().success_opening
    demo_classes = events.step_classes(d["grasped"][:, 1:], d["opening"][:, 1:], opened)
    assert not demo_classes["stalled"].any()                  # a demo never stalls
    assert demo_classes["moving"][:, td].all() and demo_classes["holding"][:, -1].all()


def test_junction_ambiguity_is_large_against_the_floor_and_the_demos_elsewhere():
    amb = expert.one_step_ambiguity(env(), demos())
    for g in ("position", "velocity"):
        assert amb["floor_ratio"][g] >= 10, (g, amb["junction_min"][g])
        assert amb["ratio"][g] >= 10, (g, amb["junction_min"][g], amb["elsewhere_max"][g])
        assert amb["elsewhere_max"][g] > 0  # the start noise is real timing noise
        # ambiguous at the departure step and nowhere else
        spread = amb["type_spread"][g]
        td = amb["departure_step"]
        assert np.all(np.nan_to_num(np.delete(spread, td, axis=1), nan=0.0) < 1e-9)
        assert np.all(spread[:, td] >= 10 * expert.INPUT_NOISE_STD)


# ----------------------------------------------------------------------------- pictures

def test_render_qpos_draws_the_body_and_not_the_type():
    e = env()
    S = e.config.image_size
    render = jax.jit(jax.vmap(e.render_qpos, in_axes=(0, None)))
    qpos = jnp.asarray([[-0.9, 0, 0, 0], [0, 0, 0, 0], [0, 0.8, 0, 0], [0.8, 0, 1, 0]],
                       jnp.float32)
    img = np.asarray(render(qpos, jnp.zeros((1, 3))))
    assert img.shape == (4, S, S, 3) and img.dtype == np.uint8
    orange = (img[..., 0] > 200) & (img[..., 2] < 80)  # [4, S, S]
    assert np.all(orange.sum((1, 2)) > 0)
    centres = [np.argwhere(o).mean(0) for o in orange]  # (row, col)
    assert centres[0][1] < centres[1][1] < centres[3][1]  # further right
    assert centres[2][0] < centres[1][0]  # further up
    with pytest.raises(ValueError, match="render_qpos needs qpos"):
        e.render_qpos(jnp.zeros(2), jnp.zeros((1, 3)))
    frames = expert.demo_images(e, demos()["joints"][:2, :3])
    assert frames.shape == (2, 3, S, S, 3)


def test_plot_demos_writes_the_figure(tmp_path):
    path = expert.plot_demos(env(), demos(), str(tmp_path / "fig" / "junction_demos.png"))
    with open(path, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_a_dataset_names_its_world_by_its_types():
    from envs import worlds
    assert worlds.of_types(["left", "straight", "right"]).name == "junction"
    assert worlds.of_types(("push", "pull", "slide")).name == "door"
    assert worlds.of_types(["up", "down"]) is None  # data of no world here
