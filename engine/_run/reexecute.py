"""``microalign replay FOLDER --reexecute``: run a recipe again on recorded frames.

``FOLDER`` is a run record, whose ``frames/`` folder holds every frame it grabbed with the
devices' state, or a frame set made elsewhere (a folder with ``frames/frames.jsonl``, or with
``frames.jsonl`` itself: docs/framesets.md). A plugin (``microalign_replay_devices``) gives the
devices that serve the frames back: a camera returns the recorded frame nearest to the positions
the recipe commands now. For a run record the recipe is the run's own (``recipe.resolved.yaml``)
unless another is given, so an algorithm can be improved on old data, and the new run's outputs
are compared with the old run's, value for value: an unchanged recipe reproduces them exactly. A
frame set made elsewhere has no recipe and no outputs of its own: ``--recipe`` is needed and
nothing is compared. Either way the new run is an ordinary run record, with ``reexecution.json``.

The calibration is chosen so that the frames are measured with their own cameras' calibration
unless the user says otherwise: a ``--set calibration=...`` is used as given; else the set's
own ``calibration.yaml`` (a run record's copy of the calibration it ran with, which always
holds for the run's own recipe) replaces a recipe's shipped default (``calibration: paper``)
or missing one, but not a calibration file the recipe names; else the recipe's. Which one and
why is in ``reexecution.json`` and printed.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from microalign.engine._core.errors import MicroalignError, Problem, RecipeError
from microalign.engine._core.manager import Plugins
from microalign.engine._core.observers import Observers
from microalign.engine._recipe import shipped
from microalign.engine._recipe.check import check
from microalign.engine._recipe.load import apply_override
from microalign.engine._recipe.source import MAX_BYTES, FileRefused, Located, load_file, read_limited
from microalign.engine._record.layout import (
    EVENTS,
    FRAMES_DIR,
    FRAMES_INDEX,
    REEXECUTION,
    RESOLVED_RECIPE,
    SUMMARY,
    frames_index,
    is_run,
)
from microalign.engine._record.reader import load_summary
from microalign.engine._run.control import RunControl
from microalign.engine._run.policy import all_steps
from microalign.engine._run.runner import Runner

__all__ = ["Reexecution", "compare_outputs", "reexecute"]


@dataclass
class Reexecution:
    """What a re-execution did and found."""

    run_dir: Path
    status: str
    differences: list[tuple[str, Any, Any]] = field(default_factory=list)
    """``(path, old, new)`` for every output and step output that changed."""
    compared: int = 0
    """How many values were compared."""
    frames: int = 0
    """Frames the new run was served."""
    max_distance: float = 0.0
    """The largest distance between a state commanded and the recorded state served (um or deg)."""
    error: str | None = None
    of_run: bool = True
    """Whether the frames were a run record's (False: a frame set made elsewhere, nothing to
    compare with)."""
    cameras: dict[str, Any] = field(default_factory=dict)
    """Per camera: ``frames`` served and, per device, the ``largest_distance`` served (the
    files.frames report, docs/framesets.md)."""
    warnings: list[str] = field(default_factory=list)
    """The replaying devices' warnings (frames served farther than half the depth of field)."""
    calibration: str | None = None
    """The calibration file the new run used."""
    calibration_source: str = ""
    """Why that one: a ``--set``, the set's own, the recipe's."""

    @property
    def identical(self) -> bool | None:
        """Whether every output and step output is the same as in the old run (None: a frame
        set made elsewhere has no old run to compare with)."""
        if not self.of_run:
            return None
        return self.status == "succeeded" and not self.differences

    def as_json(self) -> dict[str, Any]:
        return {
            "run_dir": str(self.run_dir),
            "status": self.status,
            "identical": self.identical,
            "compared": self.compared,
            "differences": [{"path": p, "old": o, "new": n} for p, o, n in self.differences],
            "frames": self.frames,
            "max_distance": self.max_distance,
            "cameras": self.cameras,
            "warnings": self.warnings,
            "calibration": self.calibration,
            "calibration_source": self.calibration_source,
            "error": self.error,
        }

    def lines(self, folder: Path) -> list[str]:
        """The re-execution for people: the outcome, the calibration, the frames served per
        camera and how far, then the comparison (the warnings were printed as the run ended)."""
        what = "on its frames" if self.of_run else "on the frame set"
        out = [f"re-executed {folder} {what}: {self.status}; new record: {self.run_dir}"]
        out.append(f"  calibration: {self.calibration or 'none'} ({self.calibration_source})")
        out.append(
            f"  {self.frames} frames served; largest distance to a recorded state: "
            f"{self.max_distance:.6g} (um or deg)"
        )
        for camera, facts in self.cameras.items():
            largest = facts.get("largest_distance") or {}
            far = ", ".join(f"{k} {v['distance']:.3g} {v['unit']}" for k, v in largest.items())
            out.append(
                f"    {camera}: {facts.get('frames', 0)} frames" + (f"; largest: {far}" if far else "")
            )
        if self.error:
            out.append(f"  error: {self.error}")
        if not self.of_run:
            out.append(f"  nothing compared: {folder} is a frame set made elsewhere, not a run record")
        elif self.differences:
            out.append(f"  {len(self.differences)} of {self.compared} values differ:")
            out.extend(f"    {path}: {old!r} -> {new!r}" for path, old, new in self.differences)
        elif self.status == "succeeded":
            out.append(f"  outputs identical ({self.compared} values compared)")
        return out


