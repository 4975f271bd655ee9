"""The plugin module the entry point names: it registers the example's step and device types,
and with ``run --sharpness-csv`` (``options.py``) tables their results.

Only hook functions belong here. The engine imports this module at every start, so it imports
nothing heavy: numpy is imported when the step runs.
"""

from __future__ import annotations

from collections.abc import Callable

from microalign.engine import DeviceType, RunInfo, StepInfo, StepResult, StepType, hookimpl

from microalign_example import options
from microalign_example.light import RingLight
from microalign_example.sharpness import sharpness

CSV_COLUMNS = ("tenengrad", "normalized_variance", "mean_grey", "light_pct")


@hookimpl
def microalign_register_steps(register: Callable[[StepType], None]) -> None:
    """Register the example.sharpness step type."""
    register(sharpness)


@hookimpl
def microalign_register_devices(register: Callable[[DeviceType | type], None]) -> None:
    """Register the example.ring_light device type."""
    register(RingLight)


@hookimpl
def microalign_step_finished(run: RunInfo, step: StepInfo, result: StepResult) -> None:
    """With ``run --sharpness-csv``: a line of ``sharpness.csv`` per example.sharpness step."""
    wanted = run.options.get(options.NAME, {}).get("sharpness_csv", False)
    if not wanted or run.scratch or step.use != "example.sharpness" or result.status != "ok":
        return
    cells = ["" if result.outputs[c] is None else repr(result.outputs[c]) for c in CSV_COLUMNS]
    table = run.run_dir / "sharpness.csv"
    header = "" if table.exists() else ",".join(("step", *CSV_COLUMNS)) + "\n"
    with table.open("a", encoding="utf-8") as f:
        f.write(header + ",".join([step.id, *cells]) + "\n")
