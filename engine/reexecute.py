"""``microalign replay RUN_DIR --reexecute``: run a recipe again on a run's recorded frames.

The run's ``frames/`` folder holds every frame it grabbed with the devices' state; a plugin
(``microalign_replay_devices``) gives the devices that serve them back: a camera returns the
recorded frame nearest to the positions the recipe commands now. The recipe is the run's own
(``recipe.resolved.yaml``) unless another is given, so an algorithm can be improved on old data;
the new run is an ordinary run record. Its outputs are compared with the old run's, value for
value: an unchanged recipe reproduces them exactly.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from microalign.engine.check import check
from microalign.engine.control import RunControl
from microalign.engine.errors import MicroalignError
from microalign.engine.load import apply_override
from microalign.engine.observe import Observers
from microalign.engine.plugins import Plugins
from microalign.engine.run import RecordingOptions
from microalign.engine.run_policy import all_steps
from microalign.engine.runner import Runner
from microalign.engine.source import load_file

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

    @property
    def identical(self) -> bool:
        """Whether every output and step output is the same as in the old run."""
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
            "error": self.error,
        }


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


def compare_outputs(
    old: Mapping[str, Any], new: Mapping[str, Any], skip: Iterable[str] = ()
) -> tuple[int, list[tuple[str, Any, Any]]]:
    """Compare two summaries' ``outputs`` and ``steps`` value for value (leaving out the steps
    in ``skip``: a ``confirm``'s outputs say who answered, not what was measured)."""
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
            if path not in a or path not in b or not _same(a[path], b[path]):
                differences.append((path, a.get(path, "(absent)"), b.get(path, "(absent)")))
    return compared, differences


def _read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise MicroalignError(f"{path.parent}: no {path.name}: {what}") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise MicroalignError(f"{path}: cannot be read: {exc}") from None
    if not isinstance(data, dict):
        raise MicroalignError(f"{path}: not a JSON object")
    return data


def _served(frames_jsonl: Path) -> tuple[int, float]:
    count, worst = 0, 0.0
    if not frames_jsonl.is_file():
        return 0, 0.0
    for line in frames_jsonl.read_text(encoding="utf-8").splitlines():
        try:
            meta = json.loads(line).get("meta", {})
        except (json.JSONDecodeError, AttributeError):
            continue
        count += 1
        distance = meta.get("replay_max_distance", 0.0)
        if isinstance(distance, int | float):
            worst = max(worst, float(distance))
    return count, worst


def reexecute(
    run_dir: Path,
    plugins: Plugins,
    *,
    recipe: Path | None = None,
    sets: Iterable[str] = (),
    logs_dir: Path | None = None,
    recording: RecordingOptions | None = None,
    observers: Observers | None = None,
) -> Reexecution:
    """Run ``recipe`` (default: the run's own) on ``run_dir``'s recorded frames and compare."""
    old = _read_json(run_dir / "summary.json", "the run did not finish (killed?); nothing to compare with")
    frames_dir = (run_dir / "frames").resolve()
    if not (frames_dir / "frames.jsonl").is_file():
        raise MicroalignError(
            f"{run_dir}: the run kept no frames (frames/frames.jsonl is missing: it ran with --no-frames, "
            "or before frames were kept)"
        )
    source = recipe or run_dir / "recipe.resolved.yaml"
    src = load_file(source, lenient=True)
    for text in sets:
        apply_override(src, text)
    devices = plugins.pm.hook.microalign_replay_devices(frames_dir=frames_dir)
    if devices is None:
        raise MicroalignError("no plugin replays recorded frames (microalign_replay_devices)")
    if not isinstance(src.data, dict):
        raise MicroalignError(f"{source}: not a recipe")
    src.data["devices"] = devices
    src.overrides[("devices",)] = f"the devices replaying {frames_dir}"
    if (frames_dir / "calibration.yaml").is_file():
        src.data["calibration"] = str(frames_dir / "calibration.yaml")
        src.overrides[("calibration",)] = "the run's calibration"
    if src.data.pop("watch", None) is not None:  # recorded frames do not fault: nothing to watch
        src.overrides[("watch",)] = "no watch: the recorded frames do not fault"
    original = Path(str(old.get("recipe_file", "")))
    recipe_dir = recipe.resolve().parent if recipe else original.parent if original.is_file() else run_dir
    compiled = check(src, plugins.registry, recipe_dir)
    runner = Runner(
        compiled,
        observers or Observers(plugins.pm),
        dry_run=False,
        logs_dir=logs_dir or run_dir.parent,
        recording=recording or RecordingOptions(),
        recipe_dir=recipe_dir,
        control=RunControl(assume_yes=True, yes_by="replay"),  # nothing moves: confirm says yes
    )
    result = runner.run()
    new = result.summary
    asking = {s.id for s in all_steps(compiled.steps) if s.kind.asks_operator}
    compared, differences = compare_outputs(old, new, skip=asking)
    frames, worst = _served(result.run_dir / "frames" / "frames.jsonl")
    error = (new.get("error") or {}).get("message")
    outcome = Reexecution(result.run_dir, result.status, differences, compared, frames, worst, error)
    report = outcome.as_json() | {"replay_of": str(run_dir.resolve()), "recipe": str(source)}
    (result.run_dir / "reexecution.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
    return outcome
