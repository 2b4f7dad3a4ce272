"""The pipeline's pieces against independent references: member training against the
single-run trainer, the multi-model multi-member evaluator against the single-policy one, and
the demo-placement episodes against the demonstrations' own reset states."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tolerances

from fsrnn_jax import cae as cae_lib
from fsrnn_jax import closed_loop, compile_time, models, pipeline
from fsrnn_jax import foresight as foresight_lib
from fsrnn_jax import train as train_lib
from fsrnn_jax.normalize import JointNormalizer
from tests.conftest_env import expert_demos, small_env

STEPS = 8


def test_members_train_as_their_single_runs():
    """Member g of one vmapped program = train.train on member g's own data and seed."""
    xs = jax.random.uniform(jax.random.PRNGKey(3), (3, 4, 9, 5), minval=-0.8, maxval=0.8)
    cfg = models.ModelConfig(model="fsrnn", input_dim=5, joint_dim=2, hidden=8,
                             foresight=foresight_lib.ForesightConfig(n=3, horizon=2))
    tcfg = train_lib.TrainConfig(epochs=5)
    seeds = (0, 4, 0)   # a seed may repeat across members with other data
    seen = []
    params, opt_state, hist = pipeline.train_models(
        xs, cfg, tcfg, seeds, ckpt_every=2, on_checkpoint=lambda e, p, o: seen.append(e))
    assert seen == [0, 2, 4, 5] and len(hist) == 5
    for g, seed in enumerate(seeds):
        st, h = train_lib.train(xs[g], cfg, dataclasses.replace(tcfg, seed=seed),
                                progress=False)
        mine = jax.tree_util.tree_leaves(params)
        for a, b in zip(mine, jax.tree_util.tree_leaves(st.params), strict=True):
            a = a[g]
            np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-5)
        np.testing.assert_allclose([r["loss"][g] for r in hist], [r["loss"] for r in h],
                                   rtol=1e-4)
    with pytest.raises(ValueError, match="2 members but 3 seeds"):
        pipeline.train_models(xs[:2], cfg, tcfg, seeds, ckpt_every=2)


def _member_policy(env, model, seed):
    cae_cfg = cae_lib.CAEConfig(image_size=env.config.image_size, feature_dim=4, channels=(8, 8))
    norm = JointNormalizer.from_bounds(env.joint_low, env.joint_high)
    cfg = models.ModelConfig(model=model, input_dim=norm.dim + 4, joint_dim=norm.dim, hidden=16,
                             foresight=foresight_lib.ForesightConfig(n=3, horizon=2))
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    return cfg, cae_cfg, norm, models.init_params(k1, cfg), cae_lib.init_params(k2, cae_cfg)


def _case_branches(lowered) -> list[int]:
    """The branch count of every ``stablehlo.case`` (a ``lax.switch`` or unbatched ``lax.cond``)
    in a lowered program; the fused loop has no other than the model switch."""
    counts = []

    def walk(op):
        if op.operation.name == "stablehlo.case":
            counts.append(len(op.operation.regions))
        for region in op.operation.regions:
            for block in region.blocks:
                for o in block.operations:
                    walk(o)
    walk(lowered.compiler_ir("stablehlo").operation)
    return counts


def test_multi_evaluator_equals_single_policy_evaluator():
    """Model i of the union program = the single-policy evaluator of model i; a config listed
    twice (an evaluation-only variant of a model's config) runs the same branch."""
    env = small_env()
    members = [_member_policy(env, "fsrnn", s) for s in (0, 1)]
    cfg_f, cae_cfg, norm = members[0][:3]
    cfg_r = dataclasses.replace(cfg_f, model="rnn")
    spec = closed_loop.PolicySpec(cfg_f, cae_cfg, norm)
    stack = lambda i: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[m[i] for m in members])  # noqa
    keys, types = pipeline.random_episode_keys([5, 6], 1, [0, 1])        # [3, 2, 2, 2], [3]
    assert keys.shape == (3, 2, 2, 2)
    ev = pipeline.make_evaluator(env, spec, [cfg_r, cfg_f, cfg_f], STEPS)
    assert _case_branches(ev.lower(pipeline.eval_params(1, stack(3), stack(4)), keys,
                                   types)) == [2]
    out = jax.device_get(ev(pipeline.eval_params(1, stack(3), stack(4)), keys, types))
    again = jax.device_get(ev(pipeline.eval_params(2, stack(3), stack(4)), keys, types))
    for k in out:
        np.testing.assert_array_equal(again[k], out[k], err_msg=k)
    single = closed_loop.make_evaluator(env, spec, STEPS)
    for g, m in enumerate(members):
        ref = jax.device_get(single({"rnn": m[3], "cae": m[4]}, keys[:, g], types))
        for k in ("mean", "var", "joints", "chosen", "noise_std"):
            np.testing.assert_allclose(out[k][g], ref[k], rtol=1e-4, atol=1e-5, err_msg=k)
    # model 0 (rnn) runs on the union structure: its variance head is ignored (const 1)
    rnn = jax.device_get(ev(pipeline.eval_params(0, stack(3), stack(4)), keys, types))
    np.testing.assert_array_equal(rnn["var"], 1.0)


