"""Text for a terminal: what a recipe or a device says, made safe to print, and outputs in a
short human form. Standard library only."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["format_value", "printable"]

# C0 and C1 controls but newline and tab, and the bidirectional overrides and isolates: a recipe's
# name or a message holding them could rewrite the terminal (ANSI escapes) or make text read in
# another order than it is (a "Trojan source" recipe)
_UNSAFE = dict.fromkeys(
    [
        *range(0x00, 0x09),
        *range(0x0B, 0x20),
        *range(0x7F, 0xA0),
        *range(0x202A, 0x202F),
        *range(0x2066, 0x206A),
    ]
)


def printable(text: str) -> str:
    """``text`` with the characters that would act on a terminal spelled as escapes (``\\x1b``,
    ``\\u202e``): what a recipe or a device says reaches the terminal as text, never as codes."""
    if not any(ord(c) in _UNSAFE for c in text):
        return text
    return "".join(c.encode("unicode_escape").decode("ascii") if ord(c) in _UNSAFE else c for c in text)


def format_value(value: Any) -> str:
    """A short human form of an output: floats to 4 significant digits, lists in brackets."""
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, str):
        return printable(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(format_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{k}: {format_value(v)}" for k, v in value.items()) + "}"
    return printable(str(value))
