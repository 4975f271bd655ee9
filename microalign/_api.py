"""``microalign.run`` and ``microalign.load``: the command line's ``run`` and ``validate`` as
Python calls, on the engine's public names only (:mod:`microalign.engine` and
:mod:`microalign.engine.testing`).

The engine is imported when a function is called, not when this module is: ``import microalign``
stays as light as ``microalign --help``.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from microalign.engine import Clock, Compiled, Plugins
    from microalign.engine.testing import Runner

__all__ = ["LoadedRecipe", "RunResult", "load", "run"]

Overrides = Mapping[str, Any] | Iterable[str] | None
"""``set=``: ``{"vars.seed": 3}`` (values as Python data), or ``["vars.seed=3"]`` (``--set``
texts, the value parsed as YAML)."""


@dataclass(frozen=True)
class RunResult:
    """How a run ended: what ``microalign run --json`` prints, from the run's ``summary.json``."""

    status: str
    """``succeeded``, ``failed`` or ``aborted``."""
    outputs: dict[str, Any]
    """The recipe's ``outputs:``, evaluated at the end of the run."""
    steps: dict[str, Any]
    """Each step's outputs, by step id."""
    run_dir: Path
    """The run's record: ``events.jsonl``, ``summary.json``, ``run.rrd``, ``frames/``."""
    truth: dict[str, Any] | None = None
    """The simulated bench's ground truth (dry runs only), to judge the outputs against."""
    error: dict[str, Any] | None = None
    """Why the run did not succeed: the failing step, its error's kind and message."""
    record_error: str | None = None
    """Set when the record on disk is incomplete (a full disk): the result itself is whole."""
    summary: dict[str, Any] = field(default_factory=dict, repr=False)
    """All of ``summary.json``."""

    @property
    def ok(self) -> bool:
        """Whether the run succeeded."""
        return self.status == "succeeded"

    def events(self, *, values: bool = True) -> list[dict[str, Any]]:
        """The run's ``events.jsonl``, in order; ``values=False`` leaves out the logged values."""
        from microalign.engine.testing import read_events

        return read_events(self.run_dir, values=values)


@dataclass(frozen=True)
class LoadedRecipe:
    """A recipe that checks: what ``microalign validate`` says of it, and the compiled recipe."""

    name: str
    path: Path
    """The recipe file (a shipped recipe's is inside the installed package)."""
    steps: dict[str, str]
    """Step id -> step type (``repeat`` for a loop), nested steps included."""
    devices: dict[str, str | None]
    """Device name -> the type a real run opens (None: a device only dry runs have)."""
    fakes: dict[str, str]
    """Device name -> the type a dry run opens instead."""
    outputs: tuple[str, ...]
    """The names of the recipe's ``outputs:``."""
    calibration: Path | None
    """The calibration file the recipe names, checked."""
    compiled: Compiled = field(repr=False)
    """The checked, compiled recipe the runner runs (:class:`microalign.engine.Compiled`)."""


def load(
    recipe: str | os.PathLike[str], *, set: Overrides = None, plugins: Sequence[str] = ()
) -> LoadedRecipe:
    """Check ``recipe`` (a file, or a shipped recipe's name) with the ``set`` overrides applied,
    as ``microalign validate`` does: its devices, steps, references and calibration file. Opens
    no device. ``plugins`` are plugin modules to load beside the built-in and installed ones
    (``microalign -p MODULE``).

    Raises :class:`~microalign.engine.RecipeError` with every problem found: ``str(exc)`` is one
    ``FILE:LINE:COL: message`` line each, ``exc.problems`` the same as data.
    """
    loaded = _plugins(plugins, ())
    compiled = _compile(recipe, set, loaded)
    spec = compiled.recipe.devices
    return LoadedRecipe(
        name=compiled.recipe.name,
        path=Path(compiled.source.file),
        steps=dict(compiled.ids),
        devices={name: d.use for name, d in spec.items()},
        fakes={name: d.kind.name for name, d in compiled.devices["fake"].items()},
        outputs=tuple(compiled.outputs),
        calibration=compiled.calibration,
        compiled=compiled,
    )