def test_noise_std_is_an_argument_of_the_evaluator_not_a_constant():
    """noise_rnn in the multi-model evaluator = the single-policy evaluator with that std in
    its config; two stds compile to the same program (so it is cached across them). Listed
    after a noise_rnn of another std (the study's noise-matched variant), it shares that
    one's branch and runs with its own std, or with one passed with the call."""
    env = small_env()
    member = _member_policy(env, "noise_rnn", 0)
    cfg, cae_cfg, norm = member[:3]
    keys, types = pipeline.random_episode_keys([5], 1, [0])
    stack = lambda i: jax.tree_util.tree_map(lambda a: a[None], member[i])  # noqa: E731
    params = pipeline.eval_params(1, stack(3), stack(4))
    evs = {}
    for std in (0.3, 0.05):
        c = dataclasses.replace(cfg, hidden_noise_std=std)
        other = dataclasses.replace(c, hidden_noise_std=1.0)
        evs[std] = pipeline.make_evaluator(env, closed_loop.PolicySpec(c, cae_cfg, norm),
                                           [other, c], STEPS)
    lowered = {std: ev.lower(params, keys, types) for std, ev in evs.items()}
    assert _case_branches(lowered[0.3]) == []  # one branch: lax.switch emits no conditional
    assert lowered[0.3].as_text() == lowered[0.05].as_text()
    # one compiled program (std 0.05's), run at its own std and at 0.3 passed with the call
    ev = evs[0.05]
    own = jax.device_get(ev(params, keys, types))
    given = jax.device_get(ev(pipeline.eval_params(1, stack(3), stack(4), [1.0, 0.3]),
                              keys, types))
    c = dataclasses.replace(cfg, hidden_noise_std=0.3)
    single = closed_loop.make_evaluator(env, closed_loop.PolicySpec(c, cae_cfg, norm), STEPS)
    ref = jax.device_get(single({"rnn": member[3], "cae": member[4]}, keys[:, 0], types))
    for k in ("mean", "joints"):
        np.testing.assert_allclose(given[k][0], ref[k], rtol=1e-4, atol=1e-5, err_msg=k)
    assert np.abs(own["mean"] - given["mean"]).max() > 1e-3   # the std reaches the program
    # without stds passed, each model runs at its config's: the shared branch's second
    # noise_rnn at 0.05, not at the first one's 1.0
    np.testing.assert_allclose(own["mean"], jax.device_get(ev(pipeline.eval_params(
        1, stack(3), stack(4), [1.0, 0.05]), keys, types))["mean"], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="one std per model"):
        ev(pipeline.eval_params(1, stack(3), stack(4), [0.3]), keys, types)
    # a config whose std is not known yet (NaN): every call must pass the stds
    unknown = dataclasses.replace(cfg, hidden_noise_std=float("nan"))
    later = pipeline.make_evaluator(env, closed_loop.PolicySpec(cfg, cae_cfg, norm),
                                    [cfg, unknown], STEPS)
    with pytest.raises(ValueError, match="noise std undefined"):
        later(pipeline.eval_params(1, stack(3), stack(4)), keys, types)


