"""Hook wrappers on observer hooks run as pluggy runs them (they were once accepted and silently
never called): around the other observers, outermost first; and a wrapper that fails, does not
yield or yields twice is reported and detached like any observer, never ending the run."""

from __future__ import annotations

from collections.abc import Generator
from pathlib import Path
from typing import Any

import pluggy
import pytest

from microalign.engine import RunInfo, StepInfo, hookimpl
from microalign.engine._core.manager import load_plugins
from microalign.engine._core.observers import Observers

RUN = RunInfo("abc123", "r", Path("/nowhere"), True, 0.0)
STEP = StepInfo("s", "noop", 0)


class Plain:
    def __init__(self, calls: list[str], name: str) -> None:
        self.calls, self.name = calls, name

    @hookimpl
    def microalign_step_started(self, run: RunInfo, step: StepInfo) -> None:
        self.calls.append(f"{self.name} {step.id}")


class Wrapper:
    def __init__(self, calls: list[str], name: str) -> None:
        self.calls, self.name = calls, name

    @hookimpl(wrapper=True)
    def microalign_step_started(self, run: RunInfo, step: StepInfo) -> Generator[None, Any, Any]:
        self.calls.append(f"{self.name} before")
        result = yield
        self.calls.append(f"{self.name} after ({result})")
        return result


class OldWrapper:
    def __init__(self, calls: list[str]) -> None:
        self.calls = calls

    @hookimpl(hookwrapper=True)
    def microalign_step_started(self, run: RunInfo, step: StepInfo) -> Generator[None, Any, None]:
        self.calls.append("old before")
        outcome = yield
        self.calls.append(f"old after ({type(outcome).__name__}: {outcome.get_result()})")


class Raising:
    @hookimpl
    def microalign_step_started(self, run: RunInfo, step: StepInfo) -> None:
        raise ValueError("observer broken")


def observers(*plugins: object) -> tuple[Observers, list[str]]:
    loaded = load_plugins(builtins=())
    for i, plugin in enumerate(plugins):
        loaded.pm.register(plugin, name=f"p{i}")
    errors: list[str] = []
    return Observers(loaded.pm, on_error=errors.append), errors


def test_wrappers_run_around_the_other_observers_outermost_first() -> None:
    calls: list[str] = []
    # pluggy: the last registered is the outermost wrapper
    obs, errors = observers(
        Plain(calls, "a"), Wrapper(calls, "inner"), Plain(calls, "b"), Wrapper(calls, "outer")
    )
    obs.step_started(RUN, STEP)
    assert calls == ["outer before", "inner before", "b s", "a s", "inner after ([])", "outer after ([])"]
    assert errors == []
    reference = load_plugins(builtins=())
    calls2: list[str] = []
    for i, plugin in enumerate(
        (Plain(calls2, "a"), Wrapper(calls2, "inner"), Plain(calls2, "b"), Wrapper(calls2, "outer"))
    ):
        reference.pm.register(plugin, name=f"p{i}")
    reference.pm.hook.microalign_step_started(run=RUN, step=STEP)
    assert calls2 == calls  # the order pluggy itself calls them in


def test_an_old_style_hookwrapper_gets_a_result() -> None:
    calls: list[str] = []
    obs, errors = observers(Plain(calls, "a"), OldWrapper(calls))
    obs.step_started(RUN, STEP)
    assert calls == ["old before", "a s", "old after (Result: [])"]
    assert errors == []


def test_a_failing_observer_inside_a_wrapper_is_detached_and_the_wrapper_sees_a_normal_end() -> None:
    calls: list[str] = []
    obs, errors = observers(Raising(), Wrapper(calls, "w"))
    obs.step_started(RUN, STEP)
    obs.step_started(RUN, STEP)
    assert calls == ["w before", "w after ([])"] * 2
    assert errors == [
        "observer 'p0' failed in microalign_step_started (ValueError: observer broken); "
        "it is detached for the rest of the run"
    ]


class NoYield:
    @hookimpl(wrapper=True)
    def microalign_step_started(self, run: RunInfo, step: StepInfo) -> Generator[None, Any, None]:
        if False:
            yield
        return


class TwoYields:
    @hookimpl(wrapper=True)
    def microalign_step_started(self, run: RunInfo, step: StepInfo) -> Generator[None, Any, None]:
        yield
        yield


class FailsBefore:
    @hookimpl(wrapper=True)
    def microalign_step_started(self, run: RunInfo, step: StepInfo) -> Generator[None, Any, None]:
        raise KeyError("before")
        yield


class FailsAfter:
    @hookimpl(wrapper=True)
    def microalign_step_started(self, run: RunInfo, step: StepInfo) -> Generator[None, Any, None]:
        yield
        raise OSError("after")


@pytest.mark.parametrize(
    ("wrapper", "why"),
    [
        (NoYield(), "RuntimeError: the wrapper did not yield"),
        (TwoYields(), "RuntimeError: the wrapper yielded more than once"),
        (FailsBefore(), "KeyError: 'before'"),
        (FailsAfter(), "OSError: after"),
    ],
)
def test_a_broken_wrapper_is_reported_and_detached_and_the_others_go_on(wrapper: object, why: str) -> None:
    calls: list[str] = []
    obs, errors = observers(Plain(calls, "a"), wrapper)
    obs.step_started(RUN, STEP)
    obs.step_started(RUN, STEP)
    assert calls == ["a s", "a s"]
    assert errors == [
        f"observer 'p1' failed in microalign_step_started ({why}); it is detached for the rest of the run"
    ]


def test_a_wrapper_alone_makes_values_and_frames_wanted() -> None:
    class WrapsValues:
        @hookimpl(wrapper=True)
        def microalign_value_logged(
            self, run: RunInfo, step: StepInfo, value: Any
        ) -> Generator[None, Any, Any]:
            return (yield)

    obs, _ = observers(WrapsValues())
    assert obs.wants_values
    assert not obs.wants_frames
    assert pluggy.__version__  # wrapper=True needs pluggy >= 1.1, pyproject asks for 1.5