def _leaves(value: Any, path: str) -> Iterator[tuple[str, Any]]:
    if isinstance(value, Mapping):
        for k, v in value.items():
            yield from _leaves(v, f"{path}.{k}")
    else:
        yield path, value


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return bool(a == b)


def _inside(value: Any, summary: Mapping[str, Any]) -> Any:
    """A path into the summary's own run folder (a file a step wrote there, such as a
    ``calibrate`` step's result), relative to it: two runs' copies of one file compare equal."""
    root = summary.get("run_dir")
    if isinstance(value, str) and isinstance(root, str) and value.startswith(root.rstrip("/") + "/"):
        return ("in the run's folder", value[len(root.rstrip("/")) + 1 :])
    return value


def compare_outputs(
    old: Mapping[str, Any], new: Mapping[str, Any], skip: Iterable[str] = ()
) -> tuple[int, list[tuple[str, Any, Any]]]:
    """Compare two summaries' ``outputs`` and ``steps`` value for value (leaving out the steps
    in ``skip``: a ``confirm``'s outputs say who answered, not what was measured; a path into
    each run's own folder compared relative to it)."""
    differences: list[tuple[str, Any, Any]] = []
    compared = 0
    skipped = tuple(f"steps.{s}." for s in skip)
    for section in ("outputs", "steps"):
        a = dict(_leaves(old.get(section) or {}, section))
        b = dict(_leaves(new.get(section) or {}, section))
        for path in sorted(a.keys() | b.keys()):
            if path.startswith(skipped):
                continue
            compared += 1
            if path not in a or path not in b or not _same(_inside(a[path], old), _inside(b[path], new)):
                differences.append((path, a.get(path, "(absent)"), b.get(path, "(absent)")))
    return compared, differences


def _old_summary(folder: Path) -> dict[str, Any]:
    """The summary of the run record ``folder``, the outputs to compare with; MicroalignError
    saying why if there is none to read."""
    path = folder / SUMMARY
    try:
        data = load_summary(folder)
    except FileNotFoundError:
        raise MicroalignError(
            f"{folder}: no {SUMMARY}: the run did not finish (killed?); nothing to compare with"
        ) from None
    except (OSError, ValueError, RecursionError) as exc:
        raise MicroalignError(f"{path}: cannot be read: {exc}") from None
    if not isinstance(data, dict):
        raise MicroalignError(f"{path}: not a JSON object")
    return data


