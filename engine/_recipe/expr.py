"""The ``${...}`` reference and expression language of recipes.

A small tokenizer and recursive-descent parser; evaluation walks the tree. There is no eval and
no attribute access on Python objects: a reference is a dotted path looked up by the caller
(``vars.seed``, ``fit_l.center_uv[0]``), a call names one of a whitelist of functions
(:data:`~microalign.engine._recipe.vector.FUNCTIONS`), the rest is arithmetic, comparison and
logic::

    expr    := or
    or      := and ("or" and)*
    and     := not ("and" not)*
    not     := "not" not | cmp
    cmp     := sum (("==" | "!=" | "<" | "<=" | ">" | ">=") sum)?
    sum     := term (("+" | "-") term)*
    term    := unary (("*" | "/" | "%") unary)*
    unary   := "-" unary | "+" unary | atom
    atom    := NUMBER | STRING | "true" | "false" | "null" | call | ref | list | "(" expr ")"
    call    := FUNCTION "(" (expr ("," expr)*)? ")"
    list    := "[" (expr ("," expr)*)? "]"
    ref     := NAME ("." NAME | "[" INTEGER "]")*

``+ - * /`` work element-wise on lists of numbers of equal length, and between such a list and
a number (either side); unary ``-`` negates each element. In a recipe value, a string that is
exactly ``${expr}`` takes the expression's value and type; a string with text around ``${...}``
is a template and gives a string; ``$${`` writes a literal ``${``. Types are checked statically
(:func:`infer`) before anything runs.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from microalign.engine._recipe.vector import FUNCTIONS, FunctionError, Type, Vector, unknown_function

__all__ = [
    "ExprError",
    "Node",
    "Ref",
    "Template",
    "Type",
    "Vector",
    "evaluate",
    "infer",
    "parse",
    "parse_template",
    "refs",
    "render",
    "substitute",
]


class ExprError(Exception):
    """A problem in an expression, at character ``offset`` of the expression text."""

    def __init__(self, message: str, offset: int) -> None:
        super().__init__(message)
        self.message = message
        self.offset = offset


# ---------------------------------------------------------------- tokens

_TOKEN = re.compile(
    r"""(?P<ws>\s+)
      | (?P<num>(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?)
      | (?P<str>"(?:[^"\\]|\\.)*"|'(?:[^'\\]|\\.)*')
      | (?P<name>[A-Za-z_][A-Za-z0-9_]*)
      | (?P<op>==|!=|<=|>=|[-+*/%<>().,\[\]])
    """,
    re.VERBOSE | re.ASCII,  # digits and spaces are ASCII ones: int("١٢") would take Arabic-Indic digits
)
_KEYWORDS = {"and", "or", "not", "true", "false", "null"}


@dataclass(frozen=True)
class _Tok:
    kind: str  # num, str, name, op, end
    text: str
    offset: int


_MAX_DIGITS = 300
"""Longer number literals are refused (Python refuses ints of over 4300 digits, and no recipe
needs a number of more than a few dozen)."""


def _tokenize(src: str) -> list[_Tok]:
    out: list[_Tok] = []
    pos = 0
    while pos < len(src):
        m = _TOKEN.match(src, pos)
        if m is None:
            bad = src[pos]
            hint = " (attribute access is not part of the language)" if bad in "{}@" else ""
            raise ExprError(f"unexpected character {bad!r}{hint}", pos)
        kind = m.lastgroup or ""
        if kind != "ws":
            out.append(_Tok(kind, m.group(), pos))
        pos = m.end()
    out.append(_Tok("end", "", len(src)))
    return out


# ---------------------------------------------------------------- tree


@dataclass(frozen=True)
class Const:
    value: Any
    offset: int


@dataclass(frozen=True)
class Ref:
    """A reference: ``path`` is the dotted names and integer indexes, e.g. ``("fit", "center_uv", 0)``."""

    path: tuple[str | int, ...]
    offset: int

    @property
    def text(self) -> str:
        out = str(self.path[0])
        for part in self.path[1:]:
            out += f"[{part}]" if isinstance(part, int) else f".{part}"
        return out


@dataclass(frozen=True)
class Unary:
    op: str
    operand: Node
    offset: int


@dataclass(frozen=True)
class Binary:
    op: str
    left: Node
    right: Node
    offset: int


@dataclass(frozen=True)
class Call:
    """A call of a function of :data:`~microalign.engine._recipe.vector.FUNCTIONS`."""

    name: str
    args: tuple[Node, ...]
    offset: int


@dataclass(frozen=True)
class Array:
    """A list written in the expression, ``[1, 0, vars.z]``."""

    items: tuple[Node, ...]
    offset: int


Node = Const | Ref | Unary | Binary | Call | Array


MAX_NESTING = 40
"""Parentheses and unary operators nested deeper are refused (the parser and evaluator recurse)."""
MAX_OPERATORS = 200
"""An expression with more operators is refused: its tree is evaluated recursively."""
MAX_MAGNITUDE = 1e300
"""A number computed beyond this is refused (a float overflows at 1.8e308; an integer of 4300
digits cannot even be printed)."""


class _Parser:
    def __init__(self, src: str) -> None:
        self.toks = _tokenize(src)
        self.i = 0
        self.depth = 0
        self.operators = 0

    def nest(self, offset: int) -> None:
        self.depth += 1
        if self.depth > MAX_NESTING:
            raise ExprError(f"expression nested deeper than {MAX_NESTING} levels", offset)

    def operator(self, offset: int) -> None:
        self.operators += 1
        if self.operators > MAX_OPERATORS:
            raise ExprError(f"expression of more than {MAX_OPERATORS} operators; split it", offset)

    @property
    def tok(self) -> _Tok:
        return self.toks[self.i]

    def take(self) -> _Tok:
        t = self.toks[self.i]
        self.i += 1
        return t

    def at(self, *texts: str) -> bool:
        t = self.tok
        return t.kind in ("op", "name") and t.text in texts

    def expect(self, text: str) -> _Tok:
        if not self.at(text):
            raise ExprError(
                f"expected {text!r}, found {self.tok.text or 'end of expression'!r}", self.tok.offset
            )
        return self.take()

    def parse(self) -> Node:
        if self.tok.kind == "end":
            raise ExprError("empty expression", 0)
        node = self.or_()
        if self.tok.kind != "end":
            raise ExprError(f"unexpected {self.tok.text!r} after the expression", self.tok.offset)
        return node

    def or_(self) -> Node:
        node = self.and_()
        while self.at("or"):
            t = self.take()
            self.operator(t.offset)
            node = Binary("or", node, self.and_(), t.offset)
        return node

    def and_(self) -> Node:
        node = self.not_()
        while self.at("and"):
            t = self.take()
            self.operator(t.offset)
            node = Binary("and", node, self.not_(), t.offset)
        return node

    def not_(self) -> Node:
        if self.at("not"):
            t = self.take()
            self.nest(t.offset)
            node = Unary("not", self.not_(), t.offset)
            self.depth -= 1
            return node
        return self.cmp()

    def cmp(self) -> Node:
        node = self.sum()
        if self.at("==", "!=", "<", "<=", ">", ">="):
            t = self.take()
            self.operator(t.offset)
            node = Binary(t.text, node, self.sum(), t.offset)
            if self.at("==", "!=", "<", "<=", ">", ">="):
                raise ExprError("chained comparisons are not supported; use 'and'", self.tok.offset)
        return node

    def sum(self) -> Node:
        node = self.term()
        while self.at("+", "-"):
            t = self.take()
            self.operator(t.offset)
            node = Binary(t.text, node, self.term(), t.offset)
        return node

    def term(self) -> Node:
        node = self.unary()
        while self.at("*", "/", "%"):
            t = self.take()
            self.operator(t.offset)
            node = Binary(t.text, node, self.unary(), t.offset)
        return node

    def unary(self) -> Node:
        if self.at("-", "+"):
            t = self.take()
            self.nest(t.offset)
            node = Unary(t.text, self.unary(), t.offset)
            self.depth -= 1
            return node
        return self.atom()

    def atom(self) -> Node:
        t = self.tok
        if t.kind == "num":
            self.take()
            if len(t.text) > _MAX_DIGITS:
                raise ExprError(f"a number of {len(t.text)} characters is too long", t.offset)
            is_int = re.fullmatch(r"\d+", t.text) is not None
            return Const(int(t.text) if is_int else float(t.text), t.offset)
        if t.kind == "str":
            self.take()
            body = re.sub(r"\\(.)", r"\1", t.text[1:-1])
            return Const(body, t.offset)
        if t.kind == "name":
            if t.text in ("true", "false", "null"):
                self.take()
                return Const({"true": True, "false": False, "null": None}[t.text], t.offset)
            if t.text in _KEYWORDS:
                raise ExprError(f"expected a value, found {t.text!r}", t.offset)
            if self.toks[self.i + 1].text == "(" and self.toks[self.i + 1].kind == "op":
                return self.call()
            return self.ref()
        if self.at("("):
            self.nest(self.take().offset)
            node = self.or_()
            self.expect(")")
            self.depth -= 1
            return node
        if self.at("["):
            self.nest(self.take().offset)
            items = self.items("]")
            self.depth -= 1
            return Array(items, t.offset)
        found = t.text or "end of expression"
        raise ExprError(f"expected a value, found {found!r}", t.offset)

    def items(self, close: str) -> tuple[Node, ...]:
        """Comma-separated expressions up to ``close`` (taken), each comma an operator."""
        out: list[Node] = []
        while not self.at(close):
            if out:
                self.operator(self.expect(",").offset)
            out.append(self.or_())
        self.take()
        return tuple(out)

    def call(self) -> Call:
        name = self.take()
        fn = FUNCTIONS.get(name.text)
        if fn is None:
            raise ExprError(unknown_function(name.text), name.offset)
        self.operator(name.offset)
        self.nest(self.take().offset)
        args = self.items(")")
        self.depth -= 1
        least, most = fn.arity
        if not least <= len(args) <= (len(args) if most is None else most):
            want = (
                f"{least} or more" if most is None else str(least) if least == most else f"{least} to {most}"
            )
            raise ExprError(
                f"{name.text} takes {want} argument{'' if want == '1' else 's'}, not {len(args)}: {fn.usage}",
                name.offset,
            )
        return Call(name.text, args, name.offset)

    def ref(self) -> Ref:
        first = self.take()
        path: list[str | int] = [first.text]
        while True:
            if self.at("."):
                self.take()
                t = self.tok
                if t.kind != "name" or t.text in _KEYWORDS:
                    raise ExprError(f"expected a name after '.', found {t.text or 'end'!r}", t.offset)
                path.append(self.take().text)
            elif self.at("["):
                self.take()
                neg = self.at("-") and self.take() is not None
                t = self.tok
                if t.kind != "num" or not t.text.isdigit() or len(t.text) > _MAX_DIGITS:
                    raise ExprError("an index must be an integer literal", t.offset)
                self.take()
                path.append(-int(t.text) if neg else int(t.text))
                self.expect("]")
            elif self.at("("):
                raise ExprError(
                    f"{Ref(tuple(path), first.offset).text!r} is a reference, not a function; "
                    f"the functions are {', '.join(FUNCTIONS)}",
                    self.tok.offset,
                )
            else:
                break
        if len(path) < 2:
            raise ExprError(
                f"{first.text!r} is not a reference: write vars.NAME or STEP_ID.OUTPUT", first.offset
            )
        return Ref(tuple(path), first.offset)


def parse(src: str) -> Node:
    """Parse an expression (the text between ``${`` and ``}``)."""
    return _Parser(src).parse()


def refs(node: Node) -> list[Ref]:
    """Every reference in an expression tree, left to right."""
    if isinstance(node, Ref):
        return [node]
    if isinstance(node, Unary):
        return refs(node.operand)
    if isinstance(node, Binary):
        return refs(node.left) + refs(node.right)
    if isinstance(node, Call):
        return [r for a in node.args for r in refs(a)]
    if isinstance(node, Array):
        return [r for a in node.items for r in refs(a)]
    return []


# ---------------------------------------------------------------- templates


@dataclass(frozen=True)
class Template:
    """A recipe string with ``${...}`` parts. ``parts`` alternates literal text and
    ``(node, offset)`` pairs; ``whole`` is set when the string is exactly one ``${expr}``."""

    parts: tuple[str | tuple[Node, int], ...]
    whole: Node | None

    def nodes(self) -> list[tuple[Node, int]]:
        return [p for p in self.parts if isinstance(p, tuple)]


def parse_template(text: str) -> Template | None:
    """Split a string into literal text and expressions; ``None`` if it holds no ``${``."""
    if "${" not in text:
        return None
    parts: list[str | tuple[Node, int]] = []
    pos = 0
    buf = ""
    while pos < len(text):
        if text.startswith("$${", pos):
            buf += "${"
            pos += 3
            continue
        if text.startswith("${", pos):
            end = _closing_brace(text, pos + 2)
            if end < 0:
                raise ExprError("'${' without a closing '}'", pos)
            inner = text[pos + 2 : end]
            try:
                node = parse(inner)
            except ExprError as exc:
                raise ExprError(exc.message, pos + 2 + exc.offset) from None
            if buf:
                parts.append(buf)
                buf = ""
            parts.append((node, pos + 2))
            pos = end + 1
            continue
        buf += text[pos]
        pos += 1
    if buf:
        parts.append(buf)
    if not any(isinstance(p, tuple) for p in parts):
        return None
    whole = parts[0][0] if len(parts) == 1 and isinstance(parts[0], tuple) else None
    return Template(tuple(parts), whole)


def _closing_brace(text: str, start: int) -> int:
    quote = ""
    i = start
    while i < len(text):
        c = text[i]
        if quote:
            if c == "\\":
                i += 1
            elif c == quote:
                quote = ""
        elif c in "\"'":
            quote = c
        elif c == "}":
            return i
        i += 1
    return -1


# ---------------------------------------------------------------- evaluation

_NUM = (int, float)


def _is_num(v: Any) -> bool:
    return isinstance(v, _NUM) and not isinstance(v, bool)


def _kind(v: Any) -> str:
    return {
        bool: "boolean",
        int: "number",
        float: "number",
        str: "string",
        list: "array",
        tuple: "array",
        dict: "object",
        type(None): "null",
    }.get(type(v), type(v).__name__)


def evaluate(node: Node, lookup: Callable[[Ref], Any]) -> Any:
    """Evaluate with ``lookup`` resolving references; raises :class:`ExprError` on type errors,
    division by zero, lists of different lengths and a function's refusals."""
    if isinstance(node, Const):
        return node.value
    if isinstance(node, Ref):
        return lookup(node)
    if isinstance(node, Array):
        return [evaluate(item, lookup) for item in node.items]
    if isinstance(node, Call):
        return _call(node, [evaluate(a, lookup) for a in node.args])
    if isinstance(node, Unary):
        v = evaluate(node.operand, lookup)
        if node.op == "not":
            if not isinstance(v, bool):
                raise ExprError(f"'not' needs a boolean, got {_kind(v)} {v!r}", node.offset)
            return not v
        if _is_vec(v):
            return [-x for x in v] if node.op == "-" else list(v)
        if not _is_num(v):
            raise ExprError(f"unary {node.op!r} needs a number, got {_kind(v)} {v!r}", node.offset)
        return -v if node.op == "-" else v
    op = node.op
    if op in ("and", "or"):
        left = evaluate(node.left, lookup)
        if not isinstance(left, bool):
            raise ExprError(f"{op!r} needs booleans, got {_kind(left)} {left!r}", node.offset)
        if (op == "and" and not left) or (op == "or" and left):
            return left
        right = evaluate(node.right, lookup)
        if not isinstance(right, bool):
            raise ExprError(f"{op!r} needs booleans, got {_kind(right)} {right!r}", node.offset)
        return right
    a = evaluate(node.left, lookup)
    b = evaluate(node.right, lookup)
    if op == "==":
        return a == b
    if op == "!=":
        return a != b
    if op in ("<", "<=", ">", ">="):
        if not ((_is_num(a) and _is_num(b)) or (isinstance(a, str) and isinstance(b, str))):
            raise ExprError(f"cannot compare {_kind(a)} {a!r} {op} {_kind(b)} {b!r}", node.offset)
        return {"<": a < b, "<=": a <= b, ">": a > b, ">=": a >= b}[op]
    if op == "+" and isinstance(a, str) and isinstance(b, str):
        return a + b
    if op != "%" and (_is_vec(a) or _is_vec(b)) and (_is_vec(a) or _is_num(a)) and (_is_vec(b) or _is_num(b)):
        return _elementwise(op, a, b, node.offset)
    if not (_is_num(a) and _is_num(b)):
        raise ExprError(f"cannot compute {_kind(a)} {a!r} {op} {_kind(b)} {b!r}", node.offset)
    return _scalar(op, a, b, node.offset)


def _is_vec(v: Any) -> bool:
    return isinstance(v, (list, tuple)) and all(_is_num(x) for x in v)


def _elementwise(op: str, a: Any, b: Any, offset: int) -> list[Any]:
    """``a op b`` element by element: two lists of equal length, or a list and a number."""
    if _is_vec(a) and _is_vec(b):
        if len(a) != len(b):
            ta, tb = Vector("number", len(a)), Vector("number", len(b))
            raise ExprError(f"cannot compute {ta} {op} {tb}: the lengths differ", offset)
        return [_scalar(op, x, y, offset) for x, y in zip(a, b, strict=True)]
    if _is_vec(a):
        return [_scalar(op, x, b, offset) for x in a]
    return [_scalar(op, a, y, offset) for y in b]


def _scalar(op: str, a: Any, b: Any, offset: int) -> Any:
    if op in ("/", "%") and b == 0:
        raise ExprError(f"division by zero ({a!r} {op} 0)", offset)
    try:
        if isinstance(a, int) and isinstance(b, int) and op == "*" and _too_big(abs(a) * 1.0 * abs(b)):
            raise OverflowError("the product is too large")
        value = _arithmetic(op, a, b)
        if _too_big(value) or (isinstance(value, float) and math.isinf(value) and _finite(a) and _finite(b)):
            raise OverflowError("the result is too large")
    except (OverflowError, ValueError) as exc:
        raise ExprError(f"cannot compute {_short(a)} {op} {_short(b)}: {exc}", offset) from None
    return value


def _start(node: Node) -> int:
    """Where an expression's text begins (a binary node's own offset is its operator's)."""
    return _start(node.left) if isinstance(node, Binary) else node.offset


def _call(node: Call, args: list[Any]) -> Any:
    try:
        value = FUNCTIONS[node.name].run(node.name, args)
    except FunctionError as exc:
        raise ExprError(exc.message, node.offset if exc.arg is None else _start(node.args[exc.arg])) from None
    except (OverflowError, ValueError) as exc:
        raise ExprError(f"{node.name}: {exc}", node.offset) from None
    given = [x for a in args for x in (a if isinstance(a, (list, tuple)) else [a])]
    for x in value if isinstance(value, list) else [value]:
        if _too_big(x) or (isinstance(x, float) and math.isinf(x) and all(map(_finite, given))):
            raise ExprError(f"{node.name}: the result is too large", node.offset)
    return value


def _arithmetic(op: str, a: Any, b: Any) -> Any:
    if op == "+":
        return a + b
    if op == "-":
        return a - b
    if op == "*":
        return a * b
    if op == "/":
        return a / b
    return math.fmod(a, b)


def _too_big(value: Any) -> bool:
    """Beyond :data:`MAX_MAGNITUDE` (NaN and infinities are values of their own, not overflows)."""
    try:
        return math.isfinite(value) and abs(value) > MAX_MAGNITUDE
    except OverflowError:  # an integer too large for a float
        return True


def _finite(value: Any) -> bool:
    return not isinstance(value, float) or math.isfinite(value)


def _short(value: Any) -> str:
    """A number as an error message can show it (a 900-digit integer is not spelled out)."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) > 10**30:
        return f"an integer of {len(str(abs(value))) if abs(value) < 10**4000 else 'over 4000'} digits"
    return repr(value)


def infer(node: Node, ref_type: Callable[[Ref], Type]) -> Type:
    """The static type of an expression; raises :class:`ExprError` where operands cannot fit."""
    if isinstance(node, Const):
        v = node.value
        return "integer" if isinstance(v, int) and not isinstance(v, bool) else _kind(v)  # type: ignore[return-value]
    if isinstance(node, Ref):
        return ref_type(node)
    if isinstance(node, Array):
        items = [infer(item, ref_type) for item in node.items]
        if all(t in ("number", "integer", "any") for t in items):
            return Vector("integer" if all(t == "integer" for t in items) else "number", len(items))
        return "array"
    if isinstance(node, Call):
        types = [infer(a, ref_type) for a in node.args]
        try:
            return FUNCTIONS[node.name].infer(node.name, types)
        except FunctionError as exc:
            raise ExprError(
                exc.message, node.offset if exc.arg is None else _start(node.args[exc.arg])
            ) from None
    if isinstance(node, Unary):
        t = infer(node.operand, ref_type)
        if node.op == "not":
            if t not in ("boolean", "any"):
                raise ExprError(f"'not' needs a boolean, not {t}", node.offset)
            return "boolean"
        if not isinstance(t, Vector) and t not in ("number", "integer", "any"):
            raise ExprError(f"unary {node.op!r} needs a number, not {t}", node.offset)
        return t
    lt, rt = infer(node.left, ref_type), infer(node.right, ref_type)
    op = node.op
    if op in ("and", "or"):
        for t in (lt, rt):
            if t not in ("boolean", "any"):
                raise ExprError(f"{op!r} needs booleans, not {t}", node.offset)
        return "boolean"
    if op in ("==", "!="):
        return "boolean"
    numeric = ("number", "integer", "any")
    if op in ("<", "<=", ">", ">="):
        if not ((lt in numeric and rt in numeric) or {lt, rt} <= {"string", "any"}):
            raise ExprError(f"cannot compare {lt} {op} {rt}", node.offset)
        return "boolean"
    if op == "+" and {lt, rt} <= {"string", "any"} and "string" in (lt, rt):
        return "string"
    if isinstance(lt, Vector) or isinstance(rt, Vector):
        return _infer_elementwise(op, lt, rt, node.offset)
    if lt not in numeric or rt not in numeric:
        raise ExprError(f"cannot compute {lt} {op} {rt}", node.offset)
    if "any" in (lt, rt):
        return "any"
    return "integer" if lt == rt == "integer" and op != "/" else "number"


def _infer_elementwise(op: str, lt: Type, rt: Type, offset: int) -> Vector:
    if op == "%" or not all(isinstance(t, Vector) or t in ("number", "integer", "any") for t in (lt, rt)):
        raise ExprError(f"cannot compute {lt} {op} {rt}", offset)
    lengths = [t.length for t in (lt, rt) if isinstance(t, Vector) and t.length is not None]
    if len(lengths) == 2 and lengths[0] != lengths[1]:
        raise ExprError(f"cannot compute {lt} {op} {rt}: the lengths differ", offset)
    items = [t.item if isinstance(t, Vector) else t for t in (lt, rt)]
    integer = items == ["integer", "integer"] and op != "/"
    return Vector("integer" if integer else "number", lengths[0] if lengths else None)


def render(t: Template, lookup: Callable[[Ref], Any]) -> Any:
    """A template's value: the expression's own value when the string is one ``${...}``, else
    the text with each ``${...}`` formatted (floats with ``%g``)."""
    if t.whole is not None:
        return evaluate(t.whole, lookup)
    return "".join(p if isinstance(p, str) else _fmt(evaluate(p[0], lookup)) for p in t.parts)


def _fmt(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def substitute(tree: Any, path: tuple[Any, ...], fill: Callable[[Template, tuple[Any, ...]], Any]) -> Any:
    """A copy of a data tree with each :class:`Template` leaf replaced by ``fill(t, path)``."""
    if isinstance(tree, Template):
        return fill(tree, path)
    if isinstance(tree, dict):
        return {k: substitute(v, (*path, k), fill) for k, v in tree.items()}
    if isinstance(tree, list):
        return [substitute(v, (*path, i), fill) for i, v in enumerate(tree)]
    return tree
