"""The snapshot the renderer draws, the projection, and the blur primitives it is built from.

Conventions (docs/method.md): a camera's rotation columns ``n, o, a`` are unit vectors in the
manipulator frame M; a point ``p`` (um, M) images at ``u = u0 + m n.(p - p_c)/k_x``,
``v = v0 + m o.(p - p_c)/k_y`` at depth ``z = a.(p - p_c)``. ``m = 1`` (orthographic) unless a
perspective distance ``D`` is set; then ``m = D/(D + z)`` at each object's reference depth (sphere
centre, hole centre, tube tip: weak perspective). Pixel centres sit at integer ``(u, v)``,
``(0, 0)`` is the centre of the top-left pixel, images are arrays ``(height, width)``.

Everything here is immutable and hashable, so derived per-geometry arrays can be cached.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Literal, cast

import cv2
import numpy as np
from numpy.typing import NDArray

F32 = NDArray[np.float32]
FA = NDArray[np.floating[Any]]
"""Float arrays of either precision."""
Vec3 = tuple[float, float, float]
Field2D = Callable[[F32, F32], F32]
"""A layer as a function of pixel coordinates ``u`` (shape ``(1, w)``) and ``v`` (``(h, 1)``)."""
EdgeResponse = Callable[[FA, FA | float], FA]
"""A point-spread family's step-edge response ``E(d, sigma)``: the fraction of the PSF on the
near side of a straight edge at signed distance ``d`` (um), for the blur size ``sigma`` (um, the
rms width of the PSF's core) of :meth:`Optics.sigma_um`. Increasing in ``d``, 1/2 at ``d = 0``,
0 and 1 far on either side; keeps ``d``'s dtype."""
PsfFamily = Literal["gaussian", "disc", "halo"]

__all__ = [
    "EdgeResponse",
    "Hole",
    "Optics",
    "Scene",
    "Sensor",
    "Sphere",
    "Tube",
    "View",
    "clip_box",
    "clip_segment",
    "disc_fraction",
    "edge_disc",
    "edge_gaussian",
    "edge_halo",
    "ellipse_nearest",
    "eval_box",
    "line",
    "phi",
    "project",
    "scratch",
    "stride",
    "trim_inside",
]


@dataclass(frozen=True)
class View:
    """One camera's fixed geometry: rotation columns ``n, o, a`` (unit vectors, M), ``scale``
    ``(k_x, k_y)`` um/px, ``size`` ``(width, height)`` px, ``principal`` ``(u0, v0)`` px and
    ``origin`` ``p_c`` (um, M): the point imaged at ``(u0, v0)`` at depth 0."""

    n: Vec3
    o: Vec3
    a: Vec3
    scale: tuple[float, float]
    size: tuple[int, int]
    principal: tuple[float, float]
    origin: Vec3


@dataclass(frozen=True)
class Optics:
    """Blur: in-focus PSF ``sigma0_um``, ``beta`` (sigma per um of defocus), ``perspective_um``
    (the distance D of weak perspective; ``math.inf`` is orthographic), the point-spread family
    ``psf`` (its halo's ``halo_fraction``, ``halo_scale``, ``halo_offset_um`` for ``"halo"``) and
    ``dof_plateau_um``, the depth of field across which defocus does not count."""

    sigma0_um: float
    beta: float
    perspective_um: float = math.inf
    psf: PsfFamily = "gaussian"
    halo_fraction: float = 0.35
    halo_scale: float = 3.0
    halo_offset_um: float = 2.0
    dof_plateau_um: float = 0.0

    def magnification(self, z_um: float) -> float:
        """``D/(D + z)``; 1 when orthographic."""
        return 1.0 if math.isinf(self.perspective_um) else self.perspective_um / (self.perspective_um + z_um)

    def sigma_um(self, dz_um: NDArray[np.floating] | float, pix_var: float) -> NDArray[np.floating]:
        """Blur size (um; the Gaussian's sigma, the rms width of every family's core) of a point
        ``dz_um`` from the focal plane (in its dtype): ``sqrt(sigma0^2 + pix_var + (beta dz)^2)``,
        with ``dz`` the defocus beyond the plateau, ``max(|dz| - dof_plateau_um/2, 0)``."""
        dz = np.asarray(dz_um)
        if self.dof_plateau_um:
            dz = np.maximum(np.abs(dz) - self.dof_plateau_um / 2, 0.0).astype(dz.dtype, copy=False)
        sigma: NDArray[np.floating] = np.sqrt(self.sigma0_um**2 + pix_var + (self.beta * dz) ** 2)
        return sigma

    def extent_um(self, sigma: FA | float) -> FA | float:
        """The blur size of the PSF's widest part for a core of ``sigma``: ``sigma`` itself but
        for ``"halo"`` (``halo_scale sigma + halo_offset_um``). The renderer reaches 5 of it."""
        if self.psf == "halo":
            return self.halo_scale * sigma + self.halo_offset_um
        return sigma

    def edge_response(self) -> EdgeResponse:
        """The family's step-edge response (chosen once per frame, outside the pixel loops)."""
        if self.psf == "disc":
            return edge_disc
        if self.psf == "halo":
            return edge_halo(self.halo_fraction, self.halo_scale, self.halo_offset_um)
        return edge_gaussian


@dataclass(frozen=True)
class Sensor:
    """Exposure: ``background_level`` (fraction of full scale), ``full_well_e`` and
    ``read_noise_e`` (electrons), ``gradient`` (relative change across the width, height),
    ``vignetting`` (relative loss at the corners), ``dust_specks`` (count, seeded by ``dust_seed``),
    and the fixed pattern: ``prnu`` (per-pixel gain, relative rms), ``dsnu`` (per-pixel offset,
    rms fraction of full scale) and ``hot_pixels`` (count). ``dust_seed`` is the camera's own
    seed: every fixed pattern is drawn from it (each from a stream of its own, so that turning
    one on leaves the others as they were), never from a frame's Generator."""

    bit_depth: int = 8
    background_level: float = 0.78
    full_well_e: float = 8000.0
    read_noise_e: float = 30.0
    noise: bool = True
    gradient: tuple[float, float] = (0.06, -0.04)
    vignetting: float = 0.0
    dust_specks: int = 0
    dust_seed: int = 0
    prnu: float = 0.0
    dsnu: float = 0.0
    hot_pixels: int = 0


@dataclass(frozen=True)
class Sphere:
    """The sphere's silhouette profile: ``steps`` are ``(s_um, delta)`` with ``s`` the signed
    distance from the silhouette (negative inside) in decreasing order; crossing a step inwards
    adds ``delta`` to the transmission (1 outside)."""

    centre_um: Vec3
    radius_um: float
    steps: tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class Hole:
    """A cylinder of ``radius_um`` and ``depth_um`` along the unit ``axis`` (outward); the rim
    circle's centre ``centre_um`` (M). Rim and bottom edges image as dark lines."""

    centre_um: Vec3
    axis: Vec3
    radius_um: float
    depth_um: float
    rim_width_um: float
    rim_contrast: float
    bottom_contrast: float
    wall_contrast: float
    interior_gain: float


@dataclass(frozen=True)
class Tube:
    """A glass tube: tip ``tip_um`` (M), unit ``axis`` from the tip towards the body, radii,
    length, the transmissions of its walls and lumen (the lumen's may exceed 1: a capillary
    focuses light), and the capillary's optional extras: the wall dark only in a band
    ``wall_edge_um`` wide at its outer surface, the glass inside it at ``wall_glass_transmission``
    (None: dark across the wall); a bright halo ``halo_width_um`` wide outside each outer wall
    (``halo_contrast``, transmission added to 1); a dark line ``inner_wall_width_um`` wide on
    each inner wall (``inner_wall_contrast``, a relative darkening of what it lies on)."""

    tip_um: Vec3
    axis: Vec3
    outer_radius_um: float
    inner_radius_um: float
    length_um: float
    wall_transmission: float
    lumen_transmission: float
    halo_contrast: float = 0.0
    halo_width_um: float = 1.5
    inner_wall_contrast: float = 0.0
    inner_wall_width_um: float = 0.4
    wall_edge_um: float | None = None
    wall_glass_transmission: float = 0.9

    def zones(self) -> tuple[tuple[float, float], ...]:
        """The profile across the tube before blur, as ``(radius_um, transmission)`` from the
        outside in: the transmission at distance ``d`` from the axis is that of the innermost
        zone whose radius exceeds ``|d|`` (1 beyond the first)."""
        r_o, r_i = self.outer_radius_um, self.inner_radius_um
        zones = [(r_o, self.wall_transmission)]
        if self.wall_edge_um is not None:
            zones.append((r_o - self.wall_edge_um, self.wall_glass_transmission))
        zones.append((r_i, self.lumen_transmission))
        if self.halo_contrast > 0:
            zones.insert(0, (r_o + self.halo_width_um, 1.0 + self.halo_contrast))
        if self.inner_wall_contrast > 0:  # both sides of R_i darkened by the factor 1 - c
            hw = self.inner_wall_width_um / 2
            zones = _darken(zones, r_i - hw, r_i + hw, 1.0 - self.inner_wall_contrast)
        return tuple(zones)

    def cross_steps(self) -> tuple[tuple[float, float], ...]:
        """:meth:`zones` as steps ``(radius_um, delta)``: the transmission is
        ``1 + sum(delta for radius > |d|)``, each step drawn as a blurred centred box. Without
        the extras: the wall's step at ``R_o`` and the lumen's at ``R_i``, exactly the two terms
        the tube always had (so that default frames stay bit for bit what they were)."""
        steps, outside = [], 1.0
        for radius, t in self.zones():
            steps.append((radius, t - outside))
            outside = t
        return tuple(steps)

    def outer_extent_um(self) -> float:
        """How far from the axis the tube's profile reaches (before blur)."""
        return self.zones()[0][0]


def _darken(
    zones: list[tuple[float, float]], lo: float, hi: float, factor: float
) -> list[tuple[float, float]]:
    """``zones`` (outside in) with the transmission between radii ``lo`` and ``hi`` multiplied
    by ``factor``, the zones split at ``lo`` and ``hi``."""
    radii = sorted({r for r, _ in zones} | {lo, hi}, reverse=True)
    out = []
    for r in radii:  # the new zone reaches from r in to the next radius
        inside = [t for rz, t in zones if rz >= r]  # the zones reaching out to r or beyond
        t = inside[-1] if inside else 1.0
        out.append((r, t * factor if lo < r <= hi else t))
    return out


@dataclass(frozen=True)
class Scene:
    """Everything that moves or shows, at one instant."""

    sphere: Sphere
    hole: Hole
    tube: Tube
    optics: Optics


def _dot(p: Vec3, q: Vec3) -> float:
    return p[0] * q[0] + p[1] * q[1] + p[2] * q[2]


def project(view: View, optics: Optics, p_um: Vec3) -> tuple[float, float, float]:
    """``(u, v, depth)``: the pixel position of ``p_um`` (M) and its depth ``a.(p - p_c)`` um."""
    d = (p_um[0] - view.origin[0], p_um[1] - view.origin[1], p_um[2] - view.origin[2])
    z = _dot(view.a, d)
    m = optics.magnification(z)
    return (
        view.principal[0] + m * _dot(view.n, d) / view.scale[0],
        view.principal[1] + m * _dot(view.o, d) / view.scale[1],
        z,
    )


def phi(x: FA) -> FA:
    """Standard normal CDF, |error| < 1e-6; keeps dtype. A 2-D float32 array is looked up in a
    table by ``cv2.remap`` (linear interpolation, 3x faster), anything else is computed (erf by
    Abramowitz-Stegun 7.1.26, |error| < 1e-7)."""
    if x.ndim == 2 and x.dtype == np.float32 and x.size >= 1024:
        pos = x * np.float32(_PHI_SCALE)
        pos += np.float32(-_PHI_LO * _PHI_SCALE)
        looked = cv2.remap(
            _phi_table(), pos, np.zeros_like(pos), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        return cast(FA, looked)
    z = np.abs(x) * 0.7071067811865476
    t = 1.0 / (1.0 + 0.3275911 * z)
    tail = (
        t
        * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))))
        * np.exp(-z * z)
    )
    out: FA = np.where(x >= 0, 1.0 - 0.5 * tail, 0.5 * tail)
    return out