def _frames_of(folder: Path, recipe: Path | None) -> tuple[Path, dict[str, Any] | None]:
    """The frames folder of ``folder`` and, for a run record, its summary. A folder holding
    neither a run's files nor a frame set is refused saying what is missing, as is a frame set
    made elsewhere given no recipe (it has none of its own)."""
    if not folder.is_dir():
        raise MicroalignError(f"{folder}: no such folder")
    if is_run(folder):
        old = _old_summary(folder)
        if not frames_index(folder).is_file():
            raise MicroalignError(
                f"{folder}: the run kept no frames ({FRAMES_DIR}/{FRAMES_INDEX} is missing: it ran with "
                "--no-frames, or before frames were kept)"
            )
        return (folder / FRAMES_DIR).resolve(), old
    frames_dir = folder / FRAMES_DIR if frames_index(folder).is_file() else folder
    if not (frames_dir / FRAMES_INDEX).is_file():
        raise MicroalignError(
            f"{folder}: neither a run record (no {SUMMARY} or {EVENTS}) nor a frame set "
            f"(no {FRAMES_DIR}/{FRAMES_INDEX}, nor {FRAMES_INDEX})"
        )
    if recipe is None:
        raise MicroalignError(
            f"{folder}: a frame set made elsewhere has no recipe of its own (no {RESOLVED_RECIPE}, "
            "it is not a run record): give the recipe to run on it with --recipe FILE"
        )
    return frames_dir.resolve(), None


def _own_calibration(frames_dir: Path) -> Path | None:
    """The frame set's own ``calibration.yaml``: beside ``frames.jsonl`` (where a run keeps its
    copy) or, for a set made elsewhere in a ``frames/`` folder, beside that folder. Two that
    differ are refused: which one the frames were taken with cannot be told. In a run's record
    the file beside ``frames/`` is something the run made (a ``calibrate`` step's result), not
    what its frames were taken with: only the copy in ``frames/`` counts."""
    places = [frames_dir / "calibration.yaml"]
    if frames_dir.name == FRAMES_DIR and not is_run(frames_dir.parent):
        places.append(frames_dir.parent / "calibration.yaml")
    found = [p for p in places if p.exists()]
    for path in found:  # named, not skipped: a FIFO, a folder, one too big to be a calibration
        try:
            read_limited(path, MAX_BYTES)
        except (OSError, FileRefused) as exc:
            raise MicroalignError(f"{path}: the frame set's calibration cannot be read: {exc}") from None
    if len(found) == 2 and read_limited(found[0], MAX_BYTES) != read_limited(found[1], MAX_BYTES):
        raise MicroalignError(
            f"{frames_dir}: the frame set has two calibration files that differ, {found[0]} and {found[1]}: "
            "keep the one the frames were taken with"
        )
    return found[0] if found else None


def _choose_calibration(src: Located, frames_dir: Path, own_recipe: bool) -> str:
    """Set the recipe's calibration by precedence (module docstring); return why it is the one."""
    given = src.data.get("calibration")
    if ("calibration",) in src.overrides:
        return f"--set {src.overrides[('calibration',)]}"
    own = _own_calibration(frames_dir)
    if own is None:
        return (
            f"the recipe's `{given}`; the frame set has none of its own" if given else "the recipe has none"
        )
    if not own_recipe and isinstance(given, str) and not shipped.is_name(given):
        return (
            f"the recipe's `{given}`; the frame set's own {own.name} is not used: the recipe names its file"
        )
    src.data["calibration"] = str(own)
    if own_recipe:
        why = "the run's own copy"
    elif given:
        why = f"the frame set's own; the recipe's `{given}` is a shipped default"
    else:
        why = "the frame set's own; the recipe names none"
    src.overrides[("calibration",)] = f"calibration={own} ({why})"
    return why


def _device_reports(summary: Mapping[str, Any]) -> tuple[dict[str, Any], list[str]]:
    """Per camera, what the replaying devices reported of the frames they served, and their
    warnings (``summary.json``'s ``device_reports``)."""
    cameras: dict[str, Any] = {}
    warnings: list[str] = []
    for report in (summary.get("device_reports") or {}).values():
        if not isinstance(report, Mapping):
            continue
        cameras.update(report.get("cameras") or {})
        warnings.extend(str(w) for w in report.get("warnings") or ())
    return cameras, warnings


