"""`microalign schema` is a valid JSON Schema that editors can trust: it accepts the recipes
the checker accepts (``${...}`` anywhere a parameter goes) and refuses wrong parameters."""

from __future__ import annotations

import copy
import json

import jsonschema
import pytest
import yaml
from support import ROOT, run_cli

RECIPES = sorted((ROOT / "recipes").glob("*.yaml"))


@pytest.fixture(scope="module")
def validator() -> jsonschema.Draft202012Validator:
    schema = json.loads(run_cli("schema").stdout)
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


@pytest.mark.parametrize("recipe", RECIPES, ids=lambda p: p.stem)
def test_shipped_recipes_satisfy_the_schema(validator, recipe) -> None:
    assert not list(validator.iter_errors(yaml.safe_load(recipe.read_text())))


def test_wrong_parameters_are_refused(validator) -> None:
    good = yaml.safe_load((ROOT / "recipes" / "bench_tour.yaml").read_text())
    cases = {
        "number for a device name": ("steps", 0, "with", "camera", 3),
        "unknown step parameter": ("steps", 0, "with", "bogus", 1),
        "unknown step type": ("steps", 0, "use", "grabb"),
        "unknown device parameter": ("devices", "cam_l", "with", "lens", 1),
        "unknown top-level key": ("stepz", []),
    }
    for why, (*path, value) in cases.items():
        bad = copy.deepcopy(good)
        target = bad
        for part in path[:-1]:
            target = target[part]
        target[path[-1]] = value
        assert list(validator.iter_errors(bad)), why
