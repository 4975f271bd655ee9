"""The ${...} expression language: parsing, evaluation, static types, and what it refuses."""

from __future__ import annotations

import ast
import math
import operator
import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from microalign.engine._recipe.expr import ExprError, Vector, evaluate, infer, parse, parse_template

FUNCS = "abs, angle_deg, cross, deg, dot, len, max, min, norm, normalize, rad, sqrt"
ENV = {("vars", "a"): 3, ("vars", "b"): 2.5, ("fit", "ok"): True, ("fit", "v", 2): 0.9, ("s", "name"): "L"}


def ev(src: str):
    return evaluate(parse(src), lambda r: ENV[r.path])


@pytest.mark.parametrize(
    ("src", "value"),
    [
        ("1 + 2 * 3", 7),
        ("(1 + 2) * 3", 9),
        ("-vars.a + 1", -2),
        ("vars.a / 2", 1.5),
        ("7 % 4", 3.0),
        ("vars.b * 2 >= 5", True),
        ("vars.a < 3 or fit.ok", True),
        ("not fit.ok and vars.a == 3", False),
        ("fit.v[2] - 0.4", 0.5),
        ("s.name + 'R'", "LR"),
        ('s.name == "L"', True),
        ("1e-3 * 1000", 1.0),
        ("true and not false", True),
        ("null == null", True),
        ("2 - -2", 4),
    ],
)
def test_evaluation(src: str, value: object) -> None:
    assert ev(src) == pytest.approx(value)


@pytest.mark.parametrize(
    ("src", "message", "offset"),
    [
        ("", "empty expression", 0),
        ("vars.a +", "expected a value, found 'end of expression'", 8),
        ("vars.a(1)", f"'vars.a' is a reference, not a function; the functions are {FUNCS}", 6),
        ("open('x')", f"unknown function 'open'; the functions are {FUNCS}", 0),
        ("nrom([1, 0])", f"unknown function 'nrom' (did you mean 'norm'?); the functions are {FUNCS}", 0),
        (
            "dot([1, 0])",
            "dot takes 2 arguments, not 1: dot(a, b): the dot product of two lists of numbers of equal length",
            0,
        ),
        (
            "1 + sqrt()",
            "sqrt takes 1 argument, not 0: sqrt(x): the square root (not of a negative number; each element of a list)",
            4,
        ),
        (
            "min()",
            "min takes 1 or more arguments, not 0: min(v) or min(a, b, ...): the smallest element of a list, or of the numbers",
            0,
        ),
        ("[1, 2", "expected ',', found 'end of expression'", 5),
        ("norm(1 2)", "expected ',', found '2'", 7),
        ("seed + 1", "'seed' is not a reference: write vars.NAME or STEP_ID.OUTPUT", 0),
        ("vars.", "expected a name after '.', found 'end'", 5),
        ("a.b[x]", "an index must be an integer literal", 4),
        ("1 < 2 < 3", "chained comparisons are not supported; use 'and'", 6),
        (
            "vars.a @ 2",
            "unexpected character '@' (attribute access is not part of the language)",
            7,
        ),
        ("(1 + 2", "expected ')', found 'end of expression'", 6),
        ("vars.a 3", "unexpected '3' after the expression", 7),
    ],
)
def test_syntax_errors_name_the_offset(src: str, message: str, offset: int) -> None:
    with pytest.raises(ExprError) as info:
        parse(src)
    assert (info.value.message, info.value.offset) == (message, offset)


def test_dunder_names_are_only_reference_parts() -> None:
    # no attribute access on Python objects: a path is looked up by the caller, never getattr
    node = parse("vars.__class__")
    assert evaluate(node, lambda r: {"vars": {"__class__": 5}}[r.path[0]][r.path[1]]) == 5


@pytest.mark.parametrize(
    ("src", "message"),
    [
        ("s.name + 1", "cannot compute string 'L' + number 1"),
        ("vars.a / 0", "division by zero (3 / 0)"),
        ("not vars.a", "'not' needs a boolean, got number 3"),
        ("vars.a and fit.ok", "'and' needs booleans, got number 3"),
        ("s.name < 3", "cannot compare string 'L' < number 3"),
    ],
)
def test_runtime_type_errors(src: str, message: str) -> None:
    with pytest.raises(ExprError, match="^" + re.escape(message) + "$"):
        ev(src)


