"""Data parallelism: 4 fake CPU devices give the same evaluation and training as one device.

The device count must be fixed before jax is imported, so the comparison runs in a
subprocess with XLA_FLAGS=--xla_force_host_platform_device_count=4. The evaluator is
duck-typed on the env; a tiny pure-JAX stand-in (a damped point per joint, an image drawn from
the joints) keeps compile time to seconds. The padding/sharding logic is the same for the
MJX door world (checked by hand: fsrnn, 16x16 camera, 6 episodes padded to 8 over 4 fake
devices, 6 steps: mean, joints, opening and chosen bitwise equal to one device; see
BENCHMARKS.md).
"""
import os
import subprocess
import sys
import textwrap

import numpy as np

from fsrnn_jax import sharding

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = textwrap.dedent(r'''
    import json, os, sys
    import jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_compilation_cache_dir", os.path.join(os.getcwd(), ".jax_cache"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    from flax import struct
    from fsrnn_jax import cae as cae_lib, closed_loop, models, train as T
    from fsrnn_jax.normalize import JointNormalizer
    assert jax.device_count() == 4, jax.devices()

    @struct.dataclass
    class D:  # the mjx.Data fields episode_step's and run_episodes' record_state read
        qpos: jax.Array
        mocap_pos: jax.Array

    @struct.dataclass
    class S:
        q: jax.Array
        obs: dict
        metrics: dict
        info: dict

        @property
        def data(self):
            return D(self.q, jnp.zeros((1, 3)))

    class ToyEnv:
        J = 5
        def _obs(self, q):
            grid = jnp.linspace(-1, 1, 16)
            img = jnp.sin(3 * grid[:, None, None] * q[0] + grid[None, :, None] * q[1:4].sum()
                          + jnp.arange(3.0))
            return {"image": ((img + 1) * 127).astype(jnp.uint8), "joints": q}
        def reset(self, key, door_type):
            q = jax.random.uniform(key, (self.J,), minval=-0.5, maxval=0.5) + 0.1 * door_type
            z = jnp.float32(0)
            return S(q, self._obs(q), {"opening": z, "success": z}, {"grasped": jnp.bool_(False)})
        def step(self, s, a):
            q = 0.7 * s.q + 0.3 * jnp.clip(a, -1, 1)
            op = jnp.clip(q[0], 0, 1)
            return S(q, self._obs(q), {"opening": op, "success": (op > 0.5).astype(jnp.float32)},
                     {"grasped": q[1] > 0})

    env = ToyEnv()
    cae_cfg = cae_lib.CAEConfig(image_size=16, feature_dim=4, channels=(4, 4))
    norm = JointNormalizer((-1.0,) * 5, (1.0,) * 5)
    out = {}

    def trained(cfg, N):
        x = jax.random.uniform(jax.random.PRNGKey(N), (N, 6, 9), minval=-0.9, maxval=0.9)
        tcfg = T.TrainConfig(epochs=2)
        res = {}
        for n in (1, 4):
            st, hist = T.train(x, cfg, tcfg, progress=False, devices=n)
            res[n] = {"loss": [h["loss"] for h in hist],
                      "params": [np.asarray(a).ravel().tolist()
                                 for a in jax.tree_util.tree_leaves(st.params)]}
        return res

    for model in ("fsrnn", "srnn"):
        cfg = models.ModelConfig(model=model, input_dim=9, joint_dim=5, hidden=8)
        k1, k2 = jax.random.split(jax.random.PRNGKey(0))
        spec = closed_loop.PolicySpec(cfg, cae_cfg, norm)
        params = {"rnn": models.init_params(k1, cfg), "cae": cae_lib.init_params(k2, cae_cfg)}
        keys, types = closed_loop.episode_keys(1, 2)  # 6 episodes: padded to 8 on 4 devices
        res = {}
        for n in ((1, 4) if model == "fsrnn" else ()):
            fn = closed_loop.make_evaluator(env, spec, 4, devices=n)
            assert fn.num_devices == n
            r = jax.device_get(fn(params, keys, types))
            res[n] = {k: np.asarray(r[k]).tolist() for k in ("mean", "var", "chosen", "opening")}
            assert np.asarray(r["mean"]).shape[0] == 6
        out[f"eval_{model}"] = res
        # Training: fsrnn with N = 8 (divisible by 4: no padding), srnn with N = 6 (padded
        # to 8 with weight-0 sequences).
        for N in ((6,) if model == "srnn" else (8,)):
            out[f"train_{model}_{N}"] = trained(cfg, N)
    # noise_rnn's std reaches the sharded training program as an argument
    out["train_noise_rnn_8"] = trained(models.ModelConfig(
        model="noise_rnn", input_dim=9, joint_dim=5, hidden=8, hidden_noise_std=0.3), 8)
    # the study's multi-model evaluator: [member, episode] outputs, episodes split over devices
    from fsrnn_jax import pipeline
    cfgs = [models.ModelConfig(model=m, input_dim=9, joint_dim=5, hidden=8)
            for m in ("fsrnn", "srnn")]
    cfgs.append(models.ModelConfig(model="noise_rnn", input_dim=9, joint_dim=5, hidden=8,
                                   hidden_noise_std=0.3))  # its std an argument of the program
    spec = closed_loop.PolicySpec(cfgs[0], cae_cfg, norm)
    rnn = jax.vmap(lambda k: models.init_params(k, cfgs[0]))(jax.random.split(
        jax.random.PRNGKey(3), 2))
    cae = jax.vmap(lambda k: cae_lib.init_params(k, cae_cfg))(jax.random.split(
        jax.random.PRNGKey(4), 2))
    keys, types = pipeline.random_episode_keys([1], 2, [0, 0])  # [6, 2, 2, 2]: padded to 8
    res = {}
    for n in (1, 4):
        ev = pipeline.make_evaluator(env, spec, cfgs, 4, devices=n)
        assert ev.num_devices == n
        ev = ev.compile(pipeline.eval_params(0, rnn, cae), keys, types)
        for which in (0, 1, 2):
            r = jax.device_get(ev(pipeline.eval_params(which, rnn, cae), keys, types))
            assert np.asarray(r["mean"]).shape[:2] == (2, 6), np.asarray(r["mean"]).shape
            res[f"{n}_{which}"] = {k: np.asarray(r[k]).tolist() for k in ("mean", "opening")}
    out["multi"] = res
    sys.stdout.write("\n")  # MJX's import prints warnings to stdout; the JSON is the last line
    json.dump(out, sys.stdout)
''')


