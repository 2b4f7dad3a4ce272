"""Run directories: configs, orbax checkpoints, metrics; everything the evaluator restores.

Layout of ``RUN/``::

    config.json       RunConfig: model / train / cae / cae_train configs, joint normaliser,
                      data info (shapes, dataset fingerprint), seeds
    cae/              orbax checkpoint of the frozen CAE params
    ckpt/<epoch>/     orbax checkpoints {params, opt_state} of the RNN, all kept
    metrics.jsonl     one JSON line per RNN epoch (epoch, loss terms, time)
    cae_metrics.jsonl one JSON line per CAE epoch

A run holds one model trained once (``RunConfig.seeds`` None: params as
``train.init_train_state`` makes them, training seed ``train.seed``) or ``S`` members trained
as one vmapped program (``seeds`` a tuple: every params / opt_state leaf has a leading ``[S]``
axis and member ``i`` was trained with seed ``seeds[i]``, as ``multiseed.init_states`` stacks
them). Writers use ``write_config``, ``save_cae`` and ``save_state``; readers ``read_config``,
``restore_cae``, ``list_steps`` and ``restore_state`` / ``restore``. Every reading error is a
one-line ``ValueError`` naming the file and what is wrong.
"""
from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass

import jax
import orbax.checkpoint as ocp

from fsrnn_jax import cae as cae_lib
from fsrnn_jax import foresight, models, multiseed
from fsrnn_jax import train as train_lib
from fsrnn_jax.normalize import JointNormalizer

CONFIG = "config.json"
FORMAT_VERSION = 2  # 2 added ``seeds``; version-1 files (no seeds: single runs) still read
_READABLE_VERSIONS = (1, 2)
_ITEM = "default"  # the item folder orbax's CheckpointManager writes inside ckpt/<step>/


