"""The pooled study: D demonstration sets x S training seeds, every model variant on every pair.

Design (fixed in code before any run; ``StudyConfig``):

- The world: ``StudyConfig.world`` names it (the door world by default), ``door`` and
  ``expert`` hold its env's and expert's configs; what this library needs to know of it (the
  hidden types' names, the output groups, which group moves) is a ``WorldSpec`` passed in by
  the caller (``DOOR_SPEC``: the door world's). A world without a camera has no CAE
  (``cae`` None): the models read the normalised joints alone.
- Members ``g = (set d, seed s)``, G = D * S, set-major (``members``). Demo set d is made by the
  expert from ``PRNGKey(data_seed + d)``; each set has its own CAE (pre-trained once on the
  set's frames, frozen) shared by every model variant of that set.
- Every trained variant (``Variant`` with ``params_of=None``) is trained on all G members as
  one vmapped program (``pipeline.train_models``), checkpoints every ``ckpt_every`` epochs,
  in the order of ``variants``. An evaluation-only variant evaluates another variant's
  parameters under its own model config (e.g. srnn's parameters with the foresight switched
  on). A noise-matched variant (``noise_of``) is a noise_rnn whose state-noise std is the mean
  noise std the named foresight variant used in its training (final epoch, mean over
  members): the same mean noise std, not scaled by the uncertainty.
- Evaluation: all variants in one fused program (``pipeline.make_evaluator``). Two
  distributions: ``random`` (door placement and start pose drawn from set d's evaluation
  seed ``evaluation.seed + d``) and ``demo`` (set d's own demo placements and start poses,
  every door type, ``demo_repeats`` model keys each). Within a set every variant and seed
  meets the same episodes (common random numbers), so differences are paired per member.
  ``curve`` variants are evaluated at every checkpoint on ``random``, all variants at the
  final epoch on both.

Compiled ahead (``fsrnn_jax.ahead``): the evaluator's calls have shapes the config fixes
(``evaluation_specs``; a noise-matched variant's std is an argument), so it can compile from the
study's start (``evaluation_job``), as can the CAE's training (``cae_job``) and the models'
initialisation (``init_job``, both run on blanks of the planned shapes: their small eager
programs compile once per process); each variant's training programs once the features exist
(``training_jobs``); the analysis's large programs during the evaluation
(``mechanism.compile_jobs``, by ``experiments.reproduce``).

Persistence (``workdir.Work``): each stage's output lives in the work directory (demos and
evaluation records as ``.npz``, models as orbax run directories ``models/set<d>/<variant>/``
with a leading seed axis, readable by ``experiments.evaluate``), so a run cut short
continues where it stopped; a work directory made with another config is refused.
"""
from __future__ import annotations

import dataclasses
import os
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import jax
import numpy as np

from fsrnn_jax import cae as cae_lib
from fsrnn_jax import (
    checkpoint,
    closed_loop,
    config_compat,
    dataset,
    diagnostics,
    models,
    multiseed,
    pipeline,
    workdir,
)
from fsrnn_jax import train as train_lib
from fsrnn_jax.normalize import JointNormalizer

DISTRIBUTIONS = ("random", "demo")


@dataclass(frozen=True)
class WorldSpec:
    """What the study's code needs to know of a world (its env and demonstrations are
    arguments): ``types``, the hidden types' names in index order (the door world's door
    types); ``groups``, the output dims by name, ``{name: (lo, hi)}`` (hi None: to the end;
    every variance diagnostic keeps them apart); ``motion_group``, the group that moves the
    robot (the candidates' diversity and imagined futures are measured on it, and the
    restricted-statistic variant reads it alone)."""

    types: tuple[str, ...]
    groups: Mapping[str, tuple[int, int | None]]
    motion_group: str

    def __post_init__(self):
        if self.motion_group not in self.groups:
            raise ValueError(f"motion group {self.motion_group!r} is not one of the groups "
                             f"{list(self.groups)}")

    @property
    def motion_dims(self) -> tuple[int, int | None]:
        return tuple(self.groups[self.motion_group])


