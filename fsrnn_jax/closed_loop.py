"""Closed-loop evaluation fused with the simulation: one jitted program for a batch of episodes.

Each control step of an episode (``episode_step``; one ``lax.scan`` over steps of it vmapped
over the batch, ``run_episodes``):

    obs = state.obs                               image uint8 [H,W,3] (ray-cast in jit), joints [J]
    x_t = (normalise(joints), encode(image))      [D] = [J + F]; without a camera x_t =
                                                  normalise(joints), [D] = [J] (F = 0)
    carry, mean, var, aux = model_step(...)       cell + noise (noise_rnn) / foresight (fsrnn)
    action = denormalise(mean[:J])                the predicted next joints are position targets
    state = env.step(state, action)               MJX physics substeps, grasp rule, metrics

The door type is an argument of ``env.reset`` only; the model never sees it. Parameters are an
argument of the compiled program (not a constant), so every checkpoint of a run is evaluated by
the same executable.

Randomness: episode ``key`` is split into an env key (door placement, start pose) and a model
key; the model's key for step ``t`` is ``fold_in(model_key, t)``. Results of one episode
therefore depend only on its own key, door type and the parameters, never on the batch it
shares (tested).

The environment is anything that satisfies ``Env`` (below): pure ``reset(key, door_type)`` and
``step(state, action)`` returning states with ``obs['joints']`` (and ``obs['image']`` for a
world with a camera), ``metrics['opening']``, ``metrics['success']`` and ``info['grasped']``.
This module never imports a concrete environment.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from fsrnn_jax import cae as cae_lib
from fsrnn_jax import models, packing
from fsrnn_jax import sharding as sharding_lib
from fsrnn_jax.normalize import JointNormalizer
from fsrnn_jax.stats import wilson_interval


class Env(Protocol):
    """The contract the closed loop relies on (``envs.door.DoorEnv`` satisfies it).

    ``reset(key [2] uint32, door_type int32 []) -> State`` and ``step(State, action [J]) ->
    State`` are pure and jit/vmap-able; a State is a pytree with ``obs['image']`` uint8
    ``[H, W, 3]`` (a world with a camera; a world without one has no ``'image'`` and its policy
    no CAE), ``obs['joints']`` float32 ``[J]`` (robot units), ``metrics['opening']`` and
    ``metrics['success']`` float32 ``[]`` (success latched 0/1), ``info['grasped']`` bool ``[]``
    and ``data`` with ``qpos`` and ``mocap_pos`` (recorded when ``record_state``). The door type
    is an argument of ``reset`` only: nothing in ``obs`` may reveal it.
    """

    def reset(self, key, door_type): ...

    def step(self, state, action): ...


@dataclass(frozen=True)
class PolicySpec:
    """The static half of a trained policy (hashable). Its arrays live in ``params``:
    ``{'rnn': model params, 'cae': CAE params}``. ``cae`` None: a world without a camera,
    whose model reads the normalised joints alone (``F = 0``; ``params['cae']`` None)."""

    model: models.ModelConfig
    cae: cae_lib.CAEConfig | None
    normalizer: JointNormalizer

    @property
    def feature_dim(self) -> int:
        """F: image features in the model's input (0 without a CAE)."""
        return 0 if self.cae is None else self.cae.feature_dim

    def __post_init__(self):
        J, F = self.normalizer.dim, self.feature_dim
        if self.model.joint_dim != J or self.model.input_dim != J + F:
            raise ValueError(f"model expects joint_dim={self.model.joint_dim}, input_dim="
                             f"{self.model.input_dim}; normaliser/CAE give J={J}, J+F={J + F}")


def policy_input(spec: PolicySpec, cae_params, image, joints):
    """Model input ``x_t [..., D]`` from raw observations (uint8 image ``[..., H, W, 3]``,
    joints ``[..., J]`` in robot units); without a CAE (``spec.cae`` None) the normalised
    joints alone, ``[..., J]``, and ``image`` is not read (None)."""
    joints = spec.normalizer.normalize(joints)
    if spec.cae is None:
        return joints
    feats = cae_lib.encode(cae_params, spec.cae, image)
    return jnp.concatenate([joints, feats], axis=-1)


