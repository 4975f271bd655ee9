"""Test-side tools for the simulated bench: devices built directly (no recipe) and maths (an
erf, projections from the truth's calibration, fits) written independently of the renderer."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from microalign.devices.sim.plugins import (
    SimBench,
    SimCamera,
    SimFocusStage,
    SimManipulator,
    SimPlatform,
)
from microalign.engine._core.clock import FakeClock
from microalign.engine._core.context import DeviceContext


@dataclass
class Rig:
    """A bench with both cameras, their focus stages, the manipulator and the platform."""

    bench: SimBench
    cams: dict[str, SimCamera]
    focus: dict[str, SimFocusStage]
    manipulator: SimManipulator
    platform: SimPlatform
    clock: FakeClock
    devices: dict[str, object] = field(default_factory=dict)

    def truth(self) -> dict[str, Any]:
        return self.bench.truth()

    def grab_at(self, camera: str, focus_um: float) -> np.ndarray:
        self.focus[camera].move_to(focus_um)
        return self.cams[camera].grab().image


def build_rig(bench: dict[str, Any] | None = None, **device_params: dict[str, Any]) -> Rig:
    """Construct every sim device the way the engine does: ``cls(params, ctx)`` in order."""
    devices: dict[str, object] = {}
    clock = FakeClock()

    def make(cls: type, name: str, **params: Any) -> Any:
        ctx = DeviceContext(name, devices, clock, Path("."))
        dev = cls(cls.device_type.params(**params), ctx)
        dev.open()
        devices[name] = dev
        return dev

    b = make(SimBench, "bench", **(bench or {}))
    cams = {c: make(SimCamera, f"cam_{c}", camera=c, **device_params.get("camera", {})) for c in ("L", "R")}
    focus = {
        c: make(SimFocusStage, f"focus_{c}", camera=c, **device_params.get("focus", {})) for c in ("L", "R")
    }
    man = make(SimManipulator, "manipulator", **device_params.get("manipulator", {}))
    plat = make(SimPlatform, "platform", **device_params.get("platform", {}))
    return Rig(b, cams, focus, man, plat, clock, devices)


QUIET = {"sensor": {"noise": False, "bit_depth": 16}}
"""Bench parameters for noise-free, finely quantised frames."""
PLAIN_HOLE = {"rim_contrast": 0.55, "bottom_contrast": 0.0, "wall_contrast": 0.0, "interior_gain": 0.0}
"""Hole parameters leaving only the rim line."""


def erfc_nr(x: np.ndarray) -> np.ndarray:
    """Complementary error function (Numerical Recipes erfcc, relative error < 1.2e-7)."""
    z = np.abs(x)
    t = 1.0 / (1.0 + 0.5 * z)
    ans = t * np.exp(
        -z * z
        - 1.26551223
        + t
        * (
            1.00002368
            + t
            * (
                0.37409196
                + t
                * (
                    0.09678418
                    + t
                    * (
                        -0.18628806
                        + t
                        * (
                            0.27886807
                            + t * (-1.13520398 + t * (1.48851587 + t * (-0.82215223 + t * 0.17087277)))
                        )
                    )
                )
            )
        )
    )
    return np.where(x >= 0, ans, 2.0 - ans)


def ncdf(x: np.ndarray) -> np.ndarray:
    return 0.5 * erfc_nr(-x / math.sqrt(2.0))


def npdf(x: np.ndarray) -> np.ndarray:
    return np.exp(-0.5 * x * x) / math.sqrt(2 * math.pi)


def project_truth(cam: dict[str, Any], p_um: np.ndarray) -> tuple[float, float, float]:
    """``(u, v, depth)`` of ``p_um`` (M) from a camera's truth entry, written from docs/method.md."""
    r = np.asarray(cam["rotation"])
    n, o, a = r[:, 0], r[:, 1], r[:, 2]
    d = np.asarray(p_um, dtype=float) - np.asarray(cam["origin_um"])
    (u0, v0), (kx, ky) = cam["principal_point_px"], cam["scale_um_per_px"]
    return u0 + float(n @ d) / kx, v0 + float(o @ d) / ky, float(a @ d)


def fit_conic_centre(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Centre of the least-squares conic ``x^2 + Bxy + Cy^2 + Dx + Ey + F = 0`` (data centred
    and scaled first)."""
    mx, my = x.mean(), y.mean()
    s = max(x.std(), y.std())
    xs, ys = (x - mx) / s, (y - my) / s
    design = np.column_stack([xs * ys, ys * ys, xs, ys, np.ones_like(xs)])
    (b, c, d, e, _), *_ = np.linalg.lstsq(design, -xs * xs, rcond=None)
    cx, cy = np.linalg.solve([[2.0, b], [b, 2 * c]], [-d, -e])
    return float(mx + s * cx), float(my + s * cy)


def tenengrad(img: np.ndarray) -> float:
    """Sum of squared Sobel gradients (float64 image)."""
    f = img.astype(float)
    gx = (f[1:-1, 2:] - f[1:-1, :-2]) * 2 + (f[:-2, 2:] - f[:-2, :-2]) + (f[2:, 2:] - f[2:, :-2])
    gy = (f[2:, 1:-1] - f[:-2, 1:-1]) * 2 + (f[2:, :-2] - f[:-2, :-2]) + (f[2:, 2:] - f[:-2, 2:])
    return float((gx * gx + gy * gy).sum())


def parabola_peak(x: np.ndarray, y: np.ndarray) -> float:
    """Vertex of the least-squares parabola through ``(x, y)``."""
    a, b, _ = np.polyfit(x, y, 2)
    return float(-b / (2 * a))
