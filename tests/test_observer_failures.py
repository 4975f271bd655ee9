"""An observer that fails is detached and the run goes on; the record says so: a ``warning``
event for every failure, and ``record_error`` when the failure cost a file the observer keeps in
the record (for another reason than a full disk, which stops the run: tests/test_disk_full.py)."""

from __future__ import annotations

import errno
import json
import textwrap
from pathlib import Path
from typing import Any

from microalign.engine import hookimpl, load_plugins
from microalign.engine.testing import read_events, run_recipe

RECIPE = """
    name: observed
    devices:
      stage: {use: toy.stage}
    steps:
      - {id: s, use: toy.add, with: {a: 1, b: 2}}
      - {id: m, use: toy.move, with: {stage: stage, position_um: 3}}
"""


class Failing:
    """Raises ``error(run)`` from ``hook`` (at step ``at`` for a step hook)."""

    def __init__(self, hook: str, error: Any, at: str | None = None) -> None:
        self.hook, self.error, self.at = hook, error, at

    @hookimpl
    def microalign_step_finished(self, run, step, result) -> None:
        if self.hook == "step_finished" and step.id == self.at:
            raise self.error(run)

    @hookimpl
    def microalign_run_finished(self, run) -> None:
        if self.hook == "run_finished":
            raise self.error(run)


def lost(run) -> OSError:
    return OSError(errno.EIO, "Input/output error", str(run.run_dir / "extra.bin"))


def run_with(tmp_path: Path, *observers: Failing) -> Any:
    plugins = load_plugins(["toy_plugin"])
    for i, observer in enumerate(observers):
        plugins.pm.register(observer, name=f"failing-{i}")
    (tmp_path / "r.yaml").write_text(textwrap.dedent(RECIPE))
    return run_recipe(tmp_path / "r.yaml", plugins=plugins, logs_dir=tmp_path / "logs")


def finished(run_dir: Path) -> dict:
    return next(e for e in read_events(run_dir) if e["event"] == "run_finished")


def warnings_of(run_dir: Path) -> list[str]:
    return [e["message"] for e in read_events(run_dir) if e["event"] == "warning"]


def test_a_failing_observer_is_recorded_and_the_run_goes_on(tmp_path: Path) -> None:
    result = run_with(tmp_path, Failing("step_finished", lambda run: RuntimeError("boom"), at="s"))
    assert result.status == "succeeded" and result.summary["outputs"] == {}
    assert warnings_of(result.run_dir) == [
        "observer 'failing-0' failed in microalign_step_finished (RuntimeError: boom); "
        "it is detached for the rest of the run"
    ]
    assert "record_error" not in result.summary  # it kept no file in the record


def test_a_file_lost_during_the_run_is_in_the_summary(tmp_path: Path) -> None:
    result = run_with(tmp_path, Failing("step_finished", lost, at="s"))
    missing = f"the run record is incomplete: cannot write {result.run_dir / 'extra.bin'}: Input/output error"
    assert result.status == "succeeded"
    assert result.summary["record_error"] == missing
    assert json.loads((result.run_dir / "summary.json").read_text())["record_error"] == missing
    assert finished(result.run_dir)["record_error"] == missing
    assert (
        "failed in microalign_step_finished (OSError: [Errno 5] Input/output error"
        in warnings_of(result.run_dir)[0]
    )


def test_a_file_lost_at_the_end_is_in_the_last_event(tmp_path: Path) -> None:
    result = run_with(tmp_path, Failing("run_finished", lost))
    missing = f"the run record is incomplete: cannot write {result.run_dir / 'extra.bin'}: Input/output error"
    assert result.summary["record_error"] == missing  # what the command prints (and exits 1 on)
    last = finished(result.run_dir)
    assert last["record_error"] == missing and last["status"] == "succeeded"
    assert "failed in microalign_run_finished" in warnings_of(result.run_dir)[0]
