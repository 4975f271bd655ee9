"""Static types of parameters and outputs, read from their models' JSON Schemas.

References are type-checked before a run: the type a reference gives (from the producing step's
Outputs model) must fit the type the consuming parameter expects (from its Params model). Both
come from the JSON Schema pydantic generates, walked here by key and index.
"""

from __future__ import annotations

from typing import Any

from microalign.engine._recipe.expr import Type

__all__ = ["SchemaNode", "fits", "type_of_value"]


class SchemaNode:
    """A position in a JSON Schema (with the ``$defs`` it needs)."""

    def __init__(self, schema: dict[str, Any], defs: dict[str, Any] | None = None) -> None:
        self.defs = defs if defs is not None else schema.get("$defs", {})
        self.schema = self._resolve(schema)

    def _resolve(self, s: dict[str, Any]) -> dict[str, Any]:
        for _ in range(32):
            if "$ref" in s:
                s = self.defs.get(s["$ref"].rsplit("/", 1)[-1], {})
            elif "allOf" in s and len(s["allOf"]) == 1:
                s = s["allOf"][0]
            else:
                break
        return s

    def _alternatives(self) -> list[SchemaNode]:
        alts = self.schema.get("anyOf") or self.schema.get("oneOf")
        return [SchemaNode(a, self.defs) for a in alts] if alts else [self]

    def kinds(self) -> set[Type]:
        """The JSON types this schema admits; ``{"any"}`` when it does not say."""
        out: set[Type] = set()
        for alt in self._alternatives():
            t = alt.schema.get("type")
            if t is None:
                if "const" in alt.schema:
                    out.add(type_of_value(alt.schema["const"]))
                elif "enum" in alt.schema:
                    out.update(type_of_value(v) for v in alt.schema["enum"])
                else:
                    out.add("any")
            elif isinstance(t, list):
                out.update(t)
            else:
                out.add(t)
        return out

    def child(self, key: str | int) -> SchemaNode | None:
        """The schema of ``value[key]``; ``None`` if no alternative has such a member."""
        for alt in self._alternatives():
            s = alt.schema
            if isinstance(key, str) and s.get("type") == "object":
                props = s.get("properties", {})
                if key in props:
                    return SchemaNode(props[key], self.defs)
                extra = s.get("additionalProperties")
                if isinstance(extra, dict):
                    return SchemaNode(extra, self.defs)
            if isinstance(key, int) and s.get("type") == "array":
                prefix = s.get("prefixItems")
                if prefix is not None:
                    if -len(prefix) <= key < len(prefix):
                        return SchemaNode(prefix[key], self.defs)
                    continue
                if isinstance(s.get("items"), dict):
                    return SchemaNode(s["items"], self.defs)
            if "any" in alt.kinds():
                return SchemaNode({}, self.defs)
        return None

    def describe(self) -> str:
        kinds = sorted(self.kinds())
        return " or ".join(kinds)


def type_of_value(value: Any) -> Type:
    """The expression type of a plain value."""
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, (list, tuple)):
        return "array"
    if isinstance(value, dict):
        return "object"
    if value is None:
        return "null"
    return "any"


def fits(actual: Type, expected: set[Type]) -> bool:
    """Whether a value of type ``actual`` can fill a field admitting ``expected``."""
    if actual == "any" or "any" in expected or actual in expected:
        return True
    return actual == "integer" and "number" in expected
