"""Render speed of the simulated bench at the default image size (1280 x 960, 8 bits, noise on).

A focus sweep renders tens of frames, so the figure is the median time of one ``grab()`` over
frames focused on the sphere's equator, on the hole and on the tube, in both cameras, after one
warm-up pass (the per-geometry caches are filled once per pose, as in a real sweep).
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

from microalign.devices.sim.params import BenchParams
from microalign.devices.sim.plugins import SimBench, SimCamera, SimFocusStage
from microalign.engine import DeviceContext, FakeClock


def bench_render(rounds: int = 4) -> dict[str, float]:
    """``{"render_ms_per_frame": median ms of one grab at the default size}``."""
    devices: dict[str, object] = {}
    clock = FakeClock()
    bench = SimBench(BenchParams(), DeviceContext("bench", devices, clock, Path(".")))
    devices["bench"] = bench
    cams, stages, focus = {}, {}, {}
    for c in ("L", "R"):
        cams[c] = SimCamera(
            SimCamera.device_type.params(camera=c), DeviceContext(f"cam_{c}", devices, clock, Path("."))
        )
        stages[c] = SimFocusStage(
            SimFocusStage.device_type.params(camera=c), DeviceContext(f"focus_{c}", devices, clock, Path("."))
        )
        t = bench.truth()["cameras"][c]
        focus[c] = (t["focus_equator_um"] + 0.5, t["focus_hole_um"] - 2.0, t["focus_tube_tip_um"] + 20.0)
    times: list[float] = []
    for r in range(rounds + 1):
        for c in ("L", "R"):
            for f in focus[c]:
                stages[c].move_to(f + 0.1 * r)
                t0 = time.perf_counter()
                cams[c].grab()
                if r:  # round 0 warms the caches
                    times.append(time.perf_counter() - t0)
    return {"render_ms_per_frame": round(1e3 * statistics.median(times), 2)}


if __name__ == "__main__":
    print(bench_render())
