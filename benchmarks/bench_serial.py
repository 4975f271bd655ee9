"""The serial drivers against their emulators, over real pseudo-terminals.

``mp285_position_read_ms`` / ``zaber_position_read_ms``: median time of one position read
(``c``, 13 bytes back; ``get pos``, one line) through the real driver and a pty, 300 reads.
``emulated_align_s``: one whole ``microalign run recipes/align_tube_to_hole.hardware.yaml
--emulate`` in a fresh process (every move through the MP-285 and Zaber drivers), median of 3,
and ``emulated_vs_dryrun_ratio`` its time over ``--dry-run`` of the same recipe, run alternately
in the same loop. ``emulated_align_true_deg``: the bench's true angle left between hole and tube.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

from bench_scratch import scratch

ROOT = Path(__file__).resolve().parent.parent
HARDWARE = ROOT / "recipes" / "align_tube_to_hole.hardware.yaml"


def _reads(read: object, n: int = 300) -> float:
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        read()  # type: ignore[operator]
        times.append(time.perf_counter() - t0)
    return round(statistics.median(times) * 1000, 4)


def bench_position_reads() -> dict[str, float]:
    from microalign.devices.serial.emulators.mp285 import MP285Emulator
    from microalign.devices.serial.emulators.zaber import ZaberEmulator
    from microalign.devices.serial.mp285 import MP285, MP285Params
    from microalign.devices.serial.zaber import ZaberFocusStage, ZaberFocusStageParams
    from microalign.devices.sim.params import BenchParams
    from microalign.devices.sim.plugins import (
        SimBench,
        SimFocusStage,
        SimFocusStageParams,
        SimManipulator,
        SimManipulatorParams,
    )
    from microalign.engine import DeviceContext, RealClock

    devices: dict[str, object] = {}

    def ctx(name: str) -> DeviceContext:
        return DeviceContext(name, devices, RealClock(), ROOT)

    devices["bench"] = SimBench(BenchParams(), ctx("bench"))
    mp285_emu = MP285Emulator(SimManipulator(SimManipulatorParams(), ctx("sim_m"))).start()
    zaber_emu = ZaberEmulator()
    zaber_emu.add_focus_stage(1, SimFocusStage(SimFocusStageParams(camera="L"), ctx("sim_f")))
    zaber_emu.start()
    mp285 = MP285(MP285Params(port=mp285_emu.path), ctx("manipulator"))
    focus = ZaberFocusStage(ZaberFocusStageParams(port=zaber_emu.path, limits_um=(-5000, 5000)), ctx("focus"))
    try:
        mp285.open()
        focus.open()
        return {
            "mp285_position_read_ms": _reads(mp285.position_um),
            "zaber_position_read_ms": _reads(focus.position_um),
        }
    finally:
        for dev in (mp285, focus):
            dev.stop()
            dev.close()
        mp285_emu.close()
        zaber_emu.close()


def bench_emulated_run(rounds: int = 3) -> dict[str, float]:
    exe = Path(sys.executable).parent / "microalign"
    logs = scratch("microalign-bench-emulate-")
    times: dict[str, list[float]] = {"--emulate": [], "--dry-run": []}
    truth = 0.0
    for _ in range(rounds):
        for mode in times:
            t0 = time.perf_counter()
            out = subprocess.run(
                [str(exe), "run", str(HARDWARE), mode, "--logs", str(logs), "--json"],
                check=True,
                capture_output=True,
                text=True,
            )
            times[mode].append(time.perf_counter() - t0)
            if mode == "--emulate":
                truth = max(truth, json.loads(out.stdout)["truth"]["hole_tube_angle_deg"])
    emulated, dry = (statistics.median(times[m]) for m in ("--emulate", "--dry-run"))
    return {
        "emulated_align_s": round(emulated, 3),
        "emulated_vs_dryrun_ratio": round(emulated / dry, 3),
        "emulated_align_true_deg": round(truth, 5),
    }
