"""Located errors in user input, all reported at once as ``FILE:LINE:COL: message``."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from microalign.engine.errors import MicroalignError

__all__ = ["Diagnostics", "Problem", "RecipeError"]


@dataclass(frozen=True, order=True)
class Problem:
    """One located problem; ``line`` and ``col`` count from 1."""

    file: str
    line: int
    col: int
    message: str

    def __str__(self) -> str:
        return f"{self.file}:{self.line}:{self.col}: {self.message}"


class RecipeError(MicroalignError):
    """One or more problems in a recipe, calibration file or other user input.

    ``RecipeError(path, line, col, message)`` makes one; :meth:`many` gathers several.
    ``str()`` gives one ``FILE:LINE:COL: message`` line per problem, in file order.
    """

    def __init__(self, path: str, line: int, col: int, message: str) -> None:
        self.problems: tuple[Problem, ...] = (Problem(str(path), line, col, message),)
        super().__init__(str(self.problems[0]))

    @classmethod
    def many(cls, problems: Iterable[Problem]) -> RecipeError:
        ordered = tuple(sorted(set(problems)))
        if not ordered:
            raise ValueError("RecipeError.many needs at least one problem")
        err = cls(ordered[0].file, ordered[0].line, ordered[0].col, ordered[0].message)
        err.problems = ordered
        err.args = ("\n".join(str(p) for p in ordered),)
        return err

    def __str__(self) -> str:
        return "\n".join(str(p) for p in self.problems)


class Diagnostics:
    """Collects problems while a file is checked, then raises them together."""

    def __init__(self) -> None:
        self.problems: list[Problem] = []

    def add(self, file: str, line: int, col: int, message: str) -> None:
        self.problems.append(Problem(file, line, col, message))

    def extend(self, err: RecipeError) -> None:
        self.problems.extend(err.problems)

    def __bool__(self) -> bool:
        return bool(self.problems)

    def raise_if_any(self) -> None:
        if self.problems:
            raise RecipeError.many(self.problems)
