"""A saved config against the current one: a field added since it was saved counts as the value
that reproduces the behaviour from before it existed.

Configs are frozen dataclasses saved as JSON (``dataclasses.asdict``). A new field is usually
added with a default that reproduces the behaviour from before it existed (e.g. a camera's ray
caster defaulting to the one always used), so a config saved before the field existed is read
as having that default. Where a new field's default is a new behaviour, the field carries the
old one as ``metadata={"absent": value}``, and a config saved without the field reads as
``value``. ``complete(cfg, saved)`` fills, recursively along ``cfg``'s dataclass
structure, each field absent from ``saved`` with its default; ``matches(cfg, saved)`` compares
the result with ``cfg``'s own JSON. A field removed or renamed, or one without a default,
still makes the configs differ.
"""
from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from typing import Any


def to_json(x: Any) -> Any:
    """The JSON form a config (or a field's value) is saved in."""
    return json.loads(json.dumps(dataclasses.asdict(x) if dataclasses.is_dataclass(x) else x,
                                 default=str))


def complete(cfg: Any, saved: Any) -> Any:
    """``saved`` with the fields of ``cfg``'s dataclasses that it lacks set to their
    ``metadata['absent']`` value, or else their defaults."""
    if not dataclasses.is_dataclass(cfg) or not isinstance(saved, Mapping):
        return saved
    out = dict(saved)
    for f in dataclasses.fields(cfg):
        if f.name in out:
            out[f.name] = complete(getattr(cfg, f.name), out[f.name])
        elif "absent" in f.metadata:
            out[f.name] = to_json(f.metadata["absent"])
        elif f.default is not dataclasses.MISSING:
            out[f.name] = to_json(f.default)
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = to_json(f.default_factory())
    return out


def matches(cfg: Any, saved: Mapping) -> bool:
    """Whether ``saved`` (a config's JSON, possibly older) describes the same config as ``cfg``."""
    return complete(cfg, saved) == to_json(cfg)
