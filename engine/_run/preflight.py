"""Pre-flight: a recipe run on the simulated bench first, every commanded move checked.

Before a real run opens anything, ``microalign run`` (and ``validate --deep``) runs the recipe
as a dry run, on each device's fake, with the limits of the *real* devices (as their drivers
know them before opening: ``limits_um()`` / ``limits_deg()`` of the unopened driver). Every move
a step commands, data-dependent ones included (a platform turn computed from measured poses),
is checked against them before the fake moves; the first violation names the step, the device,
the value and the limit. Nothing real is opened or moved. The same moves are the *plan* that
``run --plan`` prints.

The simulated bench is not the sample: the real run's measured values will differ a little,
and the real run checks every move again before it is sent.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from microalign.engine._core.clock import RealClock
from microalign.engine._core.context import DeviceContext
from microalign.engine._core.events import RecordOptions
from microalign.engine._core.kinds import moving_kind_of_type
from microalign.engine._core.manager import Plugins
from microalign.engine._core.observers import Observers
from microalign.engine._recipe.compiled import Compiled
from microalign.engine._run.runner import Runner

__all__ = ["Preflight", "needs_preflight", "preflight", "real_limits"]


@dataclass
class Preflight:
    """What the pre-flight found."""

    plan: list[dict[str, Any]] = field(default_factory=list)
    """Every move commanded on the simulated bench, in order."""
    violation: str | None = None
    """The first move outside a limit, or None."""
    problem: str | None = None
    """The simulated run failed for another reason: the moves after it are unchecked."""
    notes: list[str] = field(default_factory=list)
    """Devices whose limits could not be known before opening."""
    limits: dict[str, Any] = field(default_factory=dict)
    asked: list[int] = field(default_factory=list)
    """Where the steps that ask the operator ran (their seqs): ``confirm`` shows the moves
    between one and the next."""


def needs_preflight(compiled: Compiled) -> bool:
    """Whether the recipe's real devices include hardware that moves (not simulated)."""
    return any(
        moving_kind_of_type(d.kind) is not None and not d.kind.simulated
        for d in compiled.devices["real"].values()
    )


def real_limits(compiled: Compiled, recipe_dir: Path) -> tuple[dict[str, Any], list[str]]:
    """The limits of each real moving device, from its unopened driver; notes for the others."""
    limits: dict[str, Any] = {}
    notes: list[str] = []
    for name, spec in compiled.devices["real"].items():
        moving = moving_kind_of_type(spec.kind)
        if moving is None or spec.kind.simulated:
            continue
        try:
            dev = spec.kind.cls(spec.params, DeviceContext(name, {}, RealClock(), recipe_dir))
            value = moving.limits(dev)
        except Exception as exc:  # a driver that needs its device to know: checked when it opens
            notes.append(f"{name} ({spec.kind.name}): limits known only once it is open ({exc})")
            continue
        if value is None:
            notes.append(f"{name} ({spec.kind.name}): limits known only once it is open")
            continue
        limits[name] = value
    return limits, notes


def preflight(
    compiled: Compiled, plugins: Plugins, recipe_dir: Path, scratch: Path | None = None
) -> Preflight:
    """Dry-run ``compiled`` on its fakes with the real devices' limits checked on every move.

    Its throw-away record goes in ``scratch`` (the run's logs folder; the system's temporary
    folder without one) as ``.preflight-PID-*``, removed at the end; one left by a process that
    was killed is removed by the next pre-flight there."""
    limits, notes = real_limits(compiled, recipe_dir)
    report = Preflight(notes=notes, limits=limits)
    if scratch is not None:
        scratch.mkdir(parents=True, exist_ok=True)
        _remove_orphans(scratch)
    with tempfile.TemporaryDirectory(prefix=f".preflight-{os.getpid()}-", dir=scratch) as tmp:
        runner = Runner(
            compiled,
            Observers(plugins.pm, on_error=lambda msg: None),
            dry_run=True,
            logs_dir=Path(tmp),
            record=RecordOptions(frames=False),
            scratch=True,
            recipe_dir=recipe_dir,
            limits=limits,
        )
        result = runner.run()
    report.plan = runner.plan
    report.asked = runner.asked
    error = result.summary.get("error") or {}
    if result.status != "succeeded":
        if error.get("kind") == "LimitError":
            report.violation = str(error.get("message"))
        else:
            report.problem = str(error.get("message") or result.status)
    return report


def _remove_orphans(scratch: Path) -> None:
    """Remove the pre-flight folders of processes that no longer run (killed mid pre-flight)."""
    for folder in scratch.glob(".preflight-*-*"):
        pid = folder.name.split("-")[1]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            shutil.rmtree(folder, ignore_errors=True)
        except PermissionError:  # another user's live process
            continue


def format_plan(plan: list[dict[str, Any]]) -> str:
    """The moves as a table: step, device, command, target."""
    if not plan:
        return "plan: no moves"
    rows = [(str(m["step"]), str(m["device"]), str(m["command"]), _target(m["target"])) for m in plan]
    widths = [max(len(r[i]) for r in [*rows, ("step", "device", "command", "target")]) for i in range(3)]
    lines = [
        f"plan: {len(plan)} moves",
        "  "
        + "  ".join(h.ljust(w) for h, w in zip(("step", "device", "command"), widths, strict=True))
        + "  target",
    ]
    for r in rows:
        lines.append("  " + "  ".join(c.ljust(w) for c, w in zip(r[:3], widths, strict=True)) + "  " + r[3])
    return "\n".join(lines)


def _target(value: Any) -> str:
    if isinstance(value, list):
        return "[" + ", ".join(f"{v:.4g}" for v in value) + "]"
    return f"{value:.4g}" if isinstance(value, float) else str(value)
