"""Configs saved before a field existed read as having that field's default."""
import dataclasses
import json

import pytest

from experiments import premise as cli
from fsrnn_jax import config_compat, workdir


def drop(d, path):
    """A copy of nested dict ``d`` without the dotted ``path``."""
    head, _, rest = path.partition(".")
    return {k: (drop(v, rest) if k == head and rest else v) for k, v in d.items()
            if not (k == head and not rest)}


def test_an_older_config_without_a_new_field_matches():
    cfg = cli.FULL
    saved = cfg.to_json()
    old = drop(saved, "door.camera.caster")
    assert "caster" not in old["door"]["camera"] and old != saved
    assert config_compat.matches(cfg, old)
    assert config_compat.complete(cfg, old) == saved
    # the same old file against a config that uses another caster: not the same
    cam = dataclasses.replace(cfg.door.camera, caster="primitives")
    other = dataclasses.replace(cfg, door=dataclasses.replace(cfg.door, camera=cam))
    assert not config_compat.matches(other, old)


def test_a_new_field_with_a_new_behaviour_reads_as_the_old_one():
    # the running noise map is the default; a config saved before f_map existed ran the fixed
    cfg = cli.FULL
    saved = cfg.to_json()
    assert saved["model"]["foresight"]["f_map"] == "running"
    old = drop(saved, "model.foresight.f_map")
    assert config_compat.complete(cfg, old)["model"]["foresight"]["f_map"] == "fixed"
    assert not config_compat.matches(cfg, old)
    fixed = dataclasses.replace(cfg, model=dataclasses.replace(
        cfg.model, foresight=dataclasses.replace(cfg.model.foresight, f_map="fixed")))
    assert config_compat.matches(fixed, old)


def test_changed_removed_and_unknown_fields_differ():
    cfg = cli.FULL
    saved = cfg.to_json()
    assert not config_compat.matches(cfg, {**saved, "seeds": [9]})
    assert not config_compat.matches(cfg, {**saved, "gone": 1})        # a field since removed
    assert not config_compat.matches(cfg, drop(saved, "door"))         # no default: missing


def test_work_directory_of_an_older_config_resumes(tmp_path):
    cfg = cli.QUICK
    workdir.Work(str(tmp_path), cfg, ["a"], progress=False)
    meta = tmp_path / "study.json"
    m = json.loads(meta.read_text())
    m["config"] = drop(m["config"], "door.camera.caster")
    m["fingerprint"] = "of the older config"
    meta.write_text(json.dumps(m))
    workdir.Work(str(tmp_path), cfg, ["a"], progress=False)               # accepted
    with pytest.raises(ValueError, match="another config"):
        workdir.Work(str(tmp_path), dataclasses.replace(cfg, seeds=(5,)), ["a"], progress=False)