def _tuples(d: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


def _build(cls, d: dict, what: str):
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise ValueError(f"{what} config has unknown fields {sorted(unknown)}")
    # a field added since the file was written reads as its behaviour from before
    # (``config_compat``: ``metadata['absent']``, else the default)
    old = {f.name: f.metadata["absent"] for f in dataclasses.fields(cls)
           if "absent" in f.metadata and f.name not in d}
    return cls(**_tuples({**old, **d}))


def model_config_from_dict(d: dict) -> models.ModelConfig:
    d = dict(d)
    fcfg = _build(foresight.ForesightConfig, d.pop("foresight", {}), "foresight")
    return dataclasses.replace(_build(models.ModelConfig, d, "model"), foresight=fcfg)


@dataclass(frozen=True)
class RunConfig:
    """Everything that defines a run. ``data``: joint_dim, image_size, feature_dim, the
    dataset's ``fingerprint`` (``dataset.fingerprint``) and descriptive meta (door_types,
    joint_names, control_dt, path). ``seeds``: None for a single run, else the training seed
    of each stacked member (see the module docstring)."""

    model: models.ModelConfig
    train: train_lib.TrainConfig
    cae: cae_lib.CAEConfig
    cae_train: cae_lib.CAETrainConfig
    normalizer: JointNormalizer
    data: dict
    seeds: tuple[int, ...] | None = None

    def __post_init__(self):
        if self.seeds is not None:
            if not self.seeds or len(set(self.seeds)) != len(self.seeds):
                raise ValueError(f"seeds must be a non-empty tuple of distinct ints, got "
                                 f"{self.seeds}")
            object.__setattr__(self, "seeds", tuple(int(s) for s in self.seeds))

    def to_json(self) -> dict:
        return {"version": FORMAT_VERSION, "model": dataclasses.asdict(self.model),
                "train": dataclasses.asdict(self.train), "cae": dataclasses.asdict(self.cae),
                "cae_train": dataclasses.asdict(self.cae_train),
                "normalizer": dataclasses.asdict(self.normalizer), "data": self.data,
                "seeds": None if self.seeds is None else list(self.seeds)}

    @classmethod
    def from_json(cls, d: dict) -> RunConfig:
        if d.get("version") not in _READABLE_VERSIONS:
            raise ValueError(f"run format version {d.get('version')} is not one of "
                             f"{list(_READABLE_VERSIONS)}")
        seeds = d.get("seeds")
        return cls(model_config_from_dict(d["model"]),
                   _build(train_lib.TrainConfig, d["train"], "train"),
                   _build(cae_lib.CAEConfig, d["cae"], "cae"),
                   _build(cae_lib.CAETrainConfig, d["cae_train"], "cae_train"),
                   _build(JointNormalizer, d["normalizer"], "normalizer"), d["data"],
                   None if seeds is None else tuple(seeds))


def _abs(path: str) -> str:
    return os.path.abspath(os.fspath(path))


def is_run_dir(path: str) -> bool:
    """Whether ``path`` holds a run's config.json."""
    return os.path.isfile(os.path.join(path, CONFIG))


def write_config(run_dir: str, rc: RunConfig) -> None:
    """Write ``RUN/config.json`` atomically (creating ``run_dir``)."""
    os.makedirs(run_dir, exist_ok=True)
    tmp = os.path.join(run_dir, CONFIG + ".tmp")
    with open(tmp, "w") as f:
        json.dump(rc.to_json(), f, indent=2)
    os.replace(tmp, os.path.join(run_dir, CONFIG))


def read_config(run_dir: str) -> RunConfig:
    path = os.path.join(run_dir, CONFIG)
    if not os.path.exists(path):
        raise ValueError(f"{run_dir} is not a run directory (no {CONFIG})")
    try:
        with open(path) as f:
            d = json.load(f)
        return RunConfig.from_json(d)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON ({e})") from None
    except (KeyError, TypeError, ValueError) as e:
        msg = f"missing {e}" if isinstance(e, KeyError) else str(e)
        raise ValueError(f"{path}: {msg}".replace("\n", " ")) from None


_DATA_KEYS = ("joint_dim", "image_size", "feature_dim")


def check_compatible(old: RunConfig, new: RunConfig, run_dir: str) -> None:
    """Raise ValueError if ``new`` cannot continue the run saved as ``old``. Only
    ``train.epochs`` may differ (resuming to more epochs is the point), and the dataset must
    be the same (by fingerprint, where the run recorded one)."""
    for key in ("joint_dim", "image_size"):
        if old.data.get(key) != new.data.get(key):
            raise ValueError(f"dataset has {key}={new.data.get(key)} but run {run_dir} was "
                             f"trained with {key}={old.data.get(key)}")
    fp_old, fp_new = old.data.get("fingerprint"), new.data.get("fingerprint")
    if fp_old is not None and fp_old != fp_new:
        raise ValueError(f"dataset {new.data.get('path', '(given arrays)')} (fingerprint "
                         f"{str(fp_new)[:12]}) is not the dataset run {run_dir} was trained on "
                         f"({old.data.get('path', '?')}, fingerprint {fp_old[:12]}); "
                         f"use a new --out directory")
    if old.seeds != new.seeds:
        raise ValueError(f"run {run_dir} was trained with seeds {old.seeds}, not {new.seeds}; "
                         f"use a new --out directory")
    a = dataclasses.replace(old, train=dataclasses.replace(old.train, epochs=0)).to_json()
    b = dataclasses.replace(new, train=dataclasses.replace(new.train, epochs=0)).to_json()
    a["data"] = {k: a["data"].get(k) for k in _DATA_KEYS}
    b["data"] = {k: b["data"].get(k) for k in _DATA_KEYS}
    diff = sorted(f"{s}.{k}" for s in a if isinstance(a[s], dict)
                  for k in set(a[s]) | set(b[s]) if a[s].get(k) != b[s].get(k))
    if diff:
        raise ValueError(f"run {run_dir} was made with another config (differs in "
                         f"{', '.join(diff)}); use a new --out directory")


# ----------------------------------------------------------------------------- orbax

def _manager(run_dir: str) -> ocp.CheckpointManager:
    opts = ocp.CheckpointManagerOptions(max_to_keep=None, create=True,
                                        enable_async_checkpointing=False)
    return ocp.CheckpointManager(os.path.join(_abs(run_dir), "ckpt"), options=opts,
                                 item_handlers=ocp.StandardCheckpointHandler())


def _shapes_by_name(tree) -> dict:
    """{orbax param name: (shape, dtype)}; the names orbax stores in its metadata."""
    names = jax.tree_util.tree_leaves(ocp.tree.get_param_names(tree, include_empty_nodes=False))
    leaves = jax.tree_util.tree_leaves(tree)
    return {n: (tuple(x.shape), str(x.dtype)) for n, x in zip(names, leaves, strict=True)}


def _check_matches(metadata, target, what: str) -> None:
    """Compare a checkpoint's stored shapes with the template's before reading any array.

    A mismatched orbax restore fails mid-read and leaves its async read coroutines to be
    garbage-collected later, where they surface as unraisable exceptions in unrelated code;
    checking the metadata first means a wrong config never starts a read."""
    metadata = getattr(metadata, "item_metadata", metadata)  # Checkpointer wraps it in StepMetadata
    stored = {}
    for leaf in jax.tree_util.tree_leaves(getattr(metadata, "tree", metadata),
                                          is_leaf=lambda x: hasattr(x, "shape")):
        stored[leaf.name] = (tuple(leaf.shape), str(leaf.dtype))
    wanted = _shapes_by_name(target)
    bad = sorted(set(stored) ^ set(wanted)) or sorted(
        n for n in wanted if stored[n] != wanted[n])
    if bad:
        n = bad[0]
        raise ValueError(f"{what} does not match its config: {n} is stored as "
                         f"{stored.get(n, 'absent')} but the config needs "
                         f"{wanted.get(n, 'absent')} ({len(bad)} arrays differ)")


def _one_line(e: BaseException) -> str:
    first = (str(e).strip().splitlines() or [""])[0]
    return f"{type(e).__name__}: {first[:200]}"


def _read(what: str, path: str, fix: str, read):
    """``read()`` with orbax/tensorstore failures (damaged or missing array files) turned
    into one line naming ``path``."""
    try:
        return read()
    except ValueError as e:
        if str(e).startswith(what):  # our own metadata check: already one line
            raise
        raise ValueError(f"{what} ({path}) cannot be read: {_one_line(e)}; {fix}") from None
    except Exception as e:  # tensorstore raises plain ValueError/OSError/RuntimeError kinds
        raise ValueError(f"{what} ({path}) cannot be read: {_one_line(e)}; {fix}") from None


def _as_tree(state: train_lib.TrainState) -> dict:
    return {"params": state.params, "opt_state": state.opt_state}


def save_state(run_dir: str, state: train_lib.TrainState) -> None:
    """Write checkpoint ``ckpt/<state.epoch>`` of a single or stacked state (synchronously;
    atomic via orbax's tmp dirs)."""
    with _manager(run_dir) as mgr:
        mgr.save(state.epoch, args=ocp.args.StandardSave(_as_tree(state)), force=True)
        mgr.wait_until_finished()


def list_steps(run_dir: str) -> list[int]:
    """Saved RNN checkpoint steps (= completed epochs), ascending."""
    if not os.path.isdir(os.path.join(run_dir, "ckpt")):
        return []
    with _manager(run_dir) as mgr:
        return sorted(mgr.all_steps())


def init_state(rc: RunConfig) -> train_lib.TrainState:
    """The epoch-0 state of a run: ``train.init_train_state``, stacked over ``rc.seeds``."""
    if rc.seeds is None:
        return train_lib.init_train_state(rc.model, rc.train)
    params, opt_state = multiseed.init_states(rc.model, rc.train, rc.seeds)
    return train_lib.TrainState(params, opt_state, 0)


def restore_state(run_dir: str, step: int | None = None) -> train_lib.TrainState:
    """Restore params and optimiser state of ``step`` (latest if None); stacked ``[S, ...]``
    when the run has ``seeds``."""
    rc = read_config(run_dir)
    steps = list_steps(run_dir)
    if not steps:
        raise ValueError(f"run {run_dir} has no checkpoints")
    step = steps[-1] if step is None else step
    if step not in steps:
        raise ValueError(f"run {run_dir} has no checkpoint {step}; it has {steps}")
    target = jax.eval_shape(lambda: _as_tree(init_state(rc)))
    path = os.path.join(run_dir, "ckpt", str(step))
    what = f"checkpoint {step} of {run_dir}"
    fix = (f"delete {path} to use an earlier checkpoint ({[s for s in steps if s < step]})"
           if len(steps) > 1 else "train the run again")
    if not os.path.isdir(os.path.join(path, _ITEM)):
        raise ValueError(f"{what} is incomplete ({os.path.join(path, _ITEM)} is missing); {fix}")
    with _manager(run_dir) as mgr:
        def read():
            _check_matches(mgr.item_metadata(step), target, what)
            return mgr.restore(step, args=ocp.args.StandardRestore(target))
        tree = _read(what, path, fix, read)
    return train_lib.TrainState(tree["params"], tree["opt_state"], step)


def restore(run_dir: str, step: int | None = None):
    """RNN params of checkpoint ``step`` (latest if None); stacked when the run has seeds."""
    return restore_state(run_dir, step).params


def save_cae(run_dir: str, params) -> None:
    """Write the CAE params to ``RUN/cae`` (one CAE per run, shared by all its members)."""
    path = os.path.join(_abs(run_dir), "cae")
    with ocp.StandardCheckpointer() as ckptr:
        ckptr.save(path, params, force=True)


def restore_cae(run_dir: str, cfg: cae_lib.CAEConfig):
    path = os.path.join(_abs(run_dir), "cae")
    if not os.path.isdir(path):
        raise ValueError(f"run {run_dir} has no CAE checkpoint ({path} is missing)")
    target = jax.eval_shape(lambda: cae_lib.init_params(jax.random.PRNGKey(0), cfg))
    what = f"CAE checkpoint of {run_dir}"
    with ocp.StandardCheckpointer() as ckptr:
        def read():
            _check_matches(ckptr.metadata(path), target, what)
            return ckptr.restore(path, target)
        return _read(what, path, "train the run again in a new directory", read)


def append_jsonl(path: str, rec: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(rec) + "\n")


def read_jsonl(path: str) -> list[dict]:
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def truncate_metrics(path: str, last_epoch: int) -> None:
    """Drop metric lines after ``last_epoch`` (written after the checkpoint we resume from)."""
    recs = [r for r in read_jsonl(path) if r["epoch"] <= last_epoch]
    with open(path, "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in recs)
