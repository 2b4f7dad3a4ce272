"""The fused closed loop against a plain Python loop, batch independence, and no recompiles."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tolerances

from envs.door import DoorConfig, DoorEnv
from fsrnn_jax import cae as cae_lib
from fsrnn_jax import closed_loop, models
from fsrnn_jax.normalize import JointNormalizer

STEPS = 12


@pytest.fixture(scope="module")
def env():
    return DoorEnv(DoorConfig(image_size=16))


def _policy(env, model, seed):
    cae_cfg = cae_lib.CAEConfig(image_size=16, feature_dim=4, channels=(8, 8))
    norm = JointNormalizer.from_bounds(env.joint_low, env.joint_high)
    cfg = models.ModelConfig(model=model, input_dim=norm.dim + 4, joint_dim=norm.dim, hidden=16)
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    spec = closed_loop.PolicySpec(cfg, cae_cfg, norm)
    return spec, {"rnn": models.init_params(k1, cfg), "cae": cae_lib.init_params(k2, cae_cfg)}


@pytest.fixture(scope="module")
def fsrnn(env):
    spec, params = _policy(env, "fsrnn", 0)
    return spec, params, closed_loop.make_evaluator(env, spec, STEPS)


@pytest.fixture(scope="module")
def episodes():
    keys, types = closed_loop.episode_keys(3, 2)  # 6 episodes, 2 per type
    return keys, types


@pytest.fixture(scope="module")
def batch_out(fsrnn, episodes):
    spec, params, fn = fsrnn
    idx = np.array([0, 2, 4, 5])
    keys, types = episodes
    return idx, jax.device_get(fn(params, keys[idx], types[idx]))


def python_loop_episode(env, spec, params, key, door_type):
    """Reference: one episode, one step at a time, env and model as separate jitted calls."""
    reset = jax.jit(env.reset)
    step = jax.jit(env.step)
    policy = jax.jit(lambda p, c, o, k: closed_loop.policy_step(spec, p, c, o, k))
    k_env, k_model = jax.random.split(key)
    state = reset(k_env, door_type)
    carry = models.init_carry(spec.model)
    rows = []
    for t in range(STEPS):
        carry, action, rec = policy(params, carry, state.obs, jax.random.fold_in(k_model, t))
        state = step(state, action)
        rows.append({"mean": np.asarray(rec["mean"]), "var": np.asarray(rec["var"]),
                     "chosen": int(rec["chosen"]), "action": np.asarray(action),
                     "joints_next": np.asarray(state.obs["joints"]),
                     "opening": float(state.metrics["opening"])})
    return rows


def test_fused_matches_python_loop(env, fsrnn, episodes, batch_out):
    spec, params, _ = fsrnn
    keys, types = episodes
    idx, out = batch_out
    with tolerances.full_float32():  # both programs in full float32 on a GPU (TF32 otherwise)
        if not tolerances.ON_CPU:  # a new evaluator: the fixture's keeps its one program
            out = jax.device_get(closed_loop.make_evaluator(env, spec, STEPS)(
                params, keys[idx], types[idx]))
        refs = {b: python_loop_episode(env, spec, params, keys[idx[b]], types[idx[b]])
                for b in (0, 3)}
    for b in (0, 3):  # a push episode and a slide episode
        ref = refs[b]
        np.testing.assert_allclose(out["mean"][b], np.stack([r["mean"] for r in ref]),
                                   atol=2e-4)
        np.testing.assert_allclose(out["var"][b], np.stack([r["var"] for r in ref]),
                                   rtol=2e-3, atol=1e-6)
        np.testing.assert_array_equal(out["chosen"][b], [r["chosen"] for r in ref])
        np.testing.assert_allclose(out["joints"][b][1:],
                                   np.stack([r["joints_next"] for r in ref])[:-1], atol=2e-4)
        np.testing.assert_allclose(out["opening"][b], [r["opening"] for r in ref], atol=1e-4)


def test_stepper_matches_fused_episode(env, fsrnn, episodes, batch_out):
    """One packed jitted call per step gives the fused program's episode (same key split and
    per-step keys), its state unpacks to a real door State, and a bad key is refused. Both
    run in full float32 (on a GPU the fused episode is rerun so: tests/tolerances.py)."""
    spec, params, _ = fsrnn
    keys, types = episodes
    idx, out = batch_out
    b = 1  # a pull episode
    with tolerances.full_float32():
        if not tolerances.ON_CPU:  # a new evaluator: the fixture's keeps its one program
            out = jax.device_get(closed_loop.make_evaluator(env, spec, STEPS)(
                params, keys[idx], types[idx]))
        stepper = closed_loop.make_stepper(env, spec)
        x = stepper.reset(keys[idx[b]], types[idx[b]])
        assert len(x) < 8  # a handful of buffers, not the ~100 leaves of (State, carry)
        recs = []
        for _ in range(STEPS - 1):
            x, rec = stepper.step(params, x)
            recs.append(jax.device_get(rec))
        x = stepper.step_state(params, x)  # the last step without its record
    state, carry = stepper.unpack(x)
    assert stepper.steps_taken(x) == STEPS
    for k in ("mean", "var", "chosen", "action", "opening", "joints"):
        np.testing.assert_allclose(np.stack([r[k] for r in recs]), out[k][b][:-1], rtol=1e-4,
                                   atol=2e-5, err_msg=k)
    np.testing.assert_allclose(state.metrics["opening"], out["opening"][b][-1], atol=2e-5)
    np.testing.assert_allclose(models.hidden_vector(spec.model, carry["rnn"]),
                               out["hidden"][b][-1], rtol=1e-4, atol=2e-5)
    with pytest.raises(ValueError, match="uint32"):
        stepper.reset(jnp.zeros(2, jnp.int32), 0)


def test_episode_independent_of_batch(fsrnn, episodes, batch_out):
    spec, params, fn = fsrnn
    keys, types = episodes
    idx, out = batch_out
    # Same batch size (no recompile), other company and order.
    idx2 = np.array([5, 1, 3, 0])
    out2 = jax.device_get(fn(params, keys[idx2], types[idx2]))
    for e, b1, b2 in [(0, 0, 3), (5, 3, 0)]:
        assert idx[b1] == e and idx2[b2] == e
        for k in ("mean", "joints", "opening", "hidden"):
            np.testing.assert_allclose(out[k][b1], out2[k][b2], atol=1e-5, err_msg=k)
    assert out["door_type"].tolist() == types[idx].tolist()


def test_params_are_arguments_not_constants(env, fsrnn, episodes, batch_out):
    spec, params, fn = fsrnn
    keys, types = episodes
    idx, out = batch_out
    _, other = _policy(env, "fsrnn", 1)
    out2 = jax.device_get(fn(other, keys[idx], types[idx]))
    assert fn._cache_size() == 1  # a second checkpoint reused the executable
    assert not np.allclose(out["mean"], out2["mean"])  # ...and really used the new params


def test_model_never_sees_door_type(fsrnn, episodes, batch_out):
    """Before the door can move, the model's predictions are identical across door types
    (same key, three types): nothing but the door's response distinguishes them."""
    spec, params, fn = fsrnn
    keys, _ = episodes
    k = jnp.stack([keys[0]] * 4)  # batch of 4 like the other tests: no new compile
    out = jax.device_get(fn(params, k, jnp.array([0, 1, 2, 0], jnp.int32)))
    # step 0 consumes the reset observation only
    np.testing.assert_array_equal(out["mean"][0, 0], out["mean"][1, 0])
    np.testing.assert_array_equal(out["mean"][0, 0], out["mean"][2, 0])


def test_summary_and_keys():
    keys, types = closed_loop.episode_keys(0, 4)
    assert keys.shape == (12, 2) and types.tolist() == [0] * 4 + [1] * 4 + [2] * 4
    with pytest.raises(ValueError, match="episodes per type"):
        closed_loop.episode_keys(0, 0)
    res = {"final_success": np.array([1, 1, 0, 0, 1, 0.]),
           "door_type": np.array([0, 0, 1, 1, 2, 2]),
           "opening": np.zeros((6, 3))}
    s = closed_loop.summarize(res, ("push", "pull", "slide"))
    assert s["success"] == {"push": 1.0, "pull": 0.0, "slide": 0.5, "all": 0.5}
    lo, hi = s["ci95"]["all"]
    assert lo < 0.5 < hi
    # Wilson interval, reference values for 8/10
    lo, hi = s["ci95"]["all"]
    assert (lo, hi) == pytest.approx(closed_loop.wilson_interval(3, 6)[1:])
    _, lo, hi = closed_loop.wilson_interval(8, 10)
    assert abs(lo - 0.4902) < 1e-3 and abs(hi - 0.9433) < 1e-3
