"""The notebooks' end-to-end run: demos -> CAE -> RNNs -> closed-loop evaluation, small sizes.

A thin layer over the library, sized so that a 2-core CPU runs everything in minutes::

    cfg = quickstart.config_from_env()              # DEFAULT, or TINY if FSRNN_NOTEBOOK_TINY=1
    env = quickstart.make_env(cfg)                  # envs.door.DoorEnv(cfg.door)
    demos = quickstart.make_demo_data(env, cfg)     # envs.expert.make_demos (numpy dict)
    feats = quickstart.fit_features(env, demos, cfg)   # pipeline.make_features: one CAE
    res = quickstart.fit_model(feats, "fsrnn", cfg)    # train.train on the CAE features

The models on the same episodes of every door type in one compiled program, with a table and
a GIF of a success and a failure (what ``experiments.first_run`` prints and writes)::

    evals = quickstart.evaluate_models(env, feats, {"rnn": res_rnn, "fsrnn": res}, cfg)
    print(quickstart.success_table({m: s for m, (_, s) in evals.items()}))
    picks = quickstart.pick_success_and_failure({m: o for m, (o, _) in evals.items()})
    frames = quickstart.render_episodes(env, {m: o for m, (o, _) in evals.items()}, picks)

The CAE is pre-trained once and frozen; every RNN reads the same features. The foresight is
opened up with ``foresight_search`` (``foresight.search`` at one step of a trained model).
Nothing is written to disk here; the notebooks choose where figures go (``output_dir``).
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from functools import partial

import jax
import numpy as np
from tqdm import tqdm

from envs import expert as expert_lib
from envs.door import DOOR_TYPES, DoorConfig, DoorEnv
from fsrnn_jax import cae as cae_lib
from fsrnn_jax import closed_loop, foresight, models, pipeline
from fsrnn_jax import train as train_lib
from fsrnn_jax.normalize import JointNormalizer

TINY_ENV = "FSRNN_NOTEBOOK_TINY"
OUTPUT_ENV = "FSRNN_NOTEBOOK_OUT"


@dataclass(frozen=True)
class QuickConfig:
    """The notebooks' run, composed of the library's own configs.

    door: the door world; its ``image_size`` is the camera's and so the CAE's (``cae`` is
    given it on construction), its ``demo_steps`` the demonstrations' length. per_type,
    demo_seed: demonstrations per door type and the expert's key. cae, cae_train: the
    autoencoder and its pre-training. model: the settings every RNN shares (sizes,
    foresight); ``fit_model`` sets the model and the input sizes. train: RNN training.
    episodes_per_type, eval_steps: the closed-loop evaluation, episodes per door type and
    control steps an episode (the expert has opened the door by step ~50 of its 64, so 100
    leaves time for a late start). eval_seed: the evaluation episodes'
    ``closed_loop.episode_keys`` seed (door placements, start poses, model noise).
    """

    door: DoorConfig = field(default_factory=lambda: DoorConfig(image_size=32))
    per_type: int = 5
    demo_seed: int = 0
    cae: cae_lib.CAEConfig = field(
        default_factory=lambda: cae_lib.CAEConfig(feature_dim=8))
    cae_train: cae_lib.CAETrainConfig = field(
        default_factory=lambda: cae_lib.CAETrainConfig(epochs=20, batch_size=64))
    model: models.ModelConfig = field(default_factory=lambda: models.ModelConfig(
        hidden=48, foresight=foresight.ForesightConfig(n=8, horizon=5)))
    train: train_lib.TrainConfig = field(
        default_factory=lambda: train_lib.TrainConfig(epochs=300))
    episodes_per_type: int = 4
    eval_steps: int = 100
    eval_seed: int = 0

    def __post_init__(self):
        # the image size has one home, the door's camera
        object.__setattr__(self, "cae", dataclasses.replace(self.cae,
                                                            image_size=self.door.image_size))
        if self.per_type < 1 or self.episodes_per_type < 1 or self.eval_steps < 1:
            raise ValueError("need per_type, episodes_per_type and eval_steps >= 1")


DEFAULT = QuickConfig()
# For the test suite: smallest sizes that still exercise every code path.
TINY = QuickConfig(
    door=DoorConfig(image_size=16), per_type=2,
    cae=cae_lib.CAEConfig(feature_dim=4, channels=(16, 32)),
    cae_train=cae_lib.CAETrainConfig(epochs=2, batch_size=32),
    model=models.ModelConfig(hidden=16, foresight=foresight.ForesightConfig(n=4, horizon=3)),
    train=train_lib.TrainConfig(epochs=20), episodes_per_type=1, eval_steps=40)


def config_from_env() -> QuickConfig:
    """``TINY`` when the environment variable FSRNN_NOTEBOOK_TINY is set to a true value."""
    return TINY if os.environ.get(TINY_ENV, "0").lower() not in ("", "0", "false", "no") \
        else DEFAULT


def describe(cfg: QuickConfig) -> str:
    """One line with the sizes that set the run's cost."""
    fc = cfg.model.foresight
    return (f"{cfg.door.image_size}x{cfg.door.image_size} camera, {cfg.per_type} demos per door "
            f"type x {cfg.door.demo_steps} steps, CAE {cfg.cae.feature_dim} features "
            f"({cfg.cae_train.epochs} epochs), LSTM {cfg.model.hidden} "
            f"({cfg.train.epochs} epochs), foresight n={fc.n} T={fc.horizon}, evaluation "
            f"{cfg.episodes_per_type} episodes per type x {cfg.eval_steps} steps")