def test_padding_helpers():
    assert sharding.padded_size(6, 4) == 8 and sharding.padded_size(8, 4) == 8
    tree, n = sharding.pad_batch({"a": np.arange(6), "b": np.ones((6, 2))}, 4)
    assert n == 6 and tree["a"].shape == (8,) and tree["b"].shape == (8, 2)
    np.testing.assert_array_equal(tree["a"], [0, 1, 2, 3, 4, 5, 5, 5])
    assert sharding.unpad(tree, n)["a"].shape == (6,)
    assert sharding.batch_mesh(1) is None  # one device: no mesh, the plain program


def test_four_devices_equal_one():
    import json
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4"
    env = dict(os.environ, XLA_FLAGS=flags.strip(),
               JAX_PLATFORMS="cpu", PYTHONPATH=ROOT)
    proc = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                          env=env, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    one, four = out["eval_fsrnn"]["1"], out["eval_fsrnn"]["4"]
    assert one["chosen"] == four["chosen"]
    for k in ("mean", "var", "opening"):
        np.testing.assert_allclose(four[k], one[k], rtol=1e-5, atol=1e-6, err_msg=k)
    multi = out["multi"]
    for which in (0, 1, 2):
        for k in ("mean", "opening"):
            np.testing.assert_allclose(multi[f"4_{which}"][k], multi[f"1_{which}"][k],
                                       rtol=1e-5, atol=1e-6, err_msg=f"multi {which} {k}")
    # the switch really selects: fsrnn and srnn differ on the same parameters
    assert not np.allclose(multi["1_0"]["mean"], multi["1_1"]["mean"])
    assert not np.allclose(multi["1_2"]["mean"], multi["1_1"]["mean"])   # the noise is applied
    for name in ("train_srnn_6", "train_fsrnn_8", "train_noise_rnn_8"):
        one, four = out[name]["1"], out[name]["4"]
        np.testing.assert_allclose(four["loss"], one["loss"], rtol=1e-5, err_msg=name)
        for a, b in zip(four["params"], one["params"], strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6, err_msg=name)
