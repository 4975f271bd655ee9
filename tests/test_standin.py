"""Stand-ins for step outputs: the rules that combine a step's parameters are checked before a
run, with a value of each reference's type in its place, and never fail on a stand-in's value.

End to end, the broken-recipe corpus (files 100-109) shows the errors found; here are the stand-ins
themselves and the guard against false errors from rules that look at values."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Annotated, Any

import pytest
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator

from microalign.engine._recipe import expr
from microalign.engine._recipe.check import _json_schema
from microalign.engine._recipe.standin import SETS, combination_errors, stand_in
from microalign.engine._recipe.types import SchemaNode

Vec3 = tuple[float, float, float]


def _fields(registry) -> list[tuple[str, str, Any, SchemaNode]]:
    out = []
    for name, kind in sorted(registry.steps.items()):
        schema = SchemaNode(_json_schema(kind.params, "validation"))
        for field, info in kind.params.model_fields.items():
            node = schema.child(info.alias or field)
            assert node is not None, (name, field)
            annotation = Annotated[info.annotation, *info.metadata] if info.metadata else info.annotation
            out.append((name, field, annotation, node))
    return out


UNCOVERED = {("error_budget", "cameras")}
"""Fields no stand-in fits: a mapping of BudgetView, a model with a rule of its own (an image
vector, or both points), which an empty stand-in view breaks. A step whose whole ``cameras`` is
one reference has its combination rules checked at run time only, as before."""


def test_every_stand_in_passes_its_fields_validation(registry) -> None:
    """Each field of every registered step, in each set and for each type it admits, gets a
    stand-in its own validation accepts (else that step's combination rules go unchecked)."""
    checked, failed = 0, set()
    for name, field, annotation, node in _fields(registry):
        adapter = TypeAdapter(annotation)
        for kind in sorted(node.kinds() - {"null"}):
            for k in range(SETS):
                value = stand_in(node, kind, k)
                try:
                    adapter.validate_json(json.dumps(value), strict=True)
                except ValidationError:
                    failed.add((name, field))
                checked += 1
    assert checked > 100
    assert failed == UNCOVERED


class _Rules(BaseModel):
    model_config = ConfigDict(extra="forbid")
    to: Vec3 | None = None
    by: Vec3 | None = None
    span: tuple[float, float] | None = Field(None, description="(low, high).")
    cameras: dict[str, float] = Field(default_factory=dict)
    level: float = Field(0.5, ge=0, le=1)

    @model_validator(mode="after")
    def _check(self) -> _Rules:
        if self.to is not None and self.by is not None:
            raise ValueError("give to or by")  # presence: found whatever the values
        if self.span is not None and self.span[0] >= self.span[1]:
            raise ValueError("span must rise")  # values: never decided by a stand-in
        if self.cameras and len(self.cameras) != 2:
            raise ValueError("two cameras")
        if self.level > 0.7:
            raise ValueError("level too high")
        return self


@dataclass(frozen=True)
class Case:
    id: str
    data: dict[str, Any]
    kinds: dict[str, expr.Type]
    """The fields that are references to step outputs, with the type each gives."""
    expected: tuple[str, ...]


CASES = [
    Case("to-and-by", {"to": [0, 0, 0], "by": "R"}, {"by": "array"}, ("Value error, give to or by",)),
    Case("by-may-be-null", {"to": [0, 0, 0], "by": "R"}, {"by": "any"}, ()),
    Case("to-alone", {"to": "R"}, {"to": "array"}, ()),
    Case("span-order", {"span": "R"}, {"span": "array"}, ()),
    Case("camera-count", {"cameras": "R"}, {"cameras": "object"}, ()),
    Case("level-threshold", {"level": "R"}, {"level": "number"}, ()),
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_only_presence_rules_are_reported(case: Case) -> None:
    base = ("steps", 0, "with")
    template = expr.parse_template("${a.b}")
    assert template is not None
    tree = {k: template if k in case.kinds else v for k, v in case.data.items()}
    schema = SchemaNode(_Rules.model_json_schema())
    unknown = {(*base, k): (schema.child(k), kind) for k, kind in case.kinds.items()}
    errors = combination_errors(_Rules, tree, base, lambda _t, _p: None, unknown)
    assert tuple(e["msg"] for e in errors) == case.expected