# the door world's (push / pull / slide; arm joints, gripper, image features)
DOOR_SPEC = WorldSpec(("push", "pull", "slide"), diagnostics.GROUPS, "arm")
DIST_TEXT = {"random": "random door placements and start poses",
             "demo": "the demonstrations' own placements and start poses"}


@dataclass(frozen=True)
class Variant:
    """One model variant of the study. ``foresight``: ``ForesightConfig`` overrides as
    (name, value) pairs; ``params_of``: label of the variant whose trained parameters this
    one evaluates (None: trained itself); ``curve``: evaluated at every checkpoint;
    ``noise_of``: label of an earlier trained fsrnn variant whose training-time mean noise std
    this noise_rnn's state noise takes (``matched_noise``)."""

    label: str
    model: str
    foresight: tuple[tuple[str, Any], ...] = ()
    params_of: str | None = None
    curve: bool = False
    noise_of: str | None = None


def restricted_label(world: WorldSpec) -> str:
    """The label of the variant whose statistic reads the world's motion group alone."""
    return f"fsrnn {world.motion_group}-only statistic"


VARIANTS = (
    Variant("rnn", "rnn", curve=True),
    Variant("noise_rnn", "noise_rnn", curve=True),
    Variant("srnn", "srnn", curve=True),
    Variant("fsrnn", "fsrnn", curve=True),
    # the same variance-scaled noise, no selection: isolates the selection
    Variant("fsrnn n=1", "fsrnn", (("n", 1),)),
    Variant("fsrnn T=1", "fsrnn", (("horizon", 1),)),
    # noise scale and selection from the 4 arm joints' variance only (gripper excluded)
    Variant("fsrnn arm-only statistic", "fsrnn", (("dims", (0, 4)),)),
    # the fixed noise map (bounds 1e-3 .. 0.1 for every model) instead of the model's own range
    Variant("fsrnn fixed map", "fsrnn", (("f_map", "fixed"),)),
    # fsrnn n=1's amount of noise, not scaled by the uncertainty: isolates the scaling
    Variant("noise_rnn matched", "noise_rnn", noise_of="fsrnn n=1"),
    Variant("srnn + foresight at evaluation", "fsrnn", params_of="srnn"),
)


def world_variants(world: WorldSpec) -> tuple[Variant, ...]:
    """``VARIANTS`` for a world: the restricted statistic on its motion group (the door
    world's: the 4 arm joints, ``VARIANTS`` itself)."""
    old = restricted_label(DOOR_SPEC)
    return tuple(Variant(restricted_label(world), "fsrnn", (("dims", world.motion_dims),))
                 if v.label == old else v for v in VARIANTS)


@dataclass(frozen=True)
class EvalConfig:
    """episodes_per_type: random-distribution episodes per door type per member;
    demo_repeats: model keys per (demo placement, door type); analysis_per_type: episodes per
    type per member whose full state is kept for PCA / Lyapunov / attractor analysis."""

    episodes_per_type: int = 50
    steps: int = 160
    demo_repeats: int = 10
    seed: int = 1000
    analysis_per_type: int = 10