def policy_step(spec: PolicySpec, params, carry, obs, key, model_step: Callable | None = None):
    """One decision: observations -> (carry, action [J], record of this step).

    ``model_step(rnn_params, carry, x, key) -> (carry, mean, var, aux)`` replaces
    ``models.model_step(rnn_params, spec.model, ...)`` if given (e.g. a ``lax.switch`` over
    several models of one state structure, so one compiled program evaluates all of them)."""
    x = policy_input(spec, params.get("cae"), obs.get("image"), obs["joints"])
    if model_step is None:
        carry, mean, var, aux = models.model_step(params["rnn"], spec.model, carry, x, key)
    else:
        carry, mean, var, aux = model_step(params["rnn"], carry, x, key)
    action = spec.normalizer.denormalize(mean[..., :spec.normalizer.dim])
    rec = {"x": x, "mean": mean, "var": var,
           "hidden": models.hidden_vector(spec.model, carry["rnn"]),
           "chosen": aux["chosen"], "noise_std": aux["noise_std"],
           # H~_t, the state the cell read (after noise_rnn's noise or the foresight's
           # choice): the input states of the driven map for Lyapunov exponents
           "cell_state": models.state_vector(spec.model, aux["cell_state"])}
    return carry, action, rec


def split_episode_key(key):
    """(env key, model key) of an episode key: the env's draws the door placement and start
    pose, the model's drives step t through ``fold_in(., t)``.

    ``key`` is either an episode key ``[2]`` (split here) or an already split pair ``[2, 2]``
    = (env key, model key), so that an episode can start from a given reset key (e.g. a
    demonstration's, to evaluate from the demos' own placements and start poses)."""
    if key.shape == (2, 2):
        return key[0], key[1]
    k_env, k_model = jax.random.split(key)
    return k_env, k_model


def episode_start(env, spec: PolicySpec, key, door_type):
    """(reset env State, initial model carry, model key) of an episode key."""
    k_env, k_model = split_episode_key(key)
    return env.reset(k_env, door_type), models.init_carry(spec.model), k_model


def control_step(env, spec: PolicySpec, params, state, carry, key,
                 model_step: Callable | None = None):
    """One closed-loop step: decide on ``state.obs``, act, simulate.
    Returns (next env state, carry, record of the step: ``policy_step``'s plus joints
    (observed before acting), action, and opening / success / grasped after it)."""
    carry, action, rec = policy_step(spec, params, carry, state.obs, key, model_step)
    nxt = env.step(state, action)
    rec.update(joints=state.obs["joints"], action=action, opening=nxt.metrics["opening"],
               success=nxt.metrics["success"], grasped=nxt.info["grasped"])
    return nxt, carry, rec


def episode_step(env, spec: PolicySpec, params, state, carry, k_model, t,
                 record_frames: bool = False, record_state: bool = False,
                 model_step: Callable | None = None):
    """Step ``t`` of one episode (pure; vmap it over episodes): ``control_step`` deciding with
    ``fold_in(k_model, t)``, its record extended as ``run_episodes`` documents.
    Returns (next env State, carry, record of the step)."""
    nxt, carry, rec = control_step(env, spec, params, state, carry,
                                   jax.random.fold_in(k_model, t), model_step)
    if record_frames:
        if "image" not in nxt.obs:
            raise ValueError("record_frames needs a world with a camera (obs['image']); "
                             "without one record_state and draw frames from qpos "
                             "(env.render_qpos)")
        rec["frame"] = nxt.obs["image"]
    if record_state:
        rec["state"] = models.state_vector(spec.model, carry["rnn"])
        rec["qpos"] = nxt.data.qpos
    else:
        del rec["cell_state"]
    return nxt, carry, rec


