"""The committed result sets were run with the configs their commands build today.

A default changed without rerunning the study leaves results/ describing another config; these
tests name the stale set. Round 1 of the premise grid (results/premise/round1) is a record of
an older design, read back as such, and is not checked.
"""
import dataclasses
import json
import os

import pytest

from experiments import premise as premise_cmd
from experiments import reproduce
from fsrnn_jax import config_compat, premise

ROOT = os.path.join(os.path.dirname(__file__), "..")
STUDIES = {"results/results.json": reproduce.FULL,
           "results/quick/results.json": reproduce.QUICK,
           "results/junction/results.json": reproduce.JUNCTION_FULL}
GRID = premise.conditions(premise_cmd.FULL)


def saved_config(path):
    with open(os.path.join(ROOT, path)) as f:
        return json.load(f)["config"]


@pytest.mark.parametrize("path", list(STUDIES))
def test_each_study_holds_its_preset(path):
    assert config_compat.matches(STUDIES[path], saved_config(path))


def test_every_premise_condition_holds_its_config():
    for c in GRID:
        path = f"results/premise/{c.name}/results.json"
        assert os.path.exists(os.path.join(ROOT, path)), f"{path} missing"
        assert config_compat.matches(premise.apply(premise_cmd.FULL, c), saved_config(path)), path


def test_a_changed_preset_is_caught():
    saved = saved_config("results/results.json")
    assert not config_compat.matches(dataclasses.replace(reproduce.FULL, seeds=(0, 1)), saved)
    model = dataclasses.replace(reproduce.FULL.model, var_floor=1e-6)
    assert not config_compat.matches(dataclasses.replace(reproduce.FULL, model=model), saved)
    # and a premise condition against another condition's results
    assert not config_compat.matches(premise.apply(premise_cmd.FULL, GRID[1]),
                                     saved_config(f"results/premise/{GRID[0].name}/results.json"))