@dataclass(frozen=True)
class StudyConfig:
    """Everything that defines a study run. ``world``: the world's name (the caller maps it to
    its env, expert and ``WorldSpec``; a config saved before the field existed reads as the
    door world). ``door`` / ``expert``: the environment's and the demonstrator's configs (e.g.
    ``envs.door.DoorConfig``, ``envs.expert.ExpertConfig``; the image size comes from
    ``door``). ``cae`` None: a world without a camera (no CAE; the models read the normalised
    joints; ``cae_train`` is then not read, and None in the presets). ``model``: the shared
    model settings (cell, sizes, variance floor, foresight); each variant sets the model and
    its foresight overrides."""

    door: Any
    expert: Any
    world: str = "door"
    mode: str = "full"
    demo_sets: int = 8
    per_type: int = 5
    data_seed: int = 0
    seeds: tuple[int, ...] = (0, 1, 2)
    cae: cae_lib.CAEConfig | None = field(default_factory=cae_lib.CAEConfig)
    cae_train: cae_lib.CAETrainConfig | None = field(default_factory=cae_lib.CAETrainConfig)
    model: models.ModelConfig = field(default_factory=models.ModelConfig)
    train: train_lib.TrainConfig = field(default_factory=train_lib.TrainConfig)
    ckpt_every: int = 200
    variants: tuple[Variant, ...] = VARIANTS
    evaluation: EvalConfig = field(default_factory=EvalConfig)

    def __post_init__(self):
        labels = [v.label for v in self.variants]
        if len(set(labels)) != len(labels):
            raise ValueError(f"variant labels repeat: {labels}")
        trained = {v.label for v in self.variants if v.params_of is None}
        for i, v in enumerate(self.variants):
            if v.params_of is not None and v.params_of not in trained:
                raise ValueError(f"variant {v.label!r} evaluates {v.params_of!r}, which is "
                                 f"not a trained variant")
            if v.noise_of is not None:
                before = {u.label: u for u in self.variants[:i] if u.params_of is None}
                if v.model != "noise_rnn" or v.params_of is not None or \
                        before.get(v.noise_of, Variant("", "")).model != "fsrnn":
                    raise ValueError(f"variant {v.label!r}: noise_of needs a trained noise_rnn "
                                     f"and an fsrnn variant trained before it, got "
                                     f"{v.noise_of!r}")
        if self.demo_sets < 1 or len(self.seeds) < 1 or self.ckpt_every < 1:
            raise ValueError("need demo_sets >= 1, at least one seed and ckpt_every >= 1")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds repeat: {self.seeds}")

    def to_json(self) -> dict:
        return config_compat.to_json(self)


def members(cfg: StudyConfig) -> tuple[np.ndarray, np.ndarray]:
    """(set index [G], training seed [G]) of the members, set-major."""
    S = len(cfg.seeds)
    return (np.repeat(np.arange(cfg.demo_sets), S),
            np.tile(np.asarray(cfg.seeds, np.int64), cfg.demo_sets))


def demo_key(cfg: StudyConfig, d: int):
    """The expert's key of demo set ``d``."""
    return jax.random.PRNGKey(cfg.data_seed + d)


def matched_noise(fit: dict, label: str) -> float:
    """The mean noise std variant ``label`` used in training: its final-epoch ``noise_std``
    metric, mean over members (``fit``: final-epoch training metrics, ``train``'s second
    output, per variant)."""
    if label not in fit or "noise_std" not in fit[label]:
        raise ValueError(f"no training noise std of {label!r} to match (train it first)")
    return float(np.mean(fit[label]["noise_std"]))


def variant_config(cfg: StudyConfig, v: Variant, feats: pipeline.Features,
                   fit: dict | None = None) -> models.ModelConfig:
    """The model config a variant runs with (input sizes from the features; a noise-matched
    variant's noise std from ``fit``, see ``matched_noise``)."""
    fcfg = dataclasses.replace(cfg.model.foresight, **dict(v.foresight))
    mcfg = dataclasses.replace(cfg.model, model=v.model, foresight=fcfg)
    if v.noise_of is not None:
        mcfg = dataclasses.replace(mcfg, hidden_noise_std=matched_noise(fit or {}, v.noise_of))
    return pipeline.model_config(feats, mcfg)


def slug(label: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in label).strip("_")


# ----------------------------------------------------------------------------- stages

def features(work: workdir.Work, demos: list[dict], normalizer: JointNormalizer
             ) -> list[pipeline.Features]:
    """One CAE per demo set (saved as ``cae/set<d>/``, restored when present); without a CAE
    (``cfg.cae`` None, a world without a camera) the normalised joints
    (``pipeline.joint_features``)."""
    if work.cfg.cae is None:
        return [pipeline.joint_features(d["joints"], d["door_type"], normalizer) for d in demos]
    out = []
    for d, demo in enumerate(demos):
        if "images" not in demo:
            raise ValueError(f"demo set {d} has no images, but the study's config has a CAE "
                             f"(a world without a camera needs cae=None)")
        run_dir = work.path("cae", f"set{d}")
        cae_cfg = dataclasses.replace(work.cfg.cae, image_size=demo["images"].shape[2])
        params = checkpoint.restore_cae(run_dir, cae_cfg) if _has_cae(work, d) else None
        f = pipeline.make_features(demo["images"], demo["joints"], demo["door_type"],
                                   normalizer, work.cfg.cae, work.cfg.cae_train,
                                   cae_params=params)
        if params is None:
            checkpoint.save_cae(run_dir, f.cae_params)
        out.append(f)
    return out


