"""Run directories: configs, orbax checkpoints, metrics; everything the evaluator restores.

Layout of ``RUN/``::

    config.json       model / train / cae / cae_train configs, joint normaliser, data info
    cae/              orbax checkpoint of the frozen CAE params
    ckpt/<epoch>/     orbax checkpoints {params, opt_state} of the RNN, all kept
    metrics.jsonl     one JSON line per RNN epoch (epoch, loss terms, time)
    cae_metrics.jsonl one JSON line per CAE epoch
"""
from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass

import jax
import orbax.checkpoint as ocp

from fsrnn_jax import cae as C
from fsrnn_jax import foresight as fs
from fsrnn_jax import models as M
from fsrnn_jax import train as T
from fsrnn_jax.normalize import JointNormalizer

CONFIG = "config.json"
FORMAT_VERSION = 1


def _tuples(d: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


def _build(cls, d: dict, what: str):
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise ValueError(f"{what} config has unknown fields {sorted(unknown)}")
    return cls(**_tuples(d))


def model_config_from_dict(d: dict) -> M.ModelConfig:
    d = dict(d)
    fcfg = _build(fs.ForesightConfig, d.pop("foresight", {}), "foresight")
    return dataclasses.replace(_build(M.ModelConfig, d, "model"), foresight=fcfg)


@dataclass(frozen=True)
class RunConfig:
    """Everything that defines a run. ``data``: joint_dim, image_size, feature_dim and the
    dataset's descriptive meta (door_types, joint_names, control_dt)."""

    model: M.ModelConfig
    train: T.TrainConfig
    cae: C.CAEConfig
    cae_train: C.CAETrainConfig
    normalizer: JointNormalizer
    data: dict

    def to_json(self) -> dict:
        return {"version": FORMAT_VERSION, "model": dataclasses.asdict(self.model),
                "train": dataclasses.asdict(self.train), "cae": dataclasses.asdict(self.cae),
                "cae_train": dataclasses.asdict(self.cae_train),
                "normalizer": dataclasses.asdict(self.normalizer), "data": self.data}

    @classmethod
    def from_json(cls, d: dict) -> "RunConfig":
        if d.get("version") != FORMAT_VERSION:
            raise ValueError(f"run format version {d.get('version')} != {FORMAT_VERSION}")
        return cls(model_config_from_dict(d["model"]), _build(T.TrainConfig, d["train"], "train"),
                   _build(C.CAEConfig, d["cae"], "cae"),
                   _build(C.CAETrainConfig, d["cae_train"], "cae_train"),
                   _build(JointNormalizer, d["normalizer"], "normalizer"), d["data"])


def _abs(path: str) -> str:
    return os.path.abspath(os.fspath(path))


def write_config(run_dir: str, rc: RunConfig) -> None:
    os.makedirs(run_dir, exist_ok=True)
    tmp = os.path.join(run_dir, CONFIG + ".tmp")
    with open(tmp, "w") as f:
        json.dump(rc.to_json(), f, indent=2)
    os.replace(tmp, os.path.join(run_dir, CONFIG))


def read_config(run_dir: str) -> RunConfig:
    path = os.path.join(run_dir, CONFIG)
    if not os.path.exists(path):
        raise ValueError(f"{run_dir} is not a run directory (no {CONFIG})")
    with open(path) as f:
        return RunConfig.from_json(json.load(f))


def check_compatible(old: RunConfig, new: RunConfig, run_dir: str) -> None:
    """Raise ValueError if ``new`` cannot continue the run saved as ``old``. Only
    ``train.epochs`` may differ (resuming to more epochs is the point)."""
    for key in ("joint_dim", "image_size"):
        if old.data.get(key) != new.data.get(key):
            raise ValueError(f"dataset has {key}={new.data.get(key)} but run {run_dir} was "
                             f"trained with {key}={old.data.get(key)}")
    a = dataclasses.replace(old, train=dataclasses.replace(old.train, epochs=0)).to_json()
    b = dataclasses.replace(new, train=dataclasses.replace(new.train, epochs=0)).to_json()
    a["data"] = {k: a["data"].get(k) for k in ("joint_dim", "image_size", "feature_dim")}
    b["data"] = {k: b["data"].get(k) for k in ("joint_dim", "image_size", "feature_dim")}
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
    return {n: (tuple(x.shape), str(x.dtype)) for n, x in zip(names, leaves)}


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


def save_state(run_dir: str, state: T.TrainState) -> None:
    """Write checkpoint ``ckpt/<state.epoch>`` (synchronously; atomic via orbax's tmp dirs)."""
    with _manager(run_dir) as mgr:
        mgr.save(state.epoch, args=ocp.args.StandardSave(
            {"params": state.params, "opt_state": state.opt_state}), force=True)
        mgr.wait_until_finished()


def list_steps(run_dir: str) -> list[int]:
    """Saved RNN checkpoint steps (= completed epochs), ascending."""
    if not os.path.isdir(os.path.join(run_dir, "ckpt")):
        return []
    with _manager(run_dir) as mgr:
        return sorted(mgr.all_steps())


def restore_state(run_dir: str, step: int | None = None) -> T.TrainState:
    """Restore params and optimiser state of ``step`` (latest if None)."""
    rc = read_config(run_dir)
    steps = list_steps(run_dir)
    if not steps:
        raise ValueError(f"run {run_dir} has no checkpoints")
    step = steps[-1] if step is None else step
    if step not in steps:
        raise ValueError(f"run {run_dir} has no checkpoint {step}; it has {steps}")
    template = T.init_train_state(rc.model, rc.train)
    target = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct,
                                    {"params": template.params, "opt_state": template.opt_state})
    with _manager(run_dir) as mgr:
        _check_matches(mgr.item_metadata(step), target, f"checkpoint {step} of {run_dir}")
        tree = mgr.restore(step, args=ocp.args.StandardRestore(target))
    return T.TrainState(tree["params"], tree["opt_state"], step)


def restore(run_dir: str, step: int | None = None):
    """RNN params of checkpoint ``step`` (latest if None)."""
    return restore_state(run_dir, step).params


def save_cae(run_dir: str, params) -> None:
    path = os.path.join(_abs(run_dir), "cae")
    with ocp.StandardCheckpointer() as ckptr:
        ckptr.save(path, params, force=True)


def restore_cae(run_dir: str, cfg: C.CAEConfig):
    path = os.path.join(_abs(run_dir), "cae")
    if not os.path.isdir(path):
        raise ValueError(f"run {run_dir} has no CAE checkpoint")
    target = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct,
                                    C.init_params(jax.random.PRNGKey(0), cfg))
    with ocp.StandardCheckpointer() as ckptr:
        _check_matches(ckptr.metadata(path), target, f"CAE checkpoint of {run_dir}")
        return ckptr.restore(path, target)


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