def output_dir() -> str:
    """Where notebooks write figures and GIFs (created): $FSRNN_NOTEBOOK_OUT if set, else
    ``outputs/notebooks`` of the source checkout (git-ignored) for an editable install, else
    ``./fsrnn_outputs``."""
    d = os.environ.get(OUTPUT_ENV)
    if not d:
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        checkout = os.path.exists(os.path.join(root, "pyproject.toml"))
        d = os.path.join(root, "outputs", "notebooks") if checkout else "fsrnn_outputs"
    os.makedirs(d, exist_ok=True)
    return d


def make_env(cfg: QuickConfig) -> DoorEnv:
    """The door world of ``cfg.door`` (the closed-loop horizon is the evaluator's
    ``cfg.eval_steps``, not the env's)."""
    return DoorEnv(cfg.door)


def make_demo_data(env: DoorEnv, cfg: QuickConfig) -> dict[str, np.ndarray]:
    """``cfg.per_type`` scripted demos of each door type (see ``envs.expert.make_demos``)."""
    return expert_lib.make_demos(env, jax.random.PRNGKey(cfg.demo_seed), cfg.per_type)


def fit_features(env: DoorEnv, demos: dict, cfg: QuickConfig, progress: bool = False
                 ) -> pipeline.Features:
    """``pipeline.make_features`` of the demos: the CAE pre-trained on every demo frame, then
    the demos encoded as ``x [N, T, J + F]`` (joints normalised by the env's joint range)."""
    normalizer = JointNormalizer.from_bounds(env.joint_low, env.joint_high)
    return pipeline.make_features(demos["images"], demos["joints"], demos["door_type"],
                                  normalizer, cfg.cae, cfg.cae_train, progress=progress)


def fit_model(feats: pipeline.Features, model: str, cfg: QuickConfig, progress: bool = False,
              **model_kwargs) -> train_lib.TrainResult:
    """``train.train`` of one of the four models on the demo features: ``cfg.model`` with
    ``model`` (and any ``model_kwargs`` overrides of ``ModelConfig``), ``cfg.train``."""
    model_cfg = pipeline.model_config(
        feats, dataclasses.replace(cfg.model, model=model, **model_kwargs))
    state, history = train_lib.train(feats.x, model_cfg, cfg.train, progress=progress)
    return train_lib.TrainResult(state.params, model_cfg, cfg.train, history)