def _has_cae(work: workdir.Work, d: int) -> bool:
    return os.path.isdir(work.path("cae", f"set{d}", "cae"))


def demo_shape(cfg: StudyConfig, world: WorldSpec = DOOR_SPEC) -> tuple[int, int]:
    """``(N, T)`` of each demo set as the config plans it: ``per_type`` demos of each of the
    world's types, ``door.demo_steps`` steps each."""
    return cfg.per_type * len(world.types), cfg.door.demo_steps


def cae_job(work: workdir.Work, normalizer: JointNormalizer, world: WorldSpec = DOOR_SPEC
            ) -> Callable[[], object] | None:
    """A job for ``fsrnn_jax.ahead.Pool``: one epoch of the CAE's training and the encoding,
    on blank demos of the shape the config plans (``demo_shape``), so that ``features``
    compiles none of its programs: the CAE's initialisation and training step, and the small
    eager operations around them, which compile once per process for their shapes. Its
    parameters are dropped. None without a CAE, or when every set's CAE is already in the
    work directory."""
    cfg = work.cfg
    if cfg.cae is None or all(_has_cae(work, d) for d in range(cfg.demo_sets)):
        return None
    n, t = demo_shape(cfg, world)
    cae_cfg = _planned_cae(cfg)
    s = cae_cfg.image_size

    def job():
        images = np.zeros((n, t, s, s, 3), np.uint8)
        params, _ = cae_lib.train_cae(images.reshape(n * t, s, s, 3), cae_cfg, cfg.cae_train,
                                      progress=False, epochs=1)
        jax.block_until_ready(pipeline.encode_sequences(
            params, cae_cfg, normalizer, images, np.zeros((n, t, normalizer.dim), np.float32)))
    return job


def _run_config(cfg: StudyConfig, mcfg, feats: pipeline.Features, demo: dict, d: int):
    data = {"joint_dim": feats.joint_dim,
            "image_size": None if feats.cae_cfg is None else feats.cae_cfg.image_size,
            "feature_dim": feats.feature_dim, "n_sequences": int(feats.x.shape[0]),
            "seq_len": int(feats.x.shape[1]), "demo_set": d,
            "fingerprint": dataset.fingerprint(demo),
            # which world and env config the demos came from (experiments.evaluate rebuilds it)
            "world": cfg.world, "env_config": config_compat.to_json(cfg.door)}
    return checkpoint.RunConfig(mcfg, cfg.train, feats.cae_cfg,
                                None if feats.cae_cfg is None else cfg.cae_train,
                                feats.normalizer, data, seeds=tuple(int(s) for s in cfg.seeds))


def check_demos(demos: list[dict]) -> None:
    """Refuse demonstration sets with a failed demo (the task learns from successes only)."""
    for d, demo in enumerate(demos):
        bad = np.flatnonzero(np.asarray(demo["success"]) < 0.5)
        if bad.size:
            raise ValueError(f"demo set {d}: demonstrations {bad.tolist()} did not open the "
                             f"door")


