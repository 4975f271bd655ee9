"""Running a recipe in-process and reading what it left: for a plugin's tests, a notebook or a
benchmark, without the command line and without the engine's private modules::

    from microalign.engine.testing import read_events, run_recipe

    result = run_recipe("recipes/sharpness.yaml", ["vars.seed=2"], plugins=["my_plugin"])
    assert result.status == "succeeded", result.summary["error"]
    focus = [e for e in read_events(result.run_dir) if e["event"] == "step_finished"]

The run is a dry run on the simulated bench unless told otherwise, on a
:class:`~microalign.engine.FakeClock` (a device's settle time or a step's wait costs no time),
with no Rerun recording: a test pays only for the work it checks.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from microalign.engine._core.clock import Clock
    from microalign.engine._core.ctl import ControlServer
    from microalign.engine._core.events import RecordOptions
    from microalign.engine._core.manager import Plugins
    from microalign.engine._run.control import RunControl, answer
    from microalign.engine._run.runner import Runner, RunResult

__all__ = [
    "NO_RECORDING",
    "ControlServer",
    "RunControl",
    "RunResult",
    "Runner",
    "answer",
    "ctl",
    "make_runner",
    "read_events",
    "read_summary",
    "run_recipe",
]

NO_RECORDING: Mapping[str, Mapping[str, Any]] = {"recorder": {"rrd": False}}
"""The options of a run without a Rerun recording (``microalign run --no-rrd``): the default here."""


def make_runner(
    recipe: str | Path,
    sets: Iterable[str] = (),
    *,
    plugins: Plugins | Sequence[str] | None = None,
    logs_dir: str | Path = "logs",
    dry_run: bool = True,
    clock: Clock | None = None,
    record: RecordOptions | None = None,
    options: Mapping[str, Mapping[str, Any]] | None = None,
    emulate: bool = False,
) -> Runner:
    """Check and compile ``recipe`` (a path), with ``sets`` as ``--set`` overrides, into a runner
    whose ``run()`` runs it once: what :func:`run_recipe` does in one call, split for a caller
    that times the run alone.

    ``plugins`` is a loaded :class:`~microalign.engine.Plugins`, or module names to load beside
    the built-ins (and the installed ones, unless ``MICROALIGN_DISABLE_PLUGIN_AUTOLOAD=1``).
    ``clock`` defaults to a fresh :class:`~microalign.engine.FakeClock`; pass
    :class:`~microalign.engine.RealClock` to let time pass as on a bench. ``record`` defaults to
    every frame kept in ``frames/``. ``options`` are the plugins' own, by group, as ``microalign
    run``'s option groups give them (``RunInfo.options``); they default to
    :data:`NO_RECORDING`, microalign's recorder writing no ``run.rrd`` (quicker; a test of the
    recording asks for it). A recipe that does not check raises
    :class:`~microalign.engine.RecipeError`.
    """
    from microalign.engine._core.clock import FakeClock
    from microalign.engine._core.manager import Plugins, load_plugins
    from microalign.engine._core.observers import Observers
    from microalign.engine._recipe.load import load_recipe
    from microalign.engine._run.runner import Runner

    loaded = plugins if isinstance(plugins, Plugins) else load_plugins(plugins or ())
    path = Path(recipe)
    compiled = load_recipe(path, loaded.registry, sets)
    return Runner(
        compiled,
        Observers(loaded.pm),
        dry_run=dry_run,
        logs_dir=Path(logs_dir),
        clock=clock if clock is not None else FakeClock(),
        record=record,
        options=NO_RECORDING if options is None else options,
        recipe_dir=path.resolve().parent,
        emulate=emulate,
    )


def run_recipe(
    recipe: str | Path,
    sets: Iterable[str] = (),
    *,
    plugins: Plugins | Sequence[str] | None = None,
    logs_dir: str | Path = "logs",
    dry_run: bool = True,
    clock: Clock | None = None,
    record: RecordOptions | None = None,
    options: Mapping[str, Mapping[str, Any]] | None = None,
    emulate: bool = False,
) -> RunResult:
    """Run ``recipe`` once (the arguments are :func:`make_runner`'s) and return how it ended:
    ``status``, ``run_dir`` and ``summary`` (what summary.json holds). A run that fails returns
    its result; only a recipe that does not check raises."""
    return make_runner(
        recipe,
        sets,
        plugins=plugins,
        logs_dir=logs_dir,
        dry_run=dry_run,
        clock=clock,
        record=record,
        options=options,
        emulate=emulate,
    ).run()


def ctl(run_dir: str | Path, command: str, timeout_s: float = 5.0, **fields: Any) -> dict[str, Any]:
    """Send one command to a live run's control socket (``status``, ``pause``, ``resume``,
    ``abort``, ``answer``) and return its reply: ``microalign ctl`` from Python."""
    from microalign.engine._core.ctl import request

    return request(Path(run_dir), command, timeout_s, **fields)


def read_events(run_dir: str | Path, *, values: bool = True) -> list[dict[str, Any]]:
    """Every event of a run's ``events.jsonl``, in order; ``values=False`` leaves out the (bulky)
    ``value`` events. A line that is not an event raises ``ValueError`` naming the file and line:
    a test should see a damaged record, not step over it."""
    from microalign.engine._record.reader import read_events_strict

    return read_events_strict(Path(run_dir), values=values)


def read_summary(run_dir: str | Path) -> dict[str, Any]:
    """A run's ``summary.json``; ``ValueError`` naming the file if it is missing or not a run's."""
    from microalign.engine._record.reader import read_summary_strict

    return read_summary_strict(Path(run_dir))


_LAZY = {
    "ControlServer": "_core.ctl",
    "RunControl": "_run.control",
    "RunResult": "_run.runner",
    "answer": "_run.control",
    "Runner": "_run.runner",
}
"""The run's own pieces, for a test that drives them directly: a :class:`RunControl` (the pause,
resume and abort state machine), :func:`answer` (its control-socket front end) behind a
:class:`ControlServer` (the socket), a :class:`Runner`."""


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'microalign.engine.testing' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(f"microalign.engine.{module}"), name)