def evaluate_models(env: DoorEnv, feats: pipeline.Features,
                    results: dict[str, train_lib.TrainResult], cfg: QuickConfig,
                    progress: bool = False) -> dict[str, tuple[dict, dict]]:
    """Every model of ``results`` (one state structure: same cell and sizes) on the same
    episodes (``cfg.episodes_per_type`` per door type, seed ``cfg.eval_seed``), in ONE
    compiled program (``pipeline.make_evaluator``: camera, CAE and physics compiled once, the
    model picked by a runtime index), one door type per call so that a progress bar advances.

    Returns ``{model: (out, summary)}``: ``out`` the evaluator's numpy record ``[B, ...]``
    (B = 3 * ``cfg.episodes_per_type``, type-major) with ``qpos [B, T, nq]`` and
    ``mocap_pos [B, nmocap, 3]`` for ``render_episodes``; ``summary`` its
    ``closed_loop.summarize``.
    """
    names = list(results)
    cfgs = [results[m].cfg for m in names]
    spec = closed_loop.PolicySpec(cfgs[0], feats.cae_cfg, feats.normalizer)
    ev = pipeline.make_evaluator(env, spec, cfgs, cfg.eval_steps, record_state=True)
    template = {}
    for m in names:  # the union of every model's parameter structure (rnn has no var head)
        template = pipeline.union_params(template, results[m].params)

    def member(tree):  # the evaluator's leading member axis, G = 1
        return jax.tree_util.tree_map(lambda a: np.asarray(a)[None], tree)

    cae = member(feats.cae_params)
    keys, types = pipeline.random_episode_keys([cfg.eval_seed], cfg.episodes_per_type, [0],
                                               len(DOOR_TYPES))
    chunks = [np.flatnonzero(types == d) for d in range(len(DOOR_TYPES))]
    evals = {}
    # a context manager: an error closes the bar first, so its line ends before the error's
    with tqdm(total=len(names) * len(chunks), desc="evaluate", disable=not progress) as bar:
        bar.set_postfix_str("compiling the closed loop")
        first = pipeline.eval_params(0, member(pipeline.union_params(results[names[0]].params,
                                                                     template)), cae)
        ev.compile(first, keys[chunks[0]], types[chunks[0]])
        for which, m in enumerate(names):
            params = pipeline.eval_params(
                which, member(pipeline.union_params(results[m].params, template)), cae)
            parts = []
            for idx in chunks:
                bar.set_postfix_str(f"{m} {DOOR_TYPES[int(types[idx[0]])]}")
                got = jax.device_get(ev(params, keys[idx], types[idx]))
                parts.append({k: np.asarray(v)[0] for k, v in got.items()})
                bar.update()
            out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
            evals[m] = (out, closed_loop.summarize(out, DOOR_TYPES))
    return evals


def success_table(summaries: dict[str, dict]) -> str:
    """Rows of ``closed_loop.summarize`` results, one per model, one column per door type and
    'all'; each cell 'rate (successes/episodes) [lo, hi]', [lo, hi] the Wilson 95% interval."""
    cols = list(DOOR_TYPES) + ["all"]
    cells = {}
    for m, s in summaries.items():
        for c in cols:
            n = s["episodes"][c]
            k = round(s["success"][c] * n)
            lo, hi = s["ci95"][c]
            cells[m, c] = f"{k / n:.2f} ({k}/{n}) [{lo:.2f}, {hi:.2f}]"
    width = max(len(v) for v in cells.values())
    mw = max([len("model")] + [len(m) for m in summaries])
    lines = ["closed-loop success per door type: rate (successes/episodes) "
             "[Wilson 95% interval]",
             f"{'model':<{mw}}  " + "  ".join(f"{c:<{width}}" for c in cols)]
    for m in summaries:
        lines.append(f"{m:<{mw}}  " + "  ".join(f"{cells[m, c]:<{width}}" for c in cols))
    return "\n".join(line.rstrip() for line in lines)


def pick_success_and_failure(outs: dict[str, dict]) -> list[tuple[str, int]]:
    """Two episodes to show, as (model, episode index) of evaluator records ``outs`` (each
    with ``final_success [B]`` and ``door_type [B]``): the first successful episode of the
    first model (in ``outs``' order) that has one, and a failure of the same model, on the
    same door type if it has one there, else on any. Without a success anywhere: the first
    episode of each of the first two models; a model without a failure is paired with
    another model's first failure."""
    ok = {m: np.asarray(o["final_success"]) > 0.5 for m, o in outs.items()}
    types = {m: np.asarray(o["door_type"]) for m, o in outs.items()}
    with_success = [m for m in outs if ok[m].any()]
    if not with_success:
        return [(m, 0) for m in list(outs)[:2]]
    m = with_success[0]
    i = int(np.flatnonzero(ok[m])[0])
    same_type = np.flatnonzero(~ok[m] & (types[m] == types[m][i]))
    if len(same_type):
        return [(m, i), (m, int(same_type[0]))]
    failures = [(m, int(j)) for j in np.flatnonzero(~ok[m])]
    failures += [(other, int(j)) for other in outs if other != m
                 for j in np.flatnonzero(~ok[other])]
    return [(m, i)] + failures[:1]