TYPES = {("vars", "a"): "integer", ("vars", "b"): "number", ("fit", "ok"): "boolean", ("s", "name"): "string"}


@pytest.mark.parametrize(
    ("src", "kind"),
    [
        ("vars.a + 1", "integer"),
        ("vars.a / 2", "number"),
        ("vars.a * vars.b", "number"),
        ("vars.a > 1 and fit.ok", "boolean"),
        ("s.name + 'x'", "string"),
        ("-vars.b", "number"),
    ],
)
def test_static_types(src: str, kind: str) -> None:
    assert infer(parse(src), lambda r: TYPES[r.path]) == kind


@pytest.mark.parametrize("src", ["s.name * 2", "fit.ok + 1", "not vars.a", "vars.a or fit.ok", "s.name < 1"])
def test_static_type_errors(src: str) -> None:
    with pytest.raises(ExprError):
        infer(parse(src), lambda r: TYPES[r.path])


def test_templates() -> None:
    t = parse_template("${vars.a}")
    assert t is not None and t.whole is not None
    t = parse_template("angle ${vars.b} deg, literal $${x}")
    assert t is not None and t.whole is None
    assert t.parts[0] == "angle " and t.parts[-1] == " deg, literal ${x}"
    assert parse_template("no references") is None
    with pytest.raises(ExprError) as info:
        parse_template("x ${vars.a + }")
    assert info.value.offset == 13  # the offset is within the whole string
    with pytest.raises(ExprError, match="without a closing"):
        parse_template("${vars.a")


_OPS = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul}


def _oracle(node: ast.AST) -> int:
    if isinstance(node, ast.Expression):
        return _oracle(node.body)
    if isinstance(node, ast.Constant):
        return node.value
    if isinstance(node, ast.UnaryOp):
        return -_oracle(node.operand)
    assert isinstance(node, ast.BinOp)
    return _OPS[type(node.op)](_oracle(node.left), _oracle(node.right))


@st.composite
def arith(draw, depth: int = 0) -> str:
    if depth > 3 or draw(st.booleans()):
        return str(draw(st.integers(0, 99)))
    op = draw(st.sampled_from(["+", "-", "*"]))
    left, right = draw(arith(depth + 1)), draw(arith(depth + 1))
    return draw(st.sampled_from([f"{left} {op} {right}", f"({left} {op} {right})", f"-{left}"]))


@settings(max_examples=200, deadline=None)
@given(arith())
def test_arithmetic_matches_python_precedence(src: str) -> None:
    assert evaluate(parse(src), lambda r: None) == _oracle(ast.parse(src, mode="eval"))


# ---------------------------------------------------------------- vector maths

VENV = {
    ("vars", "h"): [0, 0, 100],
    ("vars", "t"): [0.0303, 0.0115, 0.9995],
    ("vars", "x"): [1.0, 0.0, 0.0],
    ("vars", "y"): [0.0, 1.0, 0.0],
    ("vars", "uv"): [3, 4],
    ("vars", "s"): -50,
    ("vars", "name"): "L",
}


def vev(src: str):
    return evaluate(parse(src), lambda r: VENV[r.path])


