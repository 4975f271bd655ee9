"""Static types of parameters and outputs, read from their models' JSON Schemas.

References are type-checked before a run: the type a reference gives (from the producing step's
Outputs model) must fit the type the consuming parameter expects (from its Params model). Both
come from the JSON Schema pydantic generates, walked here by key and index. An array of numbers
(a position, a direction) is a :class:`Vector`, with its length when the schema fixes it, so
that ``${normalize(v)}`` fits a 3-vector field and not a number.
"""

from __future__ import annotations

from typing import Any

from microalign.engine._recipe.vector import Kind, Type, Vector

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

    def alternatives(self) -> list[SchemaNode]:
        """The schemas of an ``anyOf``/``oneOf`` (``[self]`` for any other)."""
        return self._alternatives()

    def kinds(self) -> set[Kind]:
        """The JSON types this schema admits; ``{"any"}`` when it does not say."""
        out: set[Kind] = set()
        for alt in self._alternatives():
            t = alt.schema.get("type")
            if t is None:
                if "const" in alt.schema:
                    out.add(_kind(type_of_value(alt.schema["const"])))
                elif "enum" in alt.schema:
                    out.update(_kind(type_of_value(v)) for v in alt.schema["enum"])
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

    def type(self) -> Type:
        """The one type a value of this schema has: a :class:`Vector` for an array of numbers,
        ``"any"`` when the schema admits several kinds."""
        kinds = self.kinds()
        if len(kinds) != 1:
            return "any"
        vectors = [alt.vector() for alt in self._alternatives()]
        if len(vectors) == 1 and vectors[0] is not None:
            return vectors[0]
        return next(iter(kinds))

    def vector(self) -> Vector | None:
        """This schema as a list of numbers, if it is exactly one (no alternatives)."""
        s = self.schema
        items = self._item_kinds()
        if s.get("type") != "array" or items is None or not items <= {"number", "integer"}:
            return None
        return Vector("integer" if items == {"integer"} else "number", self._length())

    def _item_kinds(self) -> set[Kind] | None:
        """The kinds of an array's elements; ``None`` if the schema does not say."""
        s = self.schema
        parts = list(s.get("prefixItems") or [])
        if isinstance(s.get("items"), dict):
            parts.append(s["items"])
        if not parts:
            return None
        return {k for p in parts for k in SchemaNode(p, self.defs).kinds()}

    def _length(self) -> int | None:
        least, most = self.schema.get("minItems"), self.schema.get("maxItems")
        return least if isinstance(least, int) and least == most else None

    def admits(self, actual: Type) -> bool:
        """Whether a value of type ``actual`` can fill this field (a vector's length and element
        type are compared when both sides say)."""
        if not isinstance(actual, Vector):
            return fits(actual, self.kinds())
        for alt in self._alternatives():
            if "any" in alt.kinds():
                return True
            if alt.schema.get("type") != "array":
                continue
            items, length = alt._item_kinds(), alt._length()
            if items is not None and not fits(actual.item, items):
                continue
            if length is not None and actual.length is not None and length != actual.length:
                continue
            return True
        return False

    def describe(self) -> str:
        names: set[str] = set()
        for alt in self._alternatives():
            vector = alt.vector()
            names.update([str(vector)] if vector is not None else alt.kinds())
        return " or ".join(sorted(names))


def type_of_value(value: Any) -> Type:
    """The expression type of a plain value (a list of numbers is a :class:`Vector`)."""
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, (list, tuple)):
        if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            integers = all(isinstance(v, int) for v in value)
            return Vector("integer" if integers else "number", len(value))
        return "array"
    if isinstance(value, dict):
        return "object"
    if value is None:
        return "null"
    return "any"


def _kind(t: Type) -> Kind:
    return "array" if isinstance(t, Vector) else t


def fits(actual: Type, expected: set[Kind]) -> bool:
    """Whether a value of type ``actual`` can fill a field admitting the kinds ``expected``."""
    actual = _kind(actual)
    if actual == "any" or "any" in expected or actual in expected:
        return True
    return actual == "integer" and "number" in expected