def train(work: workdir.Work, v: Variant, feats: list[pipeline.Features], demos: list[dict],
          fit: dict | None = None):
    """Train variant ``v`` on every member (or restore it from ``models/set<d>/<v>/``);
    ``fit``: the earlier variants' final-epoch metrics (a noise-matched variant reads its
    noise std there). Returns ({epoch: params [G, ...]}, final-epoch training metrics
    {name: [G]})."""
    cfg = work.cfg
    set_index, seeds = members(cfg)
    mcfg = variant_config(cfg, v, feats[0], fit)
    dirs = _model_dirs(work, v)
    want = _checkpoint_epochs(cfg)
    if is_trained(work, v):
        ckpts = {e: jax.tree_util.tree_map(lambda *a: np.concatenate(a), *[
            checkpoint.restore(r, e) for r in dirs]) for e in want}
        return ckpts, work.cached_arrays(os.path.join("train", slug(v.label)), dict)
    ckpts: dict[int, dict] = {}
    S = len(cfg.seeds)

    def on_checkpoint(epoch, params, opt_state):
        params, opt_state = jax.device_get((params, opt_state))
        ckpts[epoch] = params
        for d, run_dir in enumerate(dirs):
            part = lambda t: jax.tree_util.tree_map(lambda a: a[d * S:(d + 1) * S], t)  # noqa
            checkpoint.save_state(run_dir, train_lib.TrainState(part(params), part(opt_state),
                                                                epoch))

    for d, run_dir in enumerate(dirs):
        checkpoint.write_config(run_dir, _run_config(cfg, mcfg, feats[d], demos[d], d))
        if feats[d].cae_params is not None:
            checkpoint.save_cae(run_dir, feats[d].cae_params)
    xs = pipeline.member_inputs(feats, set_index)
    _, _, history = pipeline.train_models(xs, mcfg, cfg.train, [int(s) for s in seeds],
                                          cfg.ckpt_every, on_checkpoint)
    last = {k: np.asarray(v_) for k, v_ in history[-1].items() if isinstance(v_, list)}
    return ckpts, work.cached_arrays(os.path.join("train", slug(v.label)), lambda: last)


def _model_dirs(work: workdir.Work, v: Variant) -> list[str]:
    return [work.path("models", f"set{d}", slug(v.label)) for d in range(work.cfg.demo_sets)]


def is_trained(work: workdir.Work, v: Variant) -> bool:
    """Whether ``train`` restores variant ``v`` from the work directory (every checkpoint of
    every set and the final metrics are there) instead of training it."""
    want = _checkpoint_epochs(work.cfg)
    return (os.path.exists(work.path("train", slug(v.label) + ".npz"))
            and all(checkpoint.list_steps(r) == want for r in _model_dirs(work, v)))


def training_jobs(work: workdir.Work, feats: list[pipeline.Features]
                  ) -> dict[str, Callable[[], object]]:
    """Jobs for ``fsrnn_jax.ahead.Pool``, by variant label: compile the programs ``train``
    runs for each variant still to train (``multiseed.lower_training``), so that ``train``,
    run after its job, compiles none of them. A variant whose programs are an earlier one's
    gets no job: the noise std is an argument of the programs, so a noise-matched variant
    runs its noise_rnn's (whatever std its training measures)."""
    cfg = work.cfg
    _, seeds = members(cfg)
    x = jax.ShapeDtypeStruct((len(seeds),) + tuple(feats[0].x.shape), np.float32)
    return {label: lambda mcfg=mcfg: [low.compile() for low in multiseed.lower_training(
        x, mcfg, cfg.train, [int(s) for s in seeds], cfg.ckpt_every)]
        for label, mcfg in _programs_to_train(work, feats).items()}


def _programs_to_train(work: workdir.Work, feats: list[pipeline.Features]
                       ) -> dict[str, models.ModelConfig]:
    """The variants still to train whose programs no earlier one's are (configs equal up to
    their noise std, an argument of the programs, share them): {label: program config}."""
    out, seen = {}, set()
    for v, mcfg in zip(work.cfg.variants, program_configs(work.cfg, feats), strict=True):
        static = models.split_noise_std(mcfg)[0]
        if v.params_of is None and not is_trained(work, v) and static not in seen:
            seen.add(static)
            out[v.label] = mcfg
    return out


def init_job(work: workdir.Work, normalizer: JointNormalizer) -> Callable[[], object] | None:
    """A job for ``fsrnn_jax.ahead.Pool``: run the models' initialisation
    (``multiseed.init_states``, ``train_keys``) of every variant still to train, on the
    planned features, so that ``train`` compiles none of its small programs. It runs them
    rather than lowering a program: the initialisation is eager, each operation compiling once
    per process for its shapes (jitted, XLA would fold the variance bias
    ``log(expm1(var_init))`` at compile time and its last bit differs from the eager one's).
    None when every variant is trained."""
    cfg = work.cfg
    seeds = [int(s) for s in members(cfg)[1]]
    todo = [models.split_noise_std(mcfg)[0] for mcfg in _programs_to_train(
        work, [planned_features(cfg, normalizer)]).values()]
    if not todo:
        return None

    def job():
        multiseed.train_keys(seeds)
        for mcfg in todo:
            jax.block_until_ready(multiseed.init_states(mcfg, cfg.train, seeds))
    return job


