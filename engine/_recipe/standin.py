"""Checking the rules that combine a step's parameters ("give exactly one of to, by or along")
when some of them are references to step outputs, known only at run time.

Pydantic runs a model's validators only once every field is valid, and a ``${...}`` string is
not a valid vector. So each reference is replaced by a stand-in: a value of the type the
reference gives that passes the field's own schema (a number within its bounds, a list of an
allowed length, one of the allowed words). A reference whose type is known counts as present.

A rule that looks at values, not only at which fields are given, could fail on a stand-in and
pass on the real value. So the model is validated with :data:`SETS` different stand-in sets
(ascending and descending numbers, low and high ends of a range, lists and mappings of different
sizes, ``true`` and ``false``, ``null`` where a reference of unknown type may give it), and only
an error that all of them give, at a model holding a reference (not inside a stand-in), with the
same message, is reported. A stand-in that fails its own field's validation (a pattern it does
not match, say) keeps the model's validators from running: the check is then silently lost for
that step, never a false error.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

from pydantic import BaseModel, ValidationError
from pydantic_core import ErrorDetails

from microalign.engine._recipe import expr
from microalign.engine._recipe.located import data_path, validate_strict
from microalign.engine._recipe.source import Path_
from microalign.engine._recipe.types import SchemaNode, fits

__all__ = ["SETS", "combination_errors", "stand_in"]

SETS = 3
"""How many stand-in sets a model is validated with; an error must come from every one."""

_WORDS = ("standin", "x", "stand_in_2", "a", "A1", "name")
"""Candidate strings, the first that fits a field's pattern and lengths is used."""


class NoStandIn(Exception):
    """No value of the reference's type fits the field (its type error is reported elsewhere)."""


def stand_in(node: SchemaNode | None, kind: expr.Type, k: int, i: int = 0) -> Any:
    """A value of type ``kind`` (the reference's) that ``node`` (the field's schema) admits.

    ``k`` picks the stand-in set (``0 <= k < SETS``), ``i`` the position in an enclosing list,
    so that set 0 gives ascending numbers and set 1 descending ones."""
    if node is None:
        node = SchemaNode({})
    if isinstance(kind, expr.Vector):  # the field's schema says the length a stand-in needs
        kind = "array"
    alts = node.alternatives()
    if kind == "any":
        if k == SETS - 1 and any("null" in a.kinds() for a in alts):
            return None  # the reference may give null: absent, for this set
        choices = [a for a in alts if a.kinds() != {"null"}]
    else:
        choices = [a for a in alts if fits(kind, a.kinds()) or (kind == "null" and "null" in a.kinds())]
    if not choices:
        raise NoStandIn
    alt = choices[k % len(choices)]
    types = alt.kinds()
    want = kind if kind in types else "number" if kind == "integer" and "number" in types else None
    if want is None:  # an "any" reference, or a field that does not say
        want = sorted(t for t in types if t != "null")[0] if types - {"null", "any"} else "integer"
    return _of_type(alt, want, k, i)


def _of_type(node: SchemaNode, want: str, k: int, i: int) -> Any:
    s = node.schema
    if "const" in s:
        return s["const"]
    if "enum" in s:
        return s["enum"][k % len(s["enum"])]
    if want == "null":
        return None
    if want == "boolean":
        return k % 2 == 0
    if want in ("number", "integer"):
        return _number(s, want == "integer", k, i)
    if want == "string":
        return _string(s, k)
    if want == "array":
        return _array(node, k)
    if want == "object":
        return _object(node, k)
    raise NoStandIn


