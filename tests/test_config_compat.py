"""Configs saved before a field existed read as having that field's default."""
import dataclasses

from experiments import premise as cli
from fsrnn_jax import config_compat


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


def test_changed_removed_and_unknown_fields_differ():
    cfg = cli.FULL
    saved = cfg.to_json()
    assert not config_compat.matches(cfg, {**saved, "seeds": [9]})
    assert not config_compat.matches(cfg, {**saved, "gone": 1})        # a field since removed
    assert not config_compat.matches(cfg, drop(saved, "door"))         # no default: missing