def run_episodes(start, step: Callable, door_types, num_steps: int):
    """A batch of closed-loop episodes: one ``lax.scan`` over control steps of a batched step.

    The scan sits outside the vmaps (``scan(vmap(step))``, not ``vmap(scan(step))``): the same
    program, traced faster, since vmap of a scan batches its body once more to find which of
    the carry's leaves are batched (docs/performance_log.md, entry 18).

    Args:
      start: ``(State, carry, model key)`` of every episode, leading batch axes ``[*batch]``
        (``episode_start`` vmapped over the batch).
      step: ``step(State, carry, model key, t) -> (State, carry, record)`` on the batch
        (``episode_step`` vmapped over it, ``t`` shared); what it records (frames, state)
        decides what is added here.
      door_types: int32 broadcastable to ``[*batch]`` (recorded, hidden from the model).
    Returns:
      dict of per-step arrays ``[*batch, num_steps, ...]``: opening, success, grasped, joints
      (observed at step t, before acting), action, x, mean, var (the prediction of ``x_{t+1}``),
      hidden (the model's ``h`` after step t), chosen / noise_std (foresight diagnostics), and
      ``frames`` uint8 [*batch, num_steps + 1, H, W, 3] if the step's ``record_frames``; if
      its ``record_state`` also ``state`` (the whole recurrent state after step t,
      ``models.state_vector``: h and c), ``cell_state`` (the state the cell read at step t,
      H~_t: the driven map's input for Lyapunov exponents) and ``qpos`` (physics positions
      after step t, to re-render frames of chosen episodes later) plus ``mocap_pos``
      [*batch, nmocap, 3]; plus ``door_type`` and ``final_success`` [*batch].
    """
    state, carry, k_model = start
    batch_shape = k_model.shape[:-1]  # a key is uint32 [2]
    nb = len(batch_shape)

    def body(c, t):
        nxt, carry, rec = step(*c, k_model, t)
        return (nxt, carry), rec

    _, recs = jax.lax.scan(body, (state, carry), jnp.arange(num_steps))
    recs = jax.tree_util.tree_map(lambda r: jnp.moveaxis(r, 0, nb), recs)  # time after batch
    if "frame" in recs:  # episode_step's record_frames
        first = jnp.expand_dims(state.obs["image"], nb)
        recs["frames"] = jnp.concatenate([first, recs.pop("frame")], nb)
    if "qpos" in recs:  # episode_step's record_state
        recs["mocap_pos"] = state.data.mocap_pos
    recs["door_type"] = jnp.broadcast_to(jnp.asarray(door_types, jnp.int32), batch_shape)
    recs["final_success"] = recs["success"][..., -1]
    return recs


class Evaluator:
    """The compiled fused program plus its device placement (see ``make_evaluator``).

    Call it as ``fn(params, keys [B, 2] uint32, door_types [B] int32) -> dict`` of ``[B, ...]``
    arrays (``out_axis``: where the episode axis sits in the outputs, e.g. 1 for a program
    vmapped over seeds outside the episodes). With several devices the episode batch is padded
    to a multiple of the device count, split over them (``fsrnn_jax.sharding``) and the padding
    dropped from the result; parameters are replicated. With one device it is the jitted
    function itself, called on ``prepare(params)``: ``prepare``, if given, completes the
    caller's params with the program's own runtime inputs (e.g. ``pipeline.make_evaluator``'s
    noise stds) before every call, lowering or compile.
    """

    def __init__(self, fn: Callable, mesh, out_axis: int = 0,
                 prepare: Callable[[dict], dict] | None = None):
        self._mesh, self._out_axis, self._prepare = mesh, out_axis, prepare
        if mesh is None:
            self._jit = jax.jit(fn)
        else:
            self._jit = jax.jit(fn, in_shardings=(sharding_lib.replicated(mesh),
                                                  sharding_lib.batch_sharding(mesh),
                                                  sharding_lib.batch_sharding(mesh)),
                                out_shardings=sharding_lib.batch_sharding(mesh, out_axis))

    @property
    def num_devices(self) -> int:
        return sharding_lib.num_shards(self._mesh)

    def _place(self, params, keys, door_types):
        if self._prepare is not None:
            params = self._prepare(params)
        if self._mesh is None:
            return (params, keys, door_types), None
        (padded, n) = sharding_lib.pad_batch((keys, door_types), self.num_devices)
        keys, door_types = sharding_lib.shard_batch(padded, self._mesh)
        return (sharding_lib.replicate(params, self._mesh), keys, door_types), \
            (n if keys.shape[0] != n else None)

    def __call__(self, params, keys, door_types):
        args, n = self._place(params, keys, door_types)
        out = self._jit(*args)
        return out if n is None else sharding_lib.unpad(out, n, self._out_axis)

    def lower(self, params, keys, door_types):
        """``jax.jit(...).lower`` on the placed (padded) arguments (AOT compile, HLO dumps);
        on one device the arguments may be ``jax.ShapeDtypeStruct``s, and compiling the result
        fills the program's own cache (``fsrnn_jax.ahead``)."""
        return self._jit.lower(*self._place(params, keys, door_types)[0])

    def compile(self, params, keys, door_types) -> Evaluator:
        """Compile ahead of time for these argument shapes; later calls with the same shapes
        run that executable (other shapes are then refused, as by any ``Compiled``)."""
        self._jit = self.lower(params, keys, door_types).compile()
        return self

    def memory_analysis(self):
        """The compiled program's buffer sizes (``jax.stages.Compiled.memory_analysis``: bytes
        of arguments, outputs, temporaries); only after ``compile``."""
        if not isinstance(self._jit, jax.stages.Compiled):
            raise RuntimeError("memory_analysis needs a compiled Evaluator: call compile first")
        return self._jit.memory_analysis()

    def _cache_size(self) -> int:
        return self._jit._cache_size()