def _checkpoint_epochs(cfg: StudyConfig) -> list[int]:
    """The epochs with a checkpoint: 0 and the end of each of ``train_seeds``' chunks."""
    return [0] + [e + k for e, k in multiseed.chunks(cfg.train.epochs, cfg.ckpt_every)]


FULL_FIELDS = ("final_success", "success", "opening", "grasped", "noise_std", "chosen", "var",
               "mean", "joints", "door_type")
ANALYSIS_FIELDS = ("hidden", "x", "state", "cell_state", "qpos", "mocap_pos")


def analysis_subset(types: np.ndarray, per_type: int) -> np.ndarray:
    """Episode indices kept with their full state: the first ``per_type`` of each type."""
    return np.concatenate([np.flatnonzero(types == t)[:per_type]
                           for t in range(int(types.max()) + 1)])


def program_configs(cfg: StudyConfig, feats: list[pipeline.Features]
                    ) -> list[models.ModelConfig]:
    """The variants' configs as their programs see them, before training: a noise-matched
    variant's std is an argument of the programs, so any value gives the same program; it is
    NaN here, the std not being measured yet (an evaluator built on these configs refuses a
    call without the stds, ``pipeline.make_evaluator``)."""
    out = []
    for v in cfg.variants:
        c = variant_config(cfg, dataclasses.replace(v, noise_of=None), feats[0])
        out.append(c if v.noise_of is None else dataclasses.replace(c, hidden_noise_std=np.nan))
    return out


def _planned_cae(cfg: StudyConfig) -> cae_lib.CAEConfig | None:
    """Each set's CAE config before the demos exist: the image size from ``cfg.door``."""
    return None if cfg.cae is None else dataclasses.replace(cfg.cae,
                                                            image_size=cfg.door.image_size)


def planned_features(cfg: StudyConfig, normalizer: JointNormalizer) -> pipeline.Features:
    """The features as the programs see them, before the demos exist: no data (``x [0, 0,
    D]``, no CAE parameters), each set's CAE config (image size from ``cfg.door``) and the
    normaliser; what ``evaluator`` needs. ``evaluate`` checks them against the real ones."""
    cae_cfg = _planned_cae(cfg)
    dim = normalizer.dim + (0 if cae_cfg is None else cae_cfg.feature_dim)
    return pipeline.Features(np.zeros((0, 0, dim), np.float32), np.zeros(0, np.int32), cae_cfg,
                             None, normalizer, [])


def evaluator(cfg: StudyConfig, env, normalizer: JointNormalizer) -> closed_loop.Evaluator:
    """The evaluation's program: every variant in one (``pipeline.make_evaluator``). It needs
    neither the data nor training metrics: the noise stds are an argument, which ``evaluate``
    passes with each call (a noise-matched variant's measured in training), so it can be
    built, and compiled (``evaluation_job``), when the study starts."""
    planned = planned_features(cfg, normalizer)
    cfgs = program_configs(cfg, [planned])
    spec = closed_loop.PolicySpec(cfgs[-1], planned.cae_cfg, normalizer)
    return pipeline.make_evaluator(env, spec, cfgs, cfg.evaluation.steps, record_state=True)


def _template(cfg: StudyConfig, feats: list[pipeline.Features]):
    """The union parameter structure ``[G, ...]`` of the evaluator's calls (a stochastic
    model's, zeros filling what a model lacks: ``pipeline.union_params``)."""
    fs_cfg = next(c for c in program_configs(cfg, feats) if c.stochastic)
    return multiseed.init_states(fs_cfg, cfg.train, [0] * len(members(cfg)[1]))[0]