def _number(s: dict[str, Any], integer: bool, k: int, i: int) -> float | int:
    lo = s.get("minimum", s.get("exclusiveMinimum"))
    hi = s.get("maximum", s.get("exclusiveMaximum"))
    step = (i, -i, 0)[k % 3]
    if lo is not None and hi is not None:
        frac = min(max((0.2, 0.8, 0.5)[k % 3] + 0.05 * step, 0.05), 0.95)
        value: float = lo + (hi - lo) * frac
    elif lo is not None:
        value = lo + max((1, 7, 3)[k % 3] + step, 1)
    elif hi is not None:
        value = hi - max((1, 7, 3)[k % 3] - step, 1)
    else:
        value = (1, 7, -3)[k % 3] + step
    if integer:
        return round(value)
    return float(value)


def _string(s: dict[str, Any], k: int) -> str:
    pattern = s.get("pattern")
    low, high = s.get("minLength", 0), s.get("maxLength")
    # the words of a pattern such as ^(debug|info|warning|error)$ are often what it admits
    words = (*re.findall(r"[A-Za-z0-9_]+", pattern or ""), *_WORDS)
    for word in words[k % len(words) :] + words[: k % len(words)]:
        text = word + "x" * max(low - len(word), 0)
        if (high is None or len(text) <= high) and (pattern is None or re.search(pattern, text)):
            return text
    raise NoStandIn


def _sizes(s: dict[str, Any], low_key: str, high_key: str, k: int) -> int:
    low = s.get(low_key, 0)
    high = s.get(high_key, low + 5)
    return int(min(max((1, 3, 2)[k % 3], low), high))


def _array(node: SchemaNode, k: int) -> list[Any]:
    s = node.schema
    prefix = s.get("prefixItems")
    n = len(prefix) if prefix is not None else _sizes(s, "minItems", "maxItems", k)
    out = []
    for j in range(n):
        child = node.child(j)
        out.append(stand_in(child, "any" if child is None else _known(child), k, j))
    return out


def _object(node: SchemaNode, k: int) -> dict[str, Any]:
    s = node.schema
    out: dict[str, Any] = {}
    for key in s.get("required", []):
        child = node.child(key)
        out[key] = stand_in(child, "any" if child is None else _known(child), k)
    if isinstance(s.get("additionalProperties"), dict) and not s.get("properties"):
        for j in range(_sizes(s, "minProperties", "maxProperties", k)):
            child = node.child(f"k{j}")
            out[f"k{j}"] = stand_in(child, "any" if child is None else _known(child), k, j)
    return out


def _known(node: SchemaNode) -> expr.Type:
    """Inside a stand-in, a value is present: of the field's one non-null type when it has one."""
    kinds = node.kinds() - {"null"}
    return next(iter(kinds)) if len(kinds) == 1 else "any"


def combination_errors(
    model: type[BaseModel],
    tree: Any,
    base: Path_,
    known: Callable[[expr.Template, Path_], Any],
    unknown: dict[Path_, tuple[SchemaNode | None, expr.Type]],
) -> list[ErrorDetails]:
    """The errors that every stand-in set gives at a model holding one of the ``unknown``
    references (by path, with the field's schema and the reference's type); ``known`` gives every
    other template's value. Empty when a set validates, or no stand-in can be made."""
    inside = [p[len(base) :] for p in unknown]
    found: dict[tuple[Any, ...], ErrorDetails] | None = None
    for k in range(SETS):

        def fill(t: expr.Template, p: Path_, k: int = k) -> Any:
            if p in unknown:
                node, kind = unknown[p]
                return stand_in(node, kind, k)
            return known(t, p)

        try:
            data = expr.substitute(tree, base, fill)
            validate_strict(model, data)
            return []
        except NoStandIn:
            return []
        except ValidationError as exc:
            errors = {}
            for err in exc.errors(include_url=False):
                path, _ = data_path(data, tuple(err["loc"]))
                if any(len(path) < len(q) and q[: len(path)] == path for q in inside):
                    errors[(tuple(err["loc"]), err["type"], err["msg"])] = err
        found = errors if found is None else {key: err for key, err in found.items() if key in errors}
        if not found:
            return []
    return list((found or {}).values())