def make_evaluator(env, spec: PolicySpec, num_steps: int, record_frames: bool = False,
                   record_state: bool = False, devices=None,
                   model_step: Callable | None = None) -> Evaluator:
    """The fused batch program: ``fn(params, keys [B, 2] uint32, door_types [B] int32) -> dict``
    of ``[B, ...]`` arrays (see ``run_episodes``). Compiled once per batch shape; parameters
    are traced arguments, so any checkpoint with the same structure reuses the executable.

    model_step: optional replacement of ``models.model_step`` (see ``policy_step``).
    devices: where the episode batch runs: None (default) = every visible device, an int =
    the first n, or a list of devices. Episodes are independent, so the result does not
    depend on the device count (tested in tests/test_sharding.py).
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")

    def batch(params, keys, door_types):
        start = jax.vmap(lambda k, d: episode_start(env, spec, k, d))(keys, door_types)
        step = jax.vmap(lambda s, c, km, t: episode_step(
            env, spec, params, s, c, km, t, record_frames, record_state, model_step),
            in_axes=(0, 0, 0, None))
        return run_episodes(start, step, door_types, num_steps)

    return Evaluator(batch, sharding_lib.batch_mesh(devices))


class Stepper:
    """Closed-loop control one step per call from Python, for loops that inspect, plot or stop
    between steps (notebooks, a robot-style control loop over the simulator)::

        stepper = make_stepper(env, spec)
        x = stepper.reset(key, door_type)      # the packed episode: a tuple of 1-D buffers
        for _ in range(T):
            x, rec = stepper.step(params, x)   # rec: control_step's record of this step
        state, carry = stepper.unpack(x)       # env State and model carry after the last step

    It starts from ``episode_start`` as ``make_evaluator``'s program does, and step t decides with
    ``fold_in(model_key, t)``, so a key, door type and parameters give the episode the fused
    program gives (tested).
    The episode state (env State, model carry, model key, step count; ~100 arrays) travels
    packed, one buffer per dtype (``fsrnn_jax.packing``): a jitted call pays per argument
    and per output leaf, and packing cut the batch-1 step called from Python by about 30% on
    the CPU (BENCHMARKS.md, "control-step latency, packed state").
    ``step_state`` is the same step without the record (fewest outputs: the latency path).
    """

    def __init__(self, env, spec: PolicySpec, model_step: Callable | None = None):
        self.env, self.spec = env, spec

        def init(key, door_type):
            return (*episode_start(env, spec, key, door_type), jnp.zeros((), jnp.int32))

        def advance(params, x):
            state, carry, k_model, t = x
            nxt, carry, rec = control_step(env, spec, params, state, carry,
                                           jax.random.fold_in(k_model, t), model_step)
            return (nxt, carry, k_model, t + 1), rec

        self.layout = packing.pack_spec(jax.eval_shape(
            init, jax.ShapeDtypeStruct((2,), jnp.uint32), jax.ShapeDtypeStruct((), jnp.int32)))
        lay = self.layout
        self._reset = jax.jit(lambda key, d: packing.pack(init(key, d), lay))

        def step(params, bufs):
            x, rec = advance(params, packing.unpack(bufs, lay))
            return packing.pack(x, lay), rec

        self._step = jax.jit(step)
        self._step_state = jax.jit(lambda params, bufs: step(params, bufs)[0])  # rec: dead code

    def reset(self, key, door_type) -> tuple[jax.Array, ...]:
        """A new episode: ``key`` uint32 [2] (as ``episode_keys`` gives), door_type int []."""
        key = jnp.asarray(key)
        if key.shape != (2,) or key.dtype != jnp.uint32:
            raise ValueError(f"reset: key must be a uint32 [2] PRNGKey, got {key.dtype} "
                             f"{key.shape}")
        return self._reset(key, jnp.asarray(door_type, jnp.int32))

    def step(self, params, x) -> tuple[tuple[jax.Array, ...], dict[str, jax.Array]]:
        """One control step: (packed episode, ``control_step``'s record of the step)."""
        return self._step(params, x)

    def step_state(self, params, x) -> tuple[jax.Array, ...]:
        """One control step, the packed episode only."""
        return self._step_state(params, x)

    def unpack(self, x):
        """(env State, model carry) of a packed episode."""
        state, carry, _, _ = packing.unpack(x, self.layout)
        return state, carry

    def steps_taken(self, x) -> int:
        """Control steps since ``reset`` (the t of the next step's ``fold_in``)."""
        return int(packing.unpack(x, self.layout)[3])


def make_stepper(env, spec: PolicySpec, model_step: Callable | None = None) -> Stepper:
    """A ``Stepper``: ``episode_step``'s control step, one jitted call per step."""
    return Stepper(env, spec, model_step)


def episode_keys(seed: int, episodes_per_type: int, num_types: int = 3):
    """Common random numbers for evaluation: episode ``e`` of door type ``d`` gets
    ``fold_in(fold_in(PRNGKey(seed), d), e)``, so every checkpoint and every model meets the
    same door placements and start poses. Returns (keys [N, 2] uint32, door_types [N] int32),
    type-major, N = num_types * episodes_per_type."""
    if episodes_per_type < 1:
        raise ValueError(f"episodes per type must be >= 1, got {episodes_per_type}")
    base = jax.random.PRNGKey(seed)
    keys = [jax.random.fold_in(jax.random.fold_in(base, d), e)
            for d in range(num_types) for e in range(episodes_per_type)]
    types = np.repeat(np.arange(num_types, dtype=np.int32), episodes_per_type)
    return jnp.stack(keys), jnp.asarray(types)


def summarize(result: dict[str, Any], door_types: tuple[str, ...]) -> dict[str, Any]:
    """Success per door type and overall, with Wilson 95% intervals, from an evaluator result."""
    succ = np.asarray(result["final_success"]) > 0.5
    types = np.asarray(result["door_type"])
    out: dict[str, Any] = {"success": {}, "ci95": {}, "episodes": {}, "final_opening": {}}
    opening = np.asarray(result["opening"])[:, -1]
    groups = [(name, types == i) for i, name in enumerate(door_types)] + [("all", types >= 0)]
    for name, mask in groups:
        n = int(mask.sum())
        if n == 0:
            continue
        k = int(succ[mask].sum())
        out["success"][name] = k / n
        _, lo, hi = wilson_interval(k, n)
        out["ci95"][name] = [float(lo), float(hi)]
        out["episodes"][name] = n
        out["final_opening"][name] = float(opening[mask].mean())
    return out