@pytest.mark.parametrize(
    ("src", "value"),
    [
        ("vars.uv + [1, 2]", [4, 6]),
        ("vars.uv - 1", [2, 3]),
        ("10 - vars.uv", [7, 6]),
        ("vars.uv * 2", [6, 8]),
        ("2 * vars.uv", [6, 8]),
        ("vars.uv / 2", [1.5, 2.0]),
        ("12 / vars.uv", [4.0, 3.0]),
        ("vars.uv * vars.uv", [9, 16]),
        ("-vars.uv", [-3, -4]),
        ("+vars.uv", [3, 4]),
        ("[1, 0, 0] + [0, 2, 0] * 3", [1, 6, 0]),
        ("[vars.s, 2 * vars.s]", [-50, -100]),
        ("[]", []),
        ("dot(vars.uv, [1, 1])", 7),
        ("dot(vars.x, vars.y)", 0.0),
        ("cross(vars.x, vars.y)", [0.0, 0.0, 1.0]),
        ("cross(vars.y, vars.x)", [0.0, 0.0, -1.0]),
        ("cross([1, 2, 3], [4, 5, 6])", [-3, 6, -3]),
        ("norm(vars.uv)", 5.0),
        ("normalize(vars.uv)", [0.6, 0.8]),
        ("norm(normalize(vars.t))", 1.0),
        ("angle_deg(vars.x, vars.y)", 90.0),
        ("angle_deg(vars.x, [1, 1, 0])", 45.0),
        ("angle_deg(vars.x, -vars.x)", 180.0),
        ("angle_deg([1, 0], [-1, 1])", 135.0),
        ("angle_deg([2, 0, 0], [1, sqrt(3), 0])", 60.0),
        ("len(vars.h)", 3),
        ("len(vars.name)", 1),
        ("min(vars.h)", 0),
        ("max(vars.h)", 100),
        ("min(3, vars.s, 2.5)", -50),
        ("max(3, 2.5)", 3),
        ("abs(vars.s)", 50),
        ("abs(-vars.uv)", [3, 4]),
        ("sqrt(16)", 4.0),
        ("sqrt(vars.uv * vars.uv)", [3.0, 4.0]),
        ("deg(rad(30))", 30.0),
        ("rad(180)", 3.141592653589793),
        ("vars.h + vars.s * normalize(vars.t)", [-1.51496168, -0.57498546, 50.02626407]),
    ],
)
def test_vector_values(src: str, value: object) -> None:
    assert vev(src) == pytest.approx(value, rel=1e-8, abs=1e-12)


def test_integer_vectors_stay_integers() -> None:
    got = vev("vars.uv * 2 + [1, 1]")
    assert got == [7, 9] and all(isinstance(x, int) for x in got)


@pytest.mark.parametrize(
    ("a", "b", "deg"),
    [
        ([1.0, 0.0, 0.0], [1.0, 1e-9, 0.0], 1e-9 * 180 / 3.141592653589793),  # acos would say 0
        ([1.0, 0.0, 0.0], [-1.0, 1e-9, 0.0], 180 - 1e-9 * 180 / 3.141592653589793),
        ([1e-200, 0.0, 0.0], [0.0, 1e-200, 0.0], 90.0),  # products underflow unless scaled
        ([1e200, 0.0, 0.0], [1e200, 1e200, 0.0], 45.0),  # ... or overflow
    ],
)
def test_angle_is_accurate_near_0_and_180_degrees_and_at_any_scale(a: list, b: list, deg: float) -> None:
    got = evaluate(parse("angle_deg(vars.a, vars.b)"), lambda r: {"a": a, "b": b}[str(r.path[1])])
    assert got == pytest.approx(deg, rel=1e-9)


@pytest.mark.parametrize(
    ("src", "message", "offset"),
    [
        ("vars.h + vars.uv", "cannot compute array of 3 numbers + array of 2 numbers: the lengths differ", 7),
        (
            "vars.uv * [1, 2, 3]",
            "cannot compute array of 2 numbers * array of 3 numbers: the lengths differ",
            8,
        ),
        ("vars.uv % 2", "cannot compute array [3, 4] % number 2", 8),
        ("vars.uv + vars.name", "cannot compute array [3, 4] + string 'L'", 8),
        ("vars.uv / 0", "division by zero (3 / 0)", 8),
        ("normalize([0, 0])", "normalize: the zero vector [0, 0] has no direction", 10),
        ("angle_deg(vars.x, [0, 0, 0])", "angle_deg: argument 2 is the zero vector: it has no direction", 18),
        ("angle_deg(vars.x, vars.uv)", "angle_deg: the lists' lengths differ (3 and 2)", 0),
        ("cross(vars.uv, vars.uv)", "cross: argument 1 must have 3 elements, not 2", 6),
        ("dot(vars.h, vars.uv)", "dot: the lists' lengths differ (3 and 2)", 0),
        ("dot(vars.h, vars.s)", "dot: argument 2 must be a list of numbers, got number -50", 12),
        ("norm(vars.name)", "norm: argument 1 must be a list of numbers, got string 'L'", 5),
        ("1 + sqrt(vars.s + 1)", "sqrt: the square root of a negative number (-49)", 9),
        ("min([])", "min: the list is empty", 4),
        ("len(vars.s)", "len: argument 1 must be a list or a string, got number -50", 4),
        ("deg([1e300])", "deg: the result is too large", 0),
        ("dot([1e200, 1], [1e200, 1])", "dot: the result is too large", 0),
        ("[1e200] * [1e200]", "cannot compute 1e+200 * 1e+200: the result is too large", 8),
    ],
)
def test_vector_errors_name_the_offset(src: str, message: str, offset: int) -> None:
    with pytest.raises(ExprError) as info:
        vev(src)
    assert (info.value.message, info.value.offset) == (message, offset)