def _episodes(cfg: StudyConfig, reset_keys: list, world: WorldSpec) -> dict:
    """{dist: (keys [B, G, 2, 2], door types [B])} of ``evaluate``'s calls; ``reset_keys``:
    each demo set's reset keys."""
    ecfg, (set_index, _) = cfg.evaluation, members(cfg)
    return {"random": pipeline.random_episode_keys(
                [ecfg.seed + d for d in range(cfg.demo_sets)], ecfg.episodes_per_type,
                set_index, len(world.types))[:2],
            "demo": pipeline.demo_episode_keys(reset_keys, ecfg.demo_repeats, ecfg.seed,
                                               set_index, len(world.types))[:2]}


def _eval_record_name(v: Variant, dist: str, epoch: int) -> str:
    return f"eval/{slug(v.label)}_{dist}_e{epoch}"


def _spec(a) -> jax.ShapeDtypeStruct:
    return jax.ShapeDtypeStruct(np.shape(a), a.dtype)


def evaluation_specs(cfg: StudyConfig, normalizer: JointNormalizer, world: WorldSpec = DOOR_SPEC
                     ) -> tuple[dict, dict]:
    """The shapes of ``evaluate``'s calls of the evaluator, from the config alone: (params,
    {dist: (keys, door types)}), as ``jax.ShapeDtypeStruct``s (params: ``pipeline.eval_params``
    of the union template and the members' CAE parameters, noise stds given). The demos'
    reset keys are planned by their layout: ``per_type`` placements per set, the door types of
    one demo index sharing one (``pipeline.demo_episode_keys``)."""
    planned, G = planned_features(cfg, normalizer), len(members(cfg)[1])
    template = jax.eval_shape(lambda: _template(cfg, [planned]))
    cae = None if planned.cae_cfg is None else jax.tree_util.tree_map(
        lambda a: jax.ShapeDtypeStruct((G,) + a.shape, a.dtype),
        jax.eval_shape(lambda: cae_lib.init_params(jax.random.PRNGKey(0), planned.cae_cfg)))
    params = pipeline.eval_params(0, template, cae, np.zeros(len(cfg.variants), np.float32))
    place = np.tile(np.arange(cfg.per_type, dtype=np.uint32), len(world.types))
    reset_keys = [np.stack([np.zeros_like(place), place], -1)] * cfg.demo_sets
    episodes = _episodes(cfg, reset_keys, world)
    return (jax.tree_util.tree_map(_spec, params),
            {d: (_spec(k), _spec(t)) for d, (k, t) in episodes.items()})


def evaluation_job(work: workdir.Work, ev: closed_loop.Evaluator, normalizer: JointNormalizer,
                   world: WorldSpec = DOOR_SPEC) -> Callable[[], object] | None:
    """A job for ``fsrnn_jax.ahead.Pool``: compile ``ev`` (``evaluator``) for both
    distributions' calls (``evaluation_specs``), so that ``evaluate`` compiles nothing of it.
    None when every final record is already in the work directory, or when ``ev`` spans
    several devices (its arguments are then padded and placed at each call)."""
    cfg = work.cfg
    final = _checkpoint_epochs(cfg)[-1]
    done = all(os.path.exists(work.path(_eval_record_name(v, "demo", final) + ".npz"))
               for v in cfg.variants)
    if done or ev.num_devices > 1:
        return None

    def job():
        params, episodes = evaluation_specs(cfg, normalizer, world)
        for k, t in {(k.shape, t.shape): (k, t) for k, t in episodes.values()}.values():
            ev.lower(params, k, t).compile()
    return job