def run(
    recipe: str | os.PathLike[str],
    *,
    dry_run: bool = False,
    set: Overrides = None,
    logs: str | os.PathLike[str] | None = None,
    observers: Iterable[object] = (),
    plugins: Sequence[str] = (),
    options: Mapping[str, Mapping[str, Any]] | None = None,
    emulate: bool = False,
    preflight: bool = True,
    clock: Clock | None = None,
) -> RunResult:
    """Run ``recipe`` (a file, or a shipped recipe's name) once, as ``microalign run`` does, and
    return how it ended.

    - ``dry_run=True`` runs on the simulated bench (each device's ``fake:``); the default is a
      real run, on the hardware the recipe's ``use:`` names. ``emulate=True`` is ``--emulate``:
      a dry run whose serial devices use their real drivers on emulators.
    - ``set``: overrides, ``{"vars.seed": 3}`` or ``["vars.seed=3"]`` (``--set``).
    - ``logs``: where the run's record goes (default ``$MICROALIGN_LOGS``, else ``./logs``).
    - ``observers``: objects (or modules) with hook implementations marked
      :func:`microalign.hookimpl` (``microalign_step_finished``, ``microalign_value_logged``,
      ...), registered for this run only: they see the run live.
    - ``options``: the plugins' run options by group, as ``microalign run``'s option groups give
      them; ``{}`` (the default) is every option's default, so the Rerun recording is written;
      ``{"recorder": {"rrd": False}}`` is ``--no-rrd``.
    - ``preflight``: a real run of moving hardware is first dry-run on the simulated bench with
      the real devices' limits checked, and refused if a move breaks one (``--no-preflight``:
      False).
    - ``clock``: the run's clock; a real one by default (a test passes a FakeClock).

    A run that fails or is aborted returns its result (``result.status``, ``result.error``). A
    recipe that does not check raises :class:`~microalign.engine.RecipeError`; a bad plugin or
    observer :class:`~microalign.engine.PluginError`; a run refused before it starts (its record
    cannot be made, a pre-flight violation) :class:`~microalign.engine.MicroalignError`.
    """
    from microalign.engine import RealClock, resolve_recipe
    from microalign.engine.testing import make_runner

    loaded = _plugins(plugins, tuple(observers))
    logs_dir = Path(logs) if logs is not None else Path(os.environ.get("MICROALIGN_LOGS", "logs"))
    dry = dry_run or emulate
    runner = make_runner(
        resolve_recipe(os.fspath(recipe)),
        _texts(set),
        plugins=loaded,
        logs_dir=logs_dir,
        dry_run=dry,
        clock=clock if clock is not None else RealClock(),
        options={} if options is None else options,
        emulate=emulate,
    )
    _check_calibration(runner.compiled, loaded)  # a broken file is refused before any device opens
    if preflight and not dry:
        _preflight(runner, loaded, logs_dir)
    result = runner.run()
    s = result.summary
    return RunResult(
        status=str(s.get("status", result.status)),
        outputs=dict(s.get("outputs") or {}),
        steps=dict(s.get("steps") or {}),
        run_dir=Path(result.run_dir),
        truth=s.get("truth"),
        error=s.get("error"),
        record_error=s.get("record_error"),
        summary=s,
    )