VTYPES = {
    ("vars", "h"): Vector("integer", 3),
    ("vars", "t"): Vector("number", 3),
    ("vars", "uv"): Vector("integer", 2),
    ("vars", "pts"): Vector("number", None),
    ("vars", "s"): "integer",
    ("vars", "b"): "number",
    ("vars", "name"): "string",
    ("vars", "who"): "any",
    ("vars", "list"): "array",
}


def vinfer(src: str):
    return infer(parse(src), lambda r: VTYPES[r.path])


@pytest.mark.parametrize(
    ("src", "kind"),
    [
        ("vars.h + vars.s * normalize(vars.t)", Vector("number", 3)),
        ("vars.uv * 2", Vector("integer", 2)),
        ("vars.uv / 2", Vector("number", 2)),
        ("-vars.h", Vector("integer", 3)),
        ("vars.pts + vars.h", Vector("number", 3)),
        ("vars.who * vars.t", Vector("number", 3)),
        ("[1, 2.5, vars.s]", Vector("number", 3)),
        ("[1, 2]", Vector("integer", 2)),
        ("['a', 1]", "array"),
        ("dot(vars.h, vars.t)", "number"),
        ("cross(vars.t, vars.h)", Vector("number", 3)),
        ("norm(vars.pts)", "number"),
        ("normalize(vars.pts)", Vector("number", None)),
        ("angle_deg(vars.t, vars.who)", "number"),
        ("len(vars.list)", "integer"),
        ("min(vars.h)", "integer"),
        ("max(vars.t)", "number"),
        ("min(vars.s, 2)", "integer"),
        ("max(vars.s, vars.b)", "number"),
        ("max(vars.who)", "any"),
        ("abs(vars.h)", Vector("integer", 3)),
        ("sqrt(vars.s)", "number"),
        ("deg(vars.t)", Vector("number", 3)),
        ("dot(vars.h, vars.t) > 1", "boolean"),
    ],
)
def test_vector_static_types(src: str, kind: object) -> None:
    assert vinfer(src) == kind


@pytest.mark.parametrize(
    ("src", "message", "offset"),
    [
        (
            "vars.h + vars.uv",
            "cannot compute array of 3 integers + array of 2 integers: the lengths differ",
            7,
        ),
        ("vars.h % 2", "cannot compute array of 3 integers % integer", 7),
        ("vars.list * 2", "cannot compute array * integer", 10),
        ("vars.h < 2", "cannot compare array of 3 integers < integer", 7),
        ("not vars.h", "'not' needs a boolean, not array of 3 integers", 0),
        ("dot(vars.h, vars.s)", "dot: argument 2 must be a list of numbers, not integer", 12),
        ("dot(vars.h, vars.uv)", "dot: the lists' lengths differ (3 and 2)", 0),
        ("cross(vars.t, [1, 2])", "cross: argument 2 must have 3 elements, not 2", 14),
        ("angle_deg(vars.uv, [1, 2, 3, 4])", "angle_deg: argument 2 must have 2 or 3 elements, not 4", 19),
        ("norm(vars.list)", "norm: argument 1 must be a list of numbers, not array", 5),
        ("1 + normalize(vars.name)", "normalize: argument 1 must be a list of numbers, not string", 14),
        ("len(vars.b)", "len: argument 1 must be a list or a string, not number", 4),
        ("min(vars.b)", "min: give a list of numbers, or two numbers or more", 4),
        ("max(vars.s, vars.h)", "max: argument 2 must be a number, not array of 3 integers", 12),
        ("sqrt(vars.name)", "sqrt: argument 1 must be a number or a list of numbers, not string", 5),
    ],
)
def test_vector_static_errors_name_the_offset(src: str, message: str, offset: int) -> None:
    with pytest.raises(ExprError) as info:
        vinfer(src)
    assert (info.value.message, info.value.offset) == (message, offset)