def test_random_keys_shared_within_a_set():
    keys, types = pipeline.random_episode_keys([7, 8], 2, [0, 0, 1])
    np.testing.assert_array_equal(keys[:, 0], keys[:, 1])
    assert not np.array_equal(keys[:, 0], keys[:, 2])
    ref, ref_types = closed_loop.episode_keys(7, 2)
    k_env, k_model = jax.vmap(closed_loop.split_episode_key)(ref)
    np.testing.assert_array_equal(keys[:, 0, 0], k_env)
    np.testing.assert_array_equal(keys[:, 0, 1], k_model)
    np.testing.assert_array_equal(types, ref_types)


def test_demo_episodes_start_from_the_demos_reset_states():
    """An episode of the demo distribution resets from its demo's own reset key: the same
    placement and start pose, hence the demo's first joints and frame.

    The key and the joints are compared exactly on every backend, the frame too on the CPU.
    On a GPU the demos' batched program and this unbatched reset are different XLA programs,
    and at TF32 (a GPU's default matmul precision) they rounded the camera's ray transforms
    differently: 12% of the frames' values differed, some by up to 106, on an H100 (a TF32
    emulation on the CPU: 10.5%, up to 133). The camera now casts in full float32 on every
    backend (envs/camera.py); what is left is the kinematics' own rounding (the emulation:
    0.02% of the values, off by one), so on a GPU up to a few edge pixels may differ
    (tests/tolerances.py) and every other value must be equal."""
    env = small_env()
    demos = expert_demos()
    keys, types, placement = pipeline.demo_episode_keys([demos["reset_keys"]], 2, 0, [0])
    per_type = len(demos["door_type"]) // 3
    assert keys.shape == (3 * per_type * 2, 1, 2, 2)
    np.testing.assert_array_equal(np.bincount(types), [per_type * 2] * 3)
    spec = closed_loop.PolicySpec(*_member_policy(env, "fsrnn", 0)[:3])
    start = jax.jit(lambda k, d: closed_loop.episode_start(env, spec, k, d)[0])
    frames, firsts = [], []
    for b in range(len(types)):
        # demo i of each type shares its placement; take the demo of this episode's type
        n = int(np.flatnonzero(demos["door_type"] == types[b])[placement[b]])
        k_env, _ = closed_loop.split_episode_key(jnp.asarray(keys[b, 0]))
        np.testing.assert_array_equal(np.asarray(k_env), demos["reset_keys"][n])
        s = start(jnp.asarray(keys[b, 0]), jnp.int32(types[b]))
        np.testing.assert_array_equal(np.asarray(s.obs["joints"]), demos["joints"][n, 0])
        frames.append(np.asarray(s.obs["image"]))
        firsts.append(demos["images"][n, 0])
    tolerances.assert_images_match(np.stack(frames), np.stack(firsts))
    # the repeats differ only in the model key
    np.testing.assert_array_equal(keys[0, 0, 0], keys[1, 0, 0])
    assert not np.array_equal(keys[0, 0, 1], keys[1, 0, 1])


def test_encoding_another_sets_images_compiles_nothing():
    """The encoder compiles once per CAE config and chunk shape: a second demo set, with its
    own CAE parameters, runs the first one's programs; the features are the encoder's (both
    computed in full float32: chunked and whole, TF32 convolutions differ by ~1e-4 on a GPU)."""
    cfg = cae_lib.CAEConfig(image_size=16, feature_dim=3, channels=(4, 4))
    p1, p2 = (cae_lib.init_params(jax.random.PRNGKey(k), cfg) for k in (0, 1))
    images = np.random.default_rng(0).integers(0, 256, (2, 5, 16, 16, 3), np.uint8)
    joints = np.zeros((2, 5, 2), np.float32)
    norm = JointNormalizer.from_bounds(-np.ones(2), np.ones(2))
    with tolerances.full_float32():
        x1 = pipeline.encode_sequences(p1, cfg, norm, images, joints, chunk=4)  # chunks 4, 4, 2
        with compile_time.measure() as c:
            x2 = pipeline.encode_sequences(p2, cfg, norm, images, joints, chunk=4)
        assert c.programs == 0, c.names
        for p, x in ((p1, x1), (p2, x2)):
            np.testing.assert_allclose(np.asarray(x)[..., 2:], np.asarray(
                cae_lib.encode(p, cfg, images)), **tolerances.tol(rtol=1e-5, atol=1e-6))
    assert np.abs(np.asarray(x1) - np.asarray(x2)).max() > 1e-3
