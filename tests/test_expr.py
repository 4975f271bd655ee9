"""The ${...} expression language: parsing, evaluation, static types, and what it refuses."""

from __future__ import annotations

import ast
import operator
import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from microalign.engine._recipe.expr import ExprError, evaluate, infer, parse, parse_template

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
        ("vars.a(1)", "calls are not part of the expression language", 6),
        ("open('x')", "calls are not part of the expression language", 4),
        ("seed + 1", "'seed' is not a reference: write vars.NAME or STEP_ID.OUTPUT", 0),
        ("vars.", "expected a name after '.', found 'end'", 5),
        ("a.b[x]", "an index must be an integer literal", 4),
        ("1 < 2 < 3", "chained comparisons are not supported; use 'and'", 6),
        (
            "vars.a @ 2",
            "unexpected character '@' (calls and attribute access are not part of the language)",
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
