"""What a run has done so far, kept in one place.

The steps' outputs are what ``${id.x}`` reads, the summary's ``steps``, and what a resumed run
starts from; how each step ended says why a reference has no value; the run's error is the
summary's; the count of step executions numbers the next one; the step running now is what
``ctl status`` and every control event name. The sequencer, the failure policy and the runner
(a run that ends early) write it, each through a method that says what happened; the summary
reads it whole, even of a run whose devices never opened.
"""

from __future__ import annotations

from typing import Any

from microalign.engine._core.errors import RecipeError
from microalign.engine._core.events import StepInfo
from microalign.engine._recipe import expr
from microalign.engine._recipe.compiled import Compiled, CompiledStep
from microalign.engine._run.resume import Resume

__all__ = ["RunState"]


class RunState:
    """One run's progress: outputs and outcome per step, the run's error, the executions."""

    def __init__(self, compiled: Compiled, resume: Resume | None) -> None:
        self.compiled = compiled
        """The recipe run: its ``vars`` and where a reference stands, for located errors."""
        self.outputs: dict[str, dict[str, Any]] = dict(resume.outputs) if resume is not None else {}
        """Outputs by step (and ``repeat``) id; a resumed run starts with those it reuses."""
        self.status: dict[str, str] = dict.fromkeys(self.outputs, "ok")
        """How each step last ended: ``ok``, ``skipped``, ``failed``, ``timeout``, ..."""
        self.error: dict[str, Any] | None = None
        """Why the run failed (``kind``, ``message``, ``step``); None while nothing has."""
        self.executed = int(resume.previous.get("steps_executed", 0)) if resume is not None else 0
        """Step executions begun, earlier parts of a resumed run included: the next one's seq."""
        self.current: StepInfo | None = None
        """The step execution running now (the last one whose ``when`` held); None before the first."""
        self.retried: dict[str, int] = {}
        """How many times each step was retried (the summary's ``control.retried_steps``)."""

    def execution(self, step: CompiledStep, iteration: tuple[int, ...]) -> StepInfo:
        """The next execution of ``step``, numbered in the run (``when`` is not yet decided)."""
        info = StepInfo(step.id, step.kind.name, self.executed, iteration)
        self.executed += 1
        return info

    def running(self, info: StepInfo) -> None:
        """``info`` runs now (its ``when`` held): the step that control events and ``ctl`` name."""
        self.current = info

    def finished(self, step_id: str, outputs: dict[str, Any]) -> None:
        self.outputs[step_id] = outputs
        self.status[step_id] = "ok"

    def skipped(self, step_id: str) -> None:
        """A step whose ``when`` is false: whatever an earlier iteration gave is gone."""
        self.outputs.pop(step_id, None)
        self.status[step_id] = "skipped"

    def failed(self, step_id: str, status: str, error: dict[str, Any]) -> None:
        """A step failed (or timed out, or was interrupted): its error is the run's."""
        self.status[step_id] = status
        self.error = error

    def failure_skipped(self, step_id: str) -> dict[str, Any]:
        """``on_error: skip``: the step's failure is no longer the run's, and the step has no
        outputs; the error it had, for the record."""
        error, self.error = self.error or {}, None
        self.status[step_id] = "failed (on_error: skip)"
        self.outputs.pop(step_id, None)
        return error

    def retrying(self, step_id: str) -> None:
        """The step runs again (``retry:``): counted for the summary."""
        self.retried[step_id] = self.retried.get(step_id, 0) + 1

    def repeated(self, loop_id: str, iterations: int, converged: bool) -> None:
        """A ``repeat`` with an id ended: what ``${id.iterations}`` and ``${id.converged}`` read."""
        self.outputs[loop_id] = {"iterations": iterations, "converged": converged}

    def run_failed(self, kind: str, message: str) -> None:
        """The run fails for a reason of its own, not a step's (a ``repeat`` that must converge)."""
        self.error = {"kind": kind, "message": message}

    def run_ended(self, kind: str, message: str) -> None:
        """The run ended early (an abort, an error outside any step): that is its error, unless a
        step's failure already is."""
        self.error = self.error or {"kind": kind, "message": message}

    def lookup(self, ref: expr.Ref) -> Any:
        """The value of ``${ref}``: a recipe var or a step's output, by its dotted path."""
        head, rest = ref.path[0], ref.path[1:]
        if head == "vars":
            value: Any = self.compiled.recipe.vars
        elif head in self.outputs:
            value = self.outputs[head]
        else:
            why = self.status.get(str(head), "has not run")
            raise expr.ExprError(f"${{{ref.text}}} has no value: step {head!r} {why}", ref.offset)
        for part in rest:
            try:
                value = value[part]
            except (KeyError, IndexError, TypeError):
                raise expr.ExprError(f"${{{ref.text}}}: no element {part!r}", ref.offset) from None
        return value

    def evaluate(self, t: expr.Template, path: tuple[Any, ...]) -> Any:
        """``t`` rendered with the values so far; a RecipeError located at ``path`` if it cannot."""
        try:
            return expr.render(t, self.lookup)
        except expr.ExprError as exc:
            raise self.located(path, exc.message) from None

    def located(self, path: tuple[Any, ...], message: str) -> RecipeError:
        return self.compiled.source.error(path, message)
