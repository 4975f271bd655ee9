"""Vector maths of the ``${...}`` language: the list type and the functions an expression may call.

A vector is a list of numbers (a recipe var such as ``[0.03, 0.01, 0.99]`` or a step's output
such as ``tube_vector``). Arithmetic on vectors is element-wise and lives in the evaluator; here
are the static :class:`Vector` type and the whitelist of functions, each with its static rule
(argument types to result type) and its value rule, in pure Python (validating a recipe must
not import numpy). A function reports a problem as :class:`FunctionError`, naming the argument
at fault so that the caller can point at it.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

__all__ = ["FUNCTIONS", "Function", "FunctionError", "Kind", "Type", "Vector", "unknown_function"]

Kind = Literal["number", "integer", "boolean", "string", "array", "object", "null", "any"]


@dataclass(frozen=True)
class Vector:
    """The type of a list of numbers: its elements' type and, when known, its length."""

    item: Literal["number", "integer"] = "number"
    length: int | None = None

    def __str__(self) -> str:
        if self.length is None:
            return f"array of {self.item}s"
        return f"array of {self.length} {self.item}{'' if self.length == 1 else 's'}"


Type = Kind | Vector
"""A static type: a JSON kind, or a list of numbers (``"array"`` is a list of anything else)."""


class FunctionError(Exception):
    """A problem in a call: ``arg`` is the index of the argument at fault, ``None`` the call."""

    def __init__(self, message: str, arg: int | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.arg = arg


@dataclass(frozen=True)
class Function:
    usage: str
    """How it is called and what it gives, for error messages and the guide."""
    arity: tuple[int, int | None]
    """The least and most arguments (``None``: any number)."""
    infer: Callable[[str, list[Type]], Type]
    run: Callable[[str, list[Any]], Any]


# ---------------------------------------------------------------- argument checks


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _is_vec(v: Any) -> bool:
    return isinstance(v, (list, tuple)) and all(_is_num(x) for x in v)


def _show(v: Any) -> str:
    text = repr(list(v) if isinstance(v, tuple) else v)
    return text if len(text) <= 60 else f"{text[:50]}..."


def _kind(v: Any) -> str:
    if isinstance(v, bool):
        return "boolean"
    if _is_num(v):
        return "number"
    if isinstance(v, (list, tuple)):
        return "array"
    return {str: "string", dict: "object", type(None): "null"}.get(type(v), type(v).__name__)


def _vec(fn: str, args: list[Any], i: int) -> list[float]:
    v = args[i]
    if not _is_vec(v):
        raise FunctionError(f"{fn}: argument {i + 1} must be a list of numbers, got {_kind(v)} {_show(v)}", i)
    return list(v)


def _num(fn: str, args: list[Any], i: int) -> float:
    v = args[i]
    if not _is_num(v):
        raise FunctionError(f"{fn}: argument {i + 1} must be a number, got {_kind(v)} {_show(v)}", i)
    return v  # type: ignore[no-any-return]


def _tvec(fn: str, types: list[Type], i: int) -> Vector:
    t = types[i]
    if isinstance(t, Vector):
        return t
    if t == "any":
        return Vector()
    raise FunctionError(f"{fn}: argument {i + 1} must be a list of numbers, not {t}", i)


def _tnum(fn: str, types: list[Type], i: int) -> Type:
    t = types[i]
    if t in ("number", "integer", "any"):
        return t
    raise FunctionError(f"{fn}: argument {i + 1} must be a number, not {t}", i)


def _same_length(fn: str, a: int | None, b: int | None, need: tuple[int, ...] = ()) -> None:
    for i, n in enumerate((a, b)):
        if need and n is not None and n not in need:
            want = " or ".join(str(k) for k in need)
            raise FunctionError(f"{fn}: argument {i + 1} must have {want} elements, not {n}", i)
    if a is not None and b is not None and a != b:
        raise FunctionError(f"{fn}: the lists' lengths differ ({a} and {b})")


# ---------------------------------------------------------------- vector functions


def _dot(fn: str, args: list[Any]) -> float:
    a, b = _vec(fn, args, 0), _vec(fn, args, 1)
    _same_length(fn, len(a), len(b))
    return math.fsum(x * y for x, y in zip(a, b, strict=True))


def _cross3(a: list[float], b: list[float]) -> list[float]:
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _cross(fn: str, args: list[Any]) -> list[float]:
    a, b = _vec(fn, args, 0), _vec(fn, args, 1)
    _same_length(fn, len(a), len(b), (3,))
    return _cross3(a, b)


def _norm(fn: str, args: list[Any]) -> float:
    return math.hypot(*_vec(fn, args, 0))  # scaled inside: no overflow for 1e200, no underflow


def _normalize(fn: str, args: list[Any]) -> list[float]:
    v = _vec(fn, args, 0)
    n = math.hypot(*v)
    if n == 0:
        raise FunctionError(f"{fn}: the zero vector {_show(v)} has no direction", 0)
    return [x / n for x in v]


def _unit_scaled(fn: str, args: list[Any], i: int) -> list[float]:
    """``args[i]`` divided by its largest element's magnitude: the angle does not change, and
    neither 1e-200 nor 1e200 components underflow or overflow in the products."""
    v = _vec(fn, args, i)
    top = max((abs(x) for x in v), default=0.0)
    if top == 0:
        raise FunctionError(f"{fn}: argument {i + 1} is the zero vector: it has no direction", i)
    if not math.isfinite(top):
        raise FunctionError(f"{fn}: argument {i + 1} is not finite: {_show(v)}", i)
    return [x / top for x in v]


def _angle_deg(fn: str, args: list[Any]) -> float:
    a, b = _vec(fn, args, 0), _vec(fn, args, 1)
    _same_length(fn, len(a), len(b), (2, 3))
    a, b = _unit_scaled(fn, args, 0), _unit_scaled(fn, args, 1)
    if len(a) == 2:
        a, b = [*a, 0.0], [*b, 0.0]
    # atan2(|a x b|, a . b) keeps its precision near 0 and 180 degrees, where acos loses half the digits
    return math.degrees(
        math.atan2(math.hypot(*_cross3(a, b)), math.fsum(x * y for x, y in zip(a, b, strict=True)))
    )


def _len(fn: str, args: list[Any]) -> int:
    v = args[0]
    if not isinstance(v, (list, tuple, str)):
        raise FunctionError(f"{fn}: argument 1 must be a list or a string, got {_kind(v)} {_show(v)}", 0)
    return len(v)


def _extreme(fn: str, args: list[Any]) -> float:
    pick = min if fn == "min" else max
    if len(args) == 1:
        v = _vec(fn, args, 0)
        if not v:
            raise FunctionError(f"{fn}: the list is empty", 0)
        return pick(v)
    return pick(_num(fn, args, i) for i in range(len(args)))


def _elementwise(f: Callable[[str, float], float]) -> Callable[[str, list[Any]], Any]:
    def run(fn: str, args: list[Any]) -> Any:
        v = args[0]
        if _is_num(v):
            return f(fn, v)
        if _is_vec(v):
            return [f(fn, x) for x in v]
        raise FunctionError(
            f"{fn}: argument 1 must be a number or a list of numbers, got {_kind(v)} {_show(v)}", 0
        )

    return run


def _sqrt(fn: str, x: float) -> float:
    if x < 0:
        raise FunctionError(f"{fn}: the square root of a negative number ({x!r})", 0)
    return math.sqrt(x)


# ---------------------------------------------------------------- static rules


def _t_dot(fn: str, ts: list[Type]) -> Type:
    _same_length(fn, _tvec(fn, ts, 0).length, _tvec(fn, ts, 1).length)
    return "number"


def _t_cross(fn: str, ts: list[Type]) -> Type:
    _same_length(fn, _tvec(fn, ts, 0).length, _tvec(fn, ts, 1).length, (3,))
    return Vector("number", 3)


def _t_angle(fn: str, ts: list[Type]) -> Type:
    _same_length(fn, _tvec(fn, ts, 0).length, _tvec(fn, ts, 1).length, (2, 3))
    return "number"


def _t_norm(fn: str, ts: list[Type]) -> Type:
    _tvec(fn, ts, 0)
    return "number"


def _t_normalize(fn: str, ts: list[Type]) -> Type:
    return Vector("number", _tvec(fn, ts, 0).length)


def _t_len(fn: str, ts: list[Type]) -> Type:
    if not (isinstance(ts[0], Vector) or ts[0] in ("array", "string", "any")):
        raise FunctionError(f"{fn}: argument 1 must be a list or a string, not {ts[0]}", 0)
    return "integer"


def _t_extreme(fn: str, ts: list[Type]) -> Type:
    if len(ts) == 1:
        if ts[0] in ("number", "integer"):
            raise FunctionError(f"{fn}: give a list of numbers, or two numbers or more", 0)
        return "any" if ts[0] == "any" else _tvec(fn, ts, 0).item
    kinds = {_tnum(fn, ts, i) for i in range(len(ts))}
    return "any" if "any" in kinds else "integer" if kinds == {"integer"} else "number"


def _t_elementwise(keeps_integer: bool) -> Callable[[str, list[Type]], Type]:
    def infer(fn: str, ts: list[Type]) -> Type:
        t = ts[0]
        if isinstance(t, Vector):
            return Vector(t.item if keeps_integer else "number", t.length)
        if t in ("number", "integer", "any"):
            return t if keeps_integer or t == "any" else "number"
        raise FunctionError(f"{fn}: argument 1 must be a number or a list of numbers, not {t}", 0)

    return infer


FUNCTIONS: dict[str, Function] = {
    "abs": Function(
        "abs(x): the magnitude of a number, or of each element of a list",
        (1, 1),
        _t_elementwise(True),
        _elementwise(lambda _f, x: abs(x)),
    ),
    "angle_deg": Function(
        "angle_deg(a, b): the angle between two 2- or 3-vectors, in degrees", (2, 2), _t_angle, _angle_deg
    ),
    "cross": Function("cross(a, b): the cross product of two 3-vectors", (2, 2), _t_cross, _cross),
    "deg": Function(
        "deg(x): radians to degrees (a number or each element of a list)",
        (1, 1),
        _t_elementwise(False),
        _elementwise(lambda _f, x: math.degrees(x)),
    ),
    "dot": Function(
        "dot(a, b): the dot product of two lists of numbers of equal length", (2, 2), _t_dot, _dot
    ),
    "len": Function(
        "len(x): the number of elements of a list, or of characters of a string", (1, 1), _t_len, _len
    ),
    "max": Function(
        "max(v) or max(a, b, ...): the largest element of a list, or of the numbers",
        (1, None),
        _t_extreme,
        _extreme,
    ),
    "min": Function(
        "min(v) or min(a, b, ...): the smallest element of a list, or of the numbers",
        (1, None),
        _t_extreme,
        _extreme,
    ),
    "norm": Function("norm(v): the Euclidean length of a vector", (1, 1), _t_norm, _norm),
    "normalize": Function(
        "normalize(v): the unit vector along v (not the zero vector)", (1, 1), _t_normalize, _normalize
    ),
    "rad": Function(
        "rad(x): degrees to radians (a number or each element of a list)",
        (1, 1),
        _t_elementwise(False),
        _elementwise(lambda _f, x: math.radians(x)),
    ),
    "sqrt": Function(
        "sqrt(x): the square root (not of a negative number; each element of a list)",
        (1, 1),
        _t_elementwise(False),
        _elementwise(_sqrt),
    ),
}


def unknown_function(name: str) -> str:
    """The message for a call of a function that is not in :data:`FUNCTIONS`."""
    close = difflib.get_close_matches(name, list(FUNCTIONS), n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return f"unknown function {name!r}{hint}; the functions are {', '.join(FUNCTIONS)}"