_PHI_LO, _PHI_N = -6.5, 8192
_PHI_SCALE = _PHI_N / (2 * -_PHI_LO)


@lru_cache(maxsize=1)
def _phi_table() -> F32:
    """Phi at ``_PHI_LO + i / _PHI_SCALE``, ``i = 0.._PHI_N``, as a one-row image."""
    grid = _PHI_LO + np.arange(_PHI_N + 1) / _PHI_SCALE
    table = phi(grid).astype(np.float32)[None, :]
    table.flags.writeable = False
    return table


def edge_gaussian(d: FA, sigma: FA | float) -> FA:
    """A Gaussian PSF's edge response ``Phi(d / sigma)`` (the simulator's original model)."""
    return phi(d / sigma)


def disc_fraction(x: FA) -> FA:
    """Fraction of a unit disc's area on the side ``t < x`` of the line ``t = x``:
    ``(acos(-x) + x sqrt(1 - x^2)) / pi`` for ``|x| <= 1``, 0 below and 1 above; keeps dtype.
    A 2-D float32 array is looked up in a table by ``cv2.remap`` (|error| < 1e-6), like :func:`phi`."""
    if x.ndim == 2 and x.dtype == np.float32 and x.size >= 1024:
        pos = x * np.float32(_DISC_N / 2)
        pos += np.float32(_DISC_N / 2)
        looked = cv2.remap(
            _disc_table(), pos, np.zeros_like(pos), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        return cast(FA, looked)
    c = np.clip(x, -1.0, 1.0)
    out: FA = (np.arccos(-c) + c * np.sqrt(1.0 - c * c)) * (1.0 / math.pi)
    return out


_DISC_N = 8192


@lru_cache(maxsize=1)
def _disc_table() -> F32:
    """:func:`disc_fraction` at ``-1 + 2 i / _DISC_N``, ``i = 0.._DISC_N``, as a one-row image."""
    table = disc_fraction(np.linspace(-1.0, 1.0, _DISC_N + 1)).astype(np.float32)[None, :]
    table.flags.writeable = False
    return table


def edge_disc(d: FA, sigma: FA | float) -> FA:
    """A uniform disc's edge response, the disc of radius ``2 sigma`` (the disc whose rms width
    is ``sigma``: with ``sigma`` from :meth:`Optics.sigma_um`, the geometric defocus disc
    ``r = 2 beta |dz| = tan(asin NA) |dz|`` with the in-focus blur added in quadrature,
    ``R^2 = r^2 + 4 (sigma0^2 + pixel^2)``). Exactly 0 and 1 beyond ``|d| = R``."""
    return disc_fraction(d / (2 * sigma))


def edge_halo(fraction: float, scale: float, offset_um: float) -> EdgeResponse:
    """A Gaussian core with a wide Gaussian halo holding ``fraction`` of the light:
    ``(1 - h) Phi(d / sigma) + h Phi(d / (scale sigma + offset_um))``."""
    core, h = 1.0 - fraction, fraction

    def edge(d: FA, sigma: FA | float) -> FA:
        out: FA = core * phi(d / sigma) + h * phi(d / (scale * sigma + offset_um))
        return out

    return edge


def line(d: FA, half_width: float, sigma: FA, edge: EdgeResponse = edge_gaussian) -> FA:
    """A box of ``2 half_width`` centred on ``d = 0`` blurred by ``sigma`` (with ``edge``)."""
    return edge(half_width - d, sigma) - edge(-half_width - d, sigma)


def stride(sigma_px: float) -> int:
    """Grid stride (a power of 2, <= 32) for a blur of ``sigma_px``: at most ``sigma/3``."""
    return 1 << int(np.clip(math.floor(math.log2(max(1.0, sigma_px / 3.0))), 0, 5))


def eval_box(fn: Field2D, u0: int, v0: int, w: int, h: int, st: int) -> F32:
    """``fn`` over the pixels ``[u0, u0 + w) x [v0, v0 + h)``, shape ``(h, w)``; with ``st > 1``
    sampled every ``st`` px (one cell beyond each side) and upsampled bilinearly, exactly
    (cv2.resize maps coarse cell ``j`` to pixel ``j st + (st - 1)/2``)."""
    if st == 1:
        uu = np.arange(u0, u0 + w, dtype=np.float32)[None, :]
        vv = np.arange(v0, v0 + h, dtype=np.float32)[:, None]
        return np.broadcast_to(fn(uu, vv), (h, w)).astype(np.float32, copy=False)
    nw, nh = w // st + 3, h // st + 3
    uu = (u0 - st + (st - 1) / 2 + st * np.arange(nw, dtype=np.float32))[None, :]
    vv = (v0 - st + (st - 1) / 2 + st * np.arange(nh, dtype=np.float32))[:, None]
    coarse = np.ascontiguousarray(np.broadcast_to(fn(uu, vv), (nh, nw)), dtype=np.float32)
    up = cast(F32, cv2.resize(coarse, (nw * st, nh * st), interpolation=cv2.INTER_LINEAR))
    return up[st : st + h, st : st + w]


def clip_box(
    size: tuple[int, int], u_lo: float, u_hi: float, v_lo: float, v_hi: float
) -> tuple[int, int, int, int] | None:
    """Integer box ``(u0, v0, w, h)`` covering ``[u_lo, u_hi] x [v_lo, v_hi]`` inside the image."""
    u0, v0 = max(0, math.floor(u_lo)), max(0, math.floor(v_lo))
    u1, v1 = min(size[0], math.ceil(u_hi) + 1), min(size[1], math.ceil(v_hi) + 1)
    return (u0, v0, u1 - u0, v1 - v0) if u1 > u0 and v1 > v0 else None


def ellipse_nearest(x: FA, y: FA, a: float, b: float) -> tuple[FA, FA, FA]:
    """Nearest point ``(qx, qy)`` on the ellipse ``(x/a)^2 + (y/b)^2 = 1`` to each ``(x, y)``
    (same units, ellipse axes along x and y) and the signed distance (negative inside).

    Three fixed-point iterations of the curvature method (error well under 1e-4 of ``a``)."""
    px, py = np.abs(x), np.abs(y)
    tx = np.full_like(px, 0.70710677)
    ty = np.full_like(py, 0.70710677)
    c = a * a - b * b
    for _ in range(3):
        ex, ey = c * tx**3 / a, -c * ty**3 / b
        r = np.hypot(a * tx - ex, b * ty - ey)
        qx, qy = px - ex, py - ey
        q = np.hypot(qx, qy) + 1e-12
        tx = np.clip((qx * r / q + ex) / a, 0.0, 1.0)
        ty = np.clip((qy * r / q + ey) / b, 0.0, 1.0)
        t = np.hypot(tx, ty) + 1e-12
        tx, ty = tx / t, ty / t
    qx, qy = np.copysign(a * tx, x), np.copysign(b * ty, y)
    dist = np.hypot(x - qx, y - qy)
    inside = (x / a) ** 2 + (y / b) ** 2 < 1.0
    signed: FA = np.where(inside, -dist, dist)
    return qx, qy, signed


def clip_segment(
    p: tuple[float, float], d: tuple[float, float], lo: tuple[float, float], hi: tuple[float, float]
) -> tuple[float, float]:
    """Parameter range ``[t0, t1]`` where ``p + t d`` lies in the box ``[lo, hi]`` (Liang-Barsky);
    empty when ``t0 > t1``."""
    t0, t1 = -math.inf, math.inf
    for i in range(2):
        if abs(d[i]) < 1e-12:
            if not lo[i] <= p[i] <= hi[i]:
                return 1.0, 0.0
            continue
        a, b = (lo[i] - p[i]) / d[i], (hi[i] - p[i]) / d[i]
        t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
    return t0, t1


def trim_inside(
    box: tuple[int, int, int, int], cu: float, cv: float, rx: float, ry: float
) -> tuple[int, int, int, int]:
    """Drop the rows, then the columns, at the box's ends that lie wholly inside an ellipse
    (a segment is inside a convex set when both its ends are)."""
    u0, v0, w, h = box
    if rx <= 0 or ry <= 0:
        return box

    def kept(
        u: NDArray[np.floating], v: NDArray[np.floating], u_: NDArray[np.floating], v_: NDArray[np.floating]
    ) -> tuple[int, int]:
        inner = (((u - cu) / rx) ** 2 + ((v - cv) / ry) ** 2 < 1.0) & (
            ((u_ - cu) / rx) ** 2 + ((v_ - cv) / ry) ** 2 < 1.0
        )
        idx = np.flatnonzero(~inner)
        return (0, len(u)) if idx.size == 0 else (int(idx[0]), int(idx[-1] - idx[0] + 1))

    rows = np.arange(v0, v0 + h, dtype=float)
    first, h = kept(np.full(h, u0), rows, np.full(h, u0 + w - 1), rows)
    v0 += first
    cols = np.arange(u0, u0 + w, dtype=float)
    first, w = kept(cols, np.full(w, v0), cols, np.full(w, v0 + h - 1))
    return u0 + first, v0, w, h


_WORKSPACE = threading.local()


def scratch(name: str, shape: tuple[int, ...], dtype: type[np.generic]) -> NDArray[Any]:
    """A per-thread work buffer reused between frames (fresh pages cost more than the maths)."""
    store: dict[tuple[str, tuple[int, ...], str], NDArray[Any]] = _WORKSPACE.__dict__.setdefault(
        "buffers", {}
    )
    key = (name, shape, np.dtype(dtype).str)
    if key not in store:
        store[key] = np.empty(shape, dtype)
    return store[key]