def test_a_list_literal_counts_against_the_caps() -> None:
    with pytest.raises(ExprError, match="expression of more than 200 operators"):
        parse("[" + ", ".join(["1"] * 202) + "]")
    with pytest.raises(ExprError, match="nested deeper than 40 levels"):
        parse("norm(" * 41 + "[1]" + ")" * 41)
    with pytest.raises(ExprError, match="nested deeper than 40 levels"):
        parse("[" * 41 + "]" * 41)


def test_a_vector_fault_found_at_run_time_fails_the_step_at_its_value(tmp_path, plugins) -> None:
    from microalign.engine.testing import NO_RECORDING, run_recipe

    path = tmp_path / "r.yaml"
    path.write_text(
        "name: zero\n"
        "devices:\n"
        "  stage: {use: toy.stage}\n"
        "steps:\n"
        "  - id: mv\n"
        "    use: toy.move\n"
        "    with: {stage: stage, position_um: 1}\n"
        "  - id: length\n"
        "    use: toy.add\n"
        "    with: {a: '${norm(normalize(mv.vector - [0, 0, 1]))}'}\n"
    )
    # the types fit (two 3-vectors, a number): only the values say mv.vector - [0, 0, 1] is zero
    result = run_recipe(path, plugins=plugins, logs_dir=tmp_path / "logs", options=NO_RECORDING)
    assert result.status == "failed"
    assert result.summary["error"]["message"] == (
        f"{path}:10:16: normalize: the zero vector [0.0, 0.0, 0.0] has no direction"
    )


_vec3 = st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=3, max_size=3)


@settings(max_examples=200, deadline=None)
@given(_vec3, _vec3, st.floats(-1e3, 1e3, allow_nan=False))
def test_vector_identities(a: list, b: list, k: float) -> None:
    env = {"a": a, "b": b, "k": k}

    def e(src: str):
        return evaluate(parse(src), lambda r: env[str(r.path[1])])

    assert e("vars.a + vars.k * vars.b") == [x + k * y for x, y in zip(a, b, strict=True)]
    assert e("vars.a - vars.b") == [x - y for x, y in zip(a, b, strict=True)]
    c = e("cross(vars.a, vars.b)")
    scale = (1 + e("norm(vars.a)")) ** 2 * (1 + e("norm(vars.b)"))
    assert abs(e("dot(vars.a, cross(vars.a, vars.b))")) <= 1e-12 * scale  # orthogonal to both
    assert e("cross(vars.b, vars.a)") == [-x for x in c]
    # Lagrange's identity: |a x b|^2 + (a . b)^2 = |a|^2 |b|^2
    lhs = e("dot(cross(vars.a, vars.b), cross(vars.a, vars.b)) + dot(vars.a, vars.b) * dot(vars.a, vars.b)")
    assert lhs == pytest.approx(e("dot(vars.a, vars.a) * dot(vars.b, vars.b)"), rel=1e-9, abs=1e-6)
    if all(x == 0 for x in a) or all(x == 0 for x in b):
        return
    # the angle from atan2 agrees with the textbook acos where acos is well conditioned
    cos = e("dot(normalize(vars.a), normalize(vars.b))")
    if abs(cos) < 0.9:
        assert e("angle_deg(vars.a, vars.b)") == pytest.approx(math.degrees(math.acos(cos)), abs=1e-9)
