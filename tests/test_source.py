"""The located, safe YAML loader."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from microalign.engine._core.errors import RecipeError
from microalign.engine._recipe.source import MAX_BYTES, Span, load_file, load_text


def problems(text: str) -> list[str]:
    with pytest.raises(RecipeError) as info:
        load_text(text, "r.yaml")
    return [str(p) for p in info.value.problems]


@pytest.mark.parametrize(
    ("text", "value"),
    [
        ("1e-3", 0.001),
        ("-2.5E2", -250.0),
        ("7", 7),
        ("0x1f", 31),
        ("0o17", 15),
        (".inf", math.inf),
        ("true", True),
        ("False", False),
        ("yes", "yes"),
        ("no", "no"),
        ("on", "on"),
        ("~", None),
        ("null", None),
        ("'3'", "3"),
        ('"1e-3"', "1e-3"),
        ("!!str 3", "3"),
        ("!!float 3", 3.0),
        ("2026-01-01", "2026-01-01"),
        ("1_000", "1_000"),
    ],
)
def test_scalars_follow_the_yaml_1_2_core_schema(text: str, value: object) -> None:
    assert load_text(f"x: {text}\n").data == {"x": value}


def test_every_key_and_value_is_located() -> None:
    src = load_text("name: a\nsteps:\n  - id: s1\n    with: {x: 'q'}\n", "f.yaml")
    assert src.where(("name",)) == Span(1, 7)
    assert src.where(("steps", 0, "id")) == Span(3, 9)
    assert src.where(("steps", 0, "with"), key=True) == Span(4, 5)
    assert src.where(("steps", 0, "with", "x")) == Span(4, 16)  # the text, after the quote
    assert src.where(("steps", 0, "nope", "deeper")) == Span(3, 5)  # nearest existing ancestor


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("a: 1\nb: 2\na: 3\n", "r.yaml:3:1: duplicate key 'a' (first given at line 1)"),
        (
            "a: !!python/object/apply:os.system [ls]\n",
            "r.yaml:1:4: tag !!python/object/apply:os.system is not allowed; use plain values",
        ),
        ("a: !custom 3\n", "r.yaml:1:4: tag '!custom' is not allowed (recipes hold plain data only)"),
        ("a: !!binary aGk=\n", "r.yaml:1:4: tag !!binary is not allowed; use plain values"),
        ("a: &x [*x]\n", "r.yaml:1:4: recursive alias: a node contains itself"),
        (
            "base: &b {k: 1}\nc: {<<: *b}\n",
            "r.yaml:2:5: merge keys (<<) are not supported; write the keys out",
        ),
        ("? [1, 2]\n: v\n", "r.yaml:1:3: a key must be a plain string, not a list or mapping"),
        ("3: v\n", "r.yaml:1:1: key '3' must be a string (quote it)"),
        ("a: !!int x\n", "r.yaml:1:4: 'x' is not a valid !!int"),
        (
            "a: [1, 2\n",
            "r.yaml:1:4: invalid YAML: this '[' is never closed (expected ',' or ']', but got "
            "'<stream end>' at line 2, column 1)",
        ),
        (
            "a: 1\n---\nb: 2\n",
            "r.yaml:2:1: invalid YAML: expected a single document in the stream, but found another document",
        ),
    ],
)
def test_refused_constructs_are_located(text: str, expected: str) -> None:
    assert problems(text) == [expected]


def test_all_problems_are_reported_at_once() -> None:
    text = "a: 1\na: 2\nb: !!set {x}\nc: {d: 1, d: 2}\n"
    assert problems(text) == [
        "r.yaml:2:1: duplicate key 'a' (first given at line 1)",
        "r.yaml:3:4: tag !!set is not allowed; use plain values",
        "r.yaml:4:11: duplicate key 'd' (first given at line 4)",
    ]


def test_alias_bomb_is_refused_at_the_key_expanding_it() -> None:
    lines = ['a: &a ["x", "x", "x", "x", "x", "x", "x", "x", "x", "x"]']
    for i, name in enumerate("bcdefg"):
        prev = "abcdefg"[i]
        lines.append(f"{name}: &{name} [" + ", ".join([f"*{prev}"] * 10) + "]")
    msg = problems("\n".join(lines) + "\n")
    assert len(msg) == 1 and "alias bomb" in msg[0]
    assert msg[0].startswith("r.yaml:5:1:")  # 'e' expands to 111,111 nodes, past the cap


def test_deep_nesting_is_refused() -> None:
    (msg,) = problems("[" * 500 + "]" * 500)
    assert "nesting deeper than" in msg


def test_oversized_and_binary_files(tmp_path) -> None:
    big = tmp_path / "big.yaml"
    big.write_text("a: " + "x" * (MAX_BYTES + 1) + "\n")
    with pytest.raises(RecipeError, match=r"big\.yaml:1:1: file is \d+ bytes, over the"):
        load_file(big)
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(b"name: ok\nsteps: \xff\xfe\n")
    with pytest.raises(RecipeError, match=r"bin\.yaml:2:8: not UTF-8 text \(byte 0xff\)"):
        load_file(binary)
    with pytest.raises(RecipeError, match=r"missing\.yaml:1:1: no such file"):
        load_file(tmp_path / "missing.yaml")
    bom = tmp_path / "bom.yaml"
    bom.write_bytes("\ufeffa: 1\n".encode())
    assert load_file(bom).data == {"a": 1}


def test_empty_and_comment_only_files_give_none() -> None:
    assert load_text("").data is None
    assert load_text("# nothing here\n").data is None


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet=st.sampled_from(list("ab:- \n[]{}&*!'\",#|>?<%@`\t1.e")), max_size=80))
def test_any_text_loads_or_gives_located_errors(text: str) -> None:
    try:
        src = load_text(text, "fz.yaml")
    except RecipeError as exc:
        for p in exc.problems:
            assert p.file == "fz.yaml" and p.line >= 1 and p.col >= 1 and p.message
    else:
        assert () in src.values


@pytest.mark.parametrize(
    ("text", "line", "col", "code"),
    [("name: x\nsteps: []\n\x00\n", 3, 1, "0000"), ("name: x\x01\n", 1, 8, "0001")],
)
def test_a_control_character_is_a_located_error(text: str, line: int, col: int, code: str) -> None:
    with pytest.raises(RecipeError) as info:
        load_text(text, "r.yaml")
    assert (
        str(info.value)
        == f"r.yaml:{line}:{col}: invalid YAML: control character U+{code} is not allowed in YAML text"
    )