def evaluate(work: workdir.Work, env, feats: list[pipeline.Features], trained: dict,
             demos: list[dict], fit: dict, world: WorldSpec = DOOR_SPEC,
             ev: closed_loop.Evaluator | None = None) -> tuple[list[dict], dict]:
    """Every variant in closed loop (see the module docstring); ``world``: the world's spec
    (its type names label the rows); ``ev``: the program (``evaluator``; built here if None).
    Returns (rows, records):
    rows of per-member success per (variant, distribution, epoch, door type); records
    ``{(label, dist): evaluated record}`` at the final epoch (``FULL_FIELDS`` for every
    episode, ``ANALYSIS_FIELDS`` for ``analysis_subset``, members on axis 0)."""
    cfg, ecfg = work.cfg, work.cfg.evaluation
    set_index, seeds = members(cfg)
    planned = planned_features(cfg, feats[0].normalizer)
    if (planned.cae_cfg, planned.x.shape[-1]) != (feats[0].cae_cfg, feats[0].x.shape[-1]):
        raise ValueError(f"the features (CAE {feats[0].cae_cfg}, D={feats[0].x.shape[-1]}) are "
                         f"not those the evaluator was built for (CAE {planned.cae_cfg}, "
                         f"D={planned.x.shape[-1]})")
    noise = np.asarray([models.split_noise_std(variant_config(cfg, v, feats[0], fit))[1]
                        for v in cfg.variants], np.float32)
    template = jax.device_get(_template(cfg, feats))
    cae = None if feats[0].cae_params is None else jax.tree_util.tree_map(
        lambda *a: np.stack(a), *[feats[i].cae_params for i in set_index])
    episodes = _episodes(cfg, [dm["reset_keys"] for dm in demos], world)
    if ev is None:
        ev = evaluator(cfg, env, feats[0].normalizer)
    else:  # built, and maybe compiled, ahead: say so if these calls are not what it planned
        real = (jax.tree_util.tree_map(_spec, pipeline.eval_params(0, template, cae, noise)),
                {d: (_spec(k), _spec(t)) for d, (k, t) in episodes.items()})
        if real != evaluation_specs(cfg, feats[0].normalizer, world):
            warnings.warn("the evaluation's calls differ in shape from study.evaluation_specs: "
                          "an evaluator compiled ahead compiles again", stacklevel=2)
    rows, records = [], {}
    for vi, v in enumerate(cfg.variants):
        ck = trained[v.params_of or v.label]
        final = max(ck)
        jobs = [("random", e) for e in sorted(ck) if e > 0 and (v.curve or e == final)]
        jobs.append(("demo", final))
        for dist, e in jobs:
            name = _eval_record_name(v, dist, e)
            keys, types = episodes[dist]

            def run(vi=vi, p=ck[e], keys=keys, types=types, last=e == final):
                out = ev(pipeline.eval_params(vi, pipeline.union_params(p, template), cae,
                                              noise), keys, types)
                if not last:
                    return jax.device_get({k: out[k] for k in ("final_success", "grasped",
                                                               "opening")})
                sub = analysis_subset(types, ecfg.analysis_per_type)
                out = jax.device_get(out)
                rec = {k: out[k] for k in FULL_FIELDS}
                rec.update({k: np.asarray(out[k])[:, sub] for k in ANALYSIS_FIELDS})
                rec["analysis_index"] = sub
                return rec

            rec = work.cached_arrays(name, run)
            rows += success_rows(v.label, dist, e, rec, np.asarray(types), set_index, seeds,
                                 world.types)
            if e == final:
                records[(v.label, dist)] = {**rec, "door_type": np.asarray(types),
                                            "set_index": set_index, "seed": seeds}
    return rows, records


ROW_FIELDS = ("model", "dist", "set", "seed", "epoch", "door_type", "episodes", "success",
              "grasped", "success_given_grasp", "final_opening")


def success_rows(label: str, dist: str, epoch: int, rec: dict, types: np.ndarray,
                 set_index: np.ndarray, seeds: np.ndarray,
                 door_names: tuple[str, ...] = DOOR_SPEC.types) -> list[dict]:
    """One row per (member, door type): success, grasp rate, success among grasped episodes
    (None if none grasped), mean final opening."""
    succ = np.asarray(rec["final_success"]) > 0.5          # [G, B]
    grasp = np.asarray(rec["grasped"]).any(-1)             # [G, B]
    opening = np.asarray(rec["opening"])[..., -1]
    rows = []
    for g in range(succ.shape[0]):
        for t, name in enumerate(door_names):
            m = types == t
            ng = int(grasp[g, m].sum())
            rows.append({"model": label, "dist": dist, "set": int(set_index[g]),
                         "seed": int(seeds[g]), "epoch": int(epoch), "door_type": name,
                         "episodes": int(m.sum()), "success": float(succ[g, m].mean()),
                         "grasped": float(grasp[g, m].mean()),
                         "success_given_grasp": float(succ[g, m & grasp[g]].mean()) if ng
                         else None, "final_opening": float(opening[g, m].mean())})
    return rows