def _plugins(names: Sequence[str], observers: tuple[object, ...]) -> Plugins:
    """The plugins (built-in, installed, ``names``) with ``observers`` registered beside them."""
    import pluggy

    from microalign.engine import PluginError, load_plugins

    if isinstance(names, str):
        names = [names]
    loaded = load_plugins(names)
    for i, observer in enumerate(observers):
        label = f"observer {i} ({type(observer).__name__})"
        try:
            loaded.pm.register(observer, name=f"microalign.run.observer-{i}")
        except (ValueError, pluggy.PluginValidationError) as exc:
            raise PluginError(f"{label}: {exc}") from None
        if not loaded.pm.get_hookcallers(observer):
            raise PluginError(
                f"{label} implements no hook: mark its methods @microalign.hookimpl and name them "
                "after a hook (microalign_step_finished, microalign_value_logged, ...; "
                "microalign.engine.hookspecs lists them)"
            )
    try:
        loaded.pm.check_pending()
    except pluggy.PluginValidationError as exc:
        raise PluginError(f"an observer implements an unknown hook: {exc}") from None
    return loaded


def _compile(recipe: str | os.PathLike[str], overrides: Overrides, loaded: Plugins) -> Compiled:
    """``recipe`` resolved (a file, else a shipped name), loaded with the overrides, checked, and
    its calibration file checked by the plugin that reads it."""
    from microalign.engine import load_recipe, resolve_recipe

    compiled = load_recipe(resolve_recipe(os.fspath(recipe)), loaded.registry, _texts(overrides))
    _check_calibration(compiled, loaded)
    return compiled


def _check_calibration(compiled: Compiled, loaded: Plugins) -> None:
    if compiled.calibration is not None:
        loaded.pm.hook.microalign_check_calibration(path=compiled.calibration)


def _texts(overrides: Overrides) -> list[str]:
    """``set=`` as ``--set`` texts: a mapping's values written as JSON (which YAML reads back as
    the same data), a list's texts as they are."""
    if overrides is None:
        return []
    if isinstance(overrides, str):
        return [overrides]
    if isinstance(overrides, Mapping):
        return [f"{path}={_value(path, value)}" for path, value in overrides.items()]
    texts = list(overrides)
    for text in texts:
        if not isinstance(text, str):
            raise TypeError(f"set=: {text!r} is not a 'PATH=VALUE' text; a mapping takes values as data")
    return texts


def _value(path: object, value: Any) -> str:
    if not isinstance(path, str):
        raise TypeError(f"set=: the key {path!r} is not a dotted path such as 'vars.seed'")

    def other(obj: Any) -> Any:
        if isinstance(obj, os.PathLike):
            return os.fspath(obj)
        if isinstance(obj, tuple):
            return list(obj)
        raise TypeError(
            f"set={{{path!r}: ...}}: {obj!r} is not a number, string, bool, None, list or mapping"
        )

    return json.dumps(value, default=other, allow_nan=False)


def _preflight(runner: Runner, loaded: Plugins, logs_dir: Path) -> None:
    """A real run's pre-flight, as ``microalign run`` makes it: the run is refused if a move on
    the simulated bench breaks a real device's limit; the run then checks those limits on every
    move and shows the simulated plan at its ``confirm`` steps. What could not be checked is
    said as a warning."""
    from microalign.engine import MicroalignError, needs_preflight, preflight

    compiled = runner.compiled
    if not needs_preflight(compiled):
        return
    missing = [n for n, s in compiled.recipe.devices.items() if s.use and n not in compiled.devices["fake"]]
    if missing:
        warnings.warn(
            f"pre-flight skipped: device(s) {', '.join(map(repr, missing))} have no 'fake:'",
            RuntimeWarning,
            stacklevel=3,
        )
        return
    report = preflight(compiled, loaded, runner.recipe_dir, logs_dir)
    if report.violation:
        raise MicroalignError(
            f"pre-flight on the simulated bench: {report.violation}. No device was opened "
            "(preflight=False skips this check)"
        )
    for note in report.notes:
        warnings.warn(f"pre-flight: {note}", RuntimeWarning, stacklevel=3)
    if report.problem:
        warnings.warn(
            f"pre-flight: the dry run failed ({report.problem}); the moves after it are unchecked",
            RuntimeWarning,
            stacklevel=3,
        )
    runner.limits = dict(report.limits)
    runner.plan_ahead = (report.plan, report.asked)