def _name_the_devices(exc: RecipeError, devices: Mapping[str, Any], frames_dir: Path) -> RecipeError:
    """A step naming a device the frames do not have: say which devices replaced the recipe's."""
    if not any("no device named" in p.message for p in exc.problems):
        return exc
    uses = {n: str(d.get("use")) if isinstance(d, Mapping) else "" for n, d in devices.items()}
    cameras = ", ".join(sorted(n for n, u in uses.items() if u.endswith(".camera"))) or "none"
    moving = ", ".join(sorted(n for n, u in uses.items() if not u.endswith((".camera", ".frames")))) or "none"
    note = Problem(
        str(frames_dir / FRAMES_INDEX),
        1,
        1,
        f"the recipe's devices are replaced by the frame set's: the cameras {cameras} (its frames' `camera`) "
        f"and {moving} (the devices in its frames' `state`); a device a step names must be one of them",
    )
    return RecipeError.many([*exc.problems, note])


def reexecute(
    run_dir: Path,
    plugins: Plugins,
    *,
    recipe: Path | None = None,
    sets: Iterable[str] = (),
    logs_dir: Path | None = None,
    options: Mapping[str, Mapping[str, Any]] | None = None,
    observers: Observers | None = None,
) -> Reexecution:
    """Run ``recipe`` (default: the run's own) on the frames of ``run_dir`` (a run record or a
    frame set made elsewhere) and compare with the old run, if there is one."""
    frames_dir, old = _frames_of(run_dir, recipe)
    source = shipped.resolve_recipe(recipe) if recipe else run_dir / RESOLVED_RECIPE
    src = load_file(source, lenient=True)
    devices = plugins.pm.hook.microalign_replay_devices(frames_dir=frames_dir)
    if devices is None:
        raise MicroalignError("no plugin replays recorded frames (microalign_replay_devices)")
    if not isinstance(src.data, dict):
        raise MicroalignError(f"{source}: not a recipe")
    src.data["devices"] = devices
    src.overrides[("devices",)] = f"the devices replaying {frames_dir}"
    for text in sets:  # after the devices are replaced: --set devices.replay_frames.with... holds
        apply_override(src, text)
    why = _choose_calibration(src, frames_dir, own_recipe=recipe is None)
    if src.data.pop("watch", None) is not None:  # recorded frames do not fault: nothing to watch
        src.overrides[("watch",)] = "no watch: the recorded frames do not fault"
    original = Path(str((old or {}).get("recipe_file", "")))
    recipe_dir = source.resolve().parent if recipe else original.parent if original.is_file() else run_dir
    try:
        compiled = check(src, plugins.registry, recipe_dir)
    except RecipeError as exc:
        raise _name_the_devices(exc, devices, frames_dir) from None
    if compiled.calibration is not None:  # a broken file is refused before any device opens
        plugins.pm.hook.microalign_check_calibration(path=compiled.calibration)
    runner = Runner(
        compiled,
        observers or Observers(plugins.pm),
        dry_run=False,
        logs_dir=logs_dir
        or (run_dir.parent if old is not None else Path(os.environ.get("MICROALIGN_LOGS", "logs"))),
        options=options,
        recipe_dir=recipe_dir,
        control=RunControl(assume_yes=True, yes_by="replay"),  # nothing moves: confirm says yes
    )
    result = runner.run()
    new = result.summary
    differences: list[tuple[str, Any, Any]]
    compared, differences = 0, []  # a frame set made elsewhere: nothing to compare with
    if old is not None:
        asking = {s.id for s in all_steps(compiled.steps) if s.kind.asks_operator}
        compared, differences = compare_outputs(old, new, skip=asking)
    cameras, warnings = _device_reports(new)
    frames = sum(int(c.get("frames", 0)) for c in cameras.values())
    worst = max(
        (float(d["distance"]) for c in cameras.values() for d in (c.get("largest_distance") or {}).values()),
        default=0.0,
    )
    outcome = Reexecution(
        result.run_dir,
        result.status,
        differences,
        compared,
        frames,
        worst,
        (new.get("error") or {}).get("message"),
        of_run=old is not None,
        cameras=cameras,
        warnings=warnings,
        calibration=None if compiled.calibration is None else str(compiled.calibration),
        calibration_source=why,
    )
    report = outcome.as_json() | {"replay_of": str(run_dir.resolve()), "recipe": str(source)}
    (result.run_dir / REEXECUTION).write_text(json.dumps(report, indent=2, default=str) + "\n")
    return outcome