def render_episodes(env: DoorEnv, outs: dict[str, dict],
                    picks: list[tuple[str, int]]) -> np.ndarray:
    """Camera frames uint8 ``[len(picks), T, H, W, 3]`` of episodes ``picks`` = [(model,
    episode index)] of ``evaluate_models`` records ``outs`` (``{model: out}``), re-rendered in
    one program from the recorded physics positions (frame t: after control step t, aligned
    with ``out['opening'][i]``)."""
    qpos = np.stack([outs[m]["qpos"][i] for m, i in picks])  # [E, T, nq]
    E, T = qpos.shape[:2]
    mocap = np.repeat(np.stack([outs[m]["mocap_pos"][i] for m, i in picks]), T, axis=0)
    # one frame per iteration, as the closed loop renders: vmapped over all E * T frames, XLA
    # spends seconds constant-folding the scene's static hit tests at that batch size
    frames = jax.jit(lambda q, mp: jax.lax.map(lambda a: env.render_qpos(*a), (q, mp)))(
        qpos.reshape((E * T,) + qpos.shape[2:]), mocap)
    return np.asarray(frames).reshape((E, T) + frames.shape[1:])


def branch_step(demos: dict, n: int | None = None) -> int:
    """The branch point: the first step at which the gripper holds the handle (after it the door
    types' motions diverge). For demo ``n``, or (``n=None``) the first step at which every demo
    holds it."""
    grasped = np.asarray(demos["grasped"])
    first = grasped.argmax(axis=1)
    return int(first.max() if n is None else first[n])


# ----------------------------------------------------------------------------- foresight, opened up

@partial(jax.jit, static_argnames=("cfg", "t"))
def carry_at(params, cfg: models.ModelConfig, x, t: int, key):
    """The model's carry *before* step ``t`` of one sequence ``x [T, D]`` read open loop (every
    input is the data; foresight/noise applied as in ``train.predict`` with the same ``key``):
    ``{'rnn': H_t, 'var': o_t^var [D]}``. Also returns ``model_step``'s ``aux`` of steps
    ``0..t-1`` (leaves ``[t, ...]``)."""
    keys = jax.random.split(key, x.shape[0])[:t]

    def step(carry, inp):
        x_t, k = inp
        carry, _, _, aux = models.model_step(params, cfg, carry, x_t, k)
        return carry, aux

    return jax.lax.scan(step, models.init_carry(cfg), (x[:t], keys))


def step_key(key, T: int, t: int):
    """The key ``train.predict`` (and ``carry_at``) gives step ``t`` of a length-``T`` run."""
    return jax.random.split(key, T)[t]


@partial(jax.jit, static_argnames=("cfg",))
def foresight_search(params, cfg: models.ModelConfig, carry, x, key):
    """``foresight.search`` of a model of ``cfg`` at one step (``carry`` from ``carry_at``,
    ``x`` ``[..., D]``), plus ``hidden``: ``models.hidden_vector`` of the imagined states
    ``[n, T, ..., Hsum]``, and ``refined``: ``H^_t = apply_choice(...)``, the state the model
    step feeds its cell (its ``aux['cell_state']`` with the same ``key``)."""
    found = foresight.search(lambda p, s, i: models.cell(p, cfg, s, i), params, carry["rnn"],
                             x, carry["var"], key, cfg.foresight, params.get("fmap"))
    found["hidden"] = models.hidden_vector(cfg, found["states"])
    found["refined"] = foresight.apply_choice(carry["rnn"], found["noise"], found["chosen"],
                                              found["noise_std"])
    return found
