"""Image formation of the simulated bench: a pure function of a scene snapshot and a Generator.

``render(scene, view, sensor, focus_um, rng)`` draws one camera's frame. Projection and pixel
conventions are those of :mod:`microalign.devices.sim.scene`. Transmitted light: transmission
layers (sphere, hole, tube) multiply a bright background. Each layer is a piecewise-constant
profile of a signed distance (um, image plane) blurred analytically: a step at ``s0`` becomes
``Phi((s0 - s)/sigma)`` with ``sigma^2 = sigma0^2 + (beta dz)^2 + pixel^2`` and ``dz`` the depth
of the surface point minus the focus position (``Phi`` is the default family's edge response:
``optics.psf`` may choose another, once per frame, see :meth:`Optics.edge_response`); where
``sigma`` spans several pixels a layer is evaluated on a grid of stride <= sigma/3 and upsampled
bilinearly, out to 5 times the blur size of the family's widest part. Noise: shot (Gaussian,
variance = signal in electrons) plus read noise, drawn only from ``rng``; everything else is
deterministic, and arrays derived from the fixed geometry are cached.

The look: the sphere's silhouette is the outer side of a dark refraction band (``s = 0`` is the
sphere's projected circle, in um), with a faint inner ring at the shell's inner wall; the hole's
rim and bottom are dark lines (the rim's centre line is the projected rim circle) around a
slightly brighter opening, with the visible part of the bore darker; the tube is a band whose
walls are dark (the outer edge of each wall is the tube's silhouette, ``R_o`` from the axis).

Optional families, each off by default (and then drawing nothing: default frames stay bit for
bit what they were before the families existed), so that the measurement can be tested on image
models it was not tuned to: the capillary (a lumen brighter than the background, a bright halo
outside the walls, the inner wall's dark line, a wall dark only at its outer surface: more zones
of the tube's profile, :meth:`Tube.zones`), a bright ring on the sphere's limb (two more steps
of its profile), and the sensor's fixed pattern: per-pixel gain (PRNU, folded into the cached
background, which every layer multiplies), offsets (DSNU) and hot pixels (added after the
layers: a dark signal does not pass through the sample). The patterns are drawn from the
camera's own seed, never from ``rng``.
"""

from __future__ import annotations

import math
import statistics
from functools import lru_cache
from typing import NamedTuple, cast

import cv2
import numpy as np
from numpy.typing import NDArray

from microalign.devices.sim.scene import (
    F32,
    FA,
    EdgeResponse,
    Scene,
    Sensor,
    View,
    clip_box,
    clip_segment,
    ellipse_nearest,
    eval_box,
    line,
    project,
    scratch,
    stride,
    trim_inside,
)

__all__ = ["render"]


def render(
    scene: Scene, view: View, sensor: Sensor, focus_um: float, rng: np.random.Generator
) -> NDArray[np.uint8] | NDArray[np.uint16]:
    """One frame, shape ``(height, width)``, ``uint8`` (bit depth 8) or ``uint16``.

    ``focus_um`` is the depth (``a.(p - p_c)``, um) of the focal plane. Only the noise uses
    ``rng`` (``2 width height`` random bytes when noise is on)."""
    img = scratch("frame", (view.size[1], view.size[0]), np.float32)
    edge = scene.optics.edge_response()
    _sphere(img, scene, view, sensor, focus_um, edge)
    _hole(img, scene, view, focus_um, edge)
    _tube(img, scene, view, focus_um, edge)
    dark = _dsnu(view.size, sensor)
    if dark is not None:  # dark signal: added to the light, whatever the scene
        cv2.add(img, dark, dst=img)
        cv2.threshold(img, 0.0, 0.0, cv2.THRESH_TOZERO, dst=img)  # the output clamps at black
    hot = _hot_pixels(view.size, sensor)
    if hot is not None:  # a few pixels: added where they are, not over the whole frame
        flat = img.reshape(-1)
        flat[hot[0]] += hot[1]
    return _expose(img, sensor, rng)


def _pattern_rng(sensor: Sensor, stream: int) -> np.random.Generator:
    """The Generator of one of the camera's fixed patterns (1 gain, 2 offsets, 3 hot pixels):
    seeded by the camera's own seed alone, so that every frame of the camera shows the same
    pattern and the two cameras different ones; one stream per pattern, so that turning one on
    changes none of the others (nor the dust, which draws from the seed itself)."""
    return np.random.default_rng(np.random.SeedSequence([sensor.dust_seed, stream]))


@lru_cache(maxsize=4)
def _dsnu(size: tuple[int, int], sensor: Sensor) -> F32 | None:
    """Per-pixel dark-signal offsets (DN), fixed per camera: Gaussian of rms ``dsnu`` of full
    scale, zero mean (the black level is subtracted, as a camera's offset correction does).
    None when off. Read-only."""
    if not sensor.dsnu:
        return None
    w, h = size
    full = (1 << sensor.bit_depth) - 1
    out = (sensor.dsnu * full * _pattern_rng(sensor, 2).standard_normal((h, w))).astype(np.float32)
    out.flags.writeable = False
    return out


@lru_cache(maxsize=4)
def _hot_pixels(size: tuple[int, int], sensor: Sensor) -> tuple[NDArray[np.intp], F32] | None:
    """The hot pixels, fixed per camera: flat indices (distinct) and their dark signal (DN).
    Dark currents of defective pixels spread over decades: log-uniform from 5 % to 100 % of
    full scale (the brightest saturate). None when off. Read-only."""
    if not sensor.hot_pixels:
        return None
    w, h = size
    full = (1 << sensor.bit_depth) - 1
    rng = _pattern_rng(sensor, 3)
    where = rng.choice(w * h, size=sensor.hot_pixels, replace=False).astype(np.intp)
    signal = (full * np.exp(rng.uniform(math.log(0.05), 0.0, where.size))).astype(np.float32)
    for arr in (where, signal):
        arr.flags.writeable = False
    return where, signal


@lru_cache(maxsize=4)
def _background(view: View, sensor: Sensor) -> F32:
    """Expected signal (DN) with no object: level, gradient, vignetting, dust and the pixels'
    gains (PRNU). Read-only."""
    w, h = view.size
    x = ((np.arange(w) - (w - 1) / 2) / w)[None, :]
    y = ((np.arange(h) - (h - 1) / 2) / h)[:, None]
    level = sensor.background_level * ((1 << sensor.bit_depth) - 1)
    bg = level * (1.0 + sensor.gradient[0] * x + sensor.gradient[1] * y)
    if sensor.vignetting:
        bg = bg * (1.0 - sensor.vignetting * (x * x + y * y) / 0.5)
    if sensor.prnu:  # every layer multiplies the background: a gain here is a gain on the light
        gain = 1.0 + sensor.prnu * _pattern_rng(sensor, 1).standard_normal((h, w))
        bg = bg * np.maximum(gain, 0.0)
    rng = np.random.default_rng(sensor.dust_seed)
    for _ in range(sensor.dust_specks):  # static specks on the sensor window: never in focus
        cu, cv = rng.uniform(0, w), rng.uniform(0, h)
        rad, depth = rng.uniform(3.0, 12.0), rng.uniform(0.04, 0.2)
        box = clip_box(view.size, cu - 4 * rad, cu + 4 * rad, cv - 4 * rad, cv + 4 * rad)
        if box is not None:
            u0, v0, bw, bh = box
            du = (np.arange(u0, u0 + bw) - cu)[None, :]
            dv = (np.arange(v0, v0 + bh) - cv)[:, None]
            bg[v0 : v0 + bh, u0 : u0 + bw] *= 1.0 - depth * np.exp(-(du * du + dv * dv) / (2 * rad**2))
    out = np.ascontiguousarray(bg, dtype=np.float32)
    out.flags.writeable = False
    return out


def _profile(
    steps: tuple[tuple[float, float], ...], s: NDArray[np.floating], sigma: float, edge: EdgeResponse
) -> NDArray[np.floating]:
    """Transmission of a step profile at signed distances ``s`` (um) blurred by ``sigma``."""
    t = np.ones_like(s)
    for s0, delta in steps:
        t += delta * edge(s0 - s, sigma)
    return t


@lru_cache(maxsize=4)
def _sphere_base(
    view: View,
    sensor: Sensor,
    geom: tuple[float, float, float, float, float],
    steps: tuple[tuple[float, float], ...],
    reach: float,
) -> tuple[F32, NDArray[np.intp], F32, F32]:
    """For a sphere image ``geom = (u, v, kx, ky, R)``: the frame with the unblurred profile,
    and the pixels within ``reach`` (um) of the profile's steps sorted by signed distance (flat
    index, s um, background)."""
    cu, cv, kx, ky, radius = geom
    w, h = view.size
    du = ((np.arange(w) - cu) * kx)[None, :]
    dv = ((np.arange(h) - cv) * ky)[:, None]
    s = (np.sqrt(du * du + dv * dv) - radius).astype(np.float32).ravel()
    bg = _background(view, sensor).ravel()
    t_far = np.ones_like(s)
    for s0, delta in steps:
        t_far += np.float32(delta) * (s < s0)
    template = (bg * t_far).reshape(h, w)
    near = np.flatnonzero((s > steps[-1][0] - reach) & (s < steps[0][0] + reach))
    order = near[np.argsort(s[near], kind="stable")]
    out = (template, order, s[order], bg[order])
    for arr in out:
        arr.flags.writeable = False
    return out


def _sphere(img: F32, scene: Scene, view: View, sensor: Sensor, focus_um: float, edge: EdgeResponse) -> None:
    """Fill ``img`` (DN) with the background times the sphere's silhouette layer."""
    sph, opt = scene.sphere, scene.optics
    cu, cv, z = project(view, opt, sph.centre_um)
    m = opt.magnification(z)
    kx, ky = view.scale[0] / m, view.scale[1] / m
    sigma = float(opt.sigma_um(z - focus_um, (kx * kx + ky * ky) / 24))
    spread = 5 * float(opt.extent_um(sigma))
    lo, hi = sph.steps[-1][0] - spread, sph.steps[0][0] + spread
    grid = np.linspace(lo, hi, max(16, math.ceil((hi - lo) / (sigma / 20))))
    table = _profile(sph.steps, grid, sigma, edge)
    reach = 5 * float(opt.extent_um(6.4 * max(kx, ky)))  # 5 sigma at the largest sigma at stride 1
    template, order, s_sorted, bg_sorted = _sphere_base(
        view, sensor, (cu, cv, kx, ky, sph.radius_um), sph.steps, reach
    )
    np.copyto(img, template)
    st = stride(2 * sigma / (kx + ky))
    if st == 1:
        i0, i1 = np.searchsorted(s_sorted, (lo, hi))
        flat = img.reshape(-1)
        flat[order[i0:i1]] = bg_sorted[i0:i1] * np.interp(s_sorted[i0:i1], grid, table)
        return
    ro, ri = sph.radius_um + hi, sph.radius_um + lo
    box = clip_box(view.size, cu - ro / kx, cu + ro / kx, cv - ro / ky, cv + ro / ky)
    if box is None:
        return
    u0, v0, w, h = trim_inside(box, cu, cv, ri / kx, ri / ky)

    def layer(uu: F32, vv: F32) -> F32:
        s = np.sqrt(((uu - cu) * kx) ** 2 + ((vv - cv) * ky) ** 2) - sph.radius_um
        out: F32 = np.interp(s, grid, table).astype(np.float32)
        return out

    bg = _background(view, sensor)
    img[v0 : v0 + h, u0 : u0 + w] = bg[v0 : v0 + h, u0 : u0 + w] * eval_box(layer, u0, v0, w, h, st)


class _HoleImage(NamedTuple):
    """The hole in one camera: rim centre (px) and depth (um), object-space scales (um/px),
    the rim ellipse (unit axes in the image plane, semi-axes um), the depth change across the
    rim (``a.e1 r``, um, at ``cos(phi) = 1``) and the bottom circle's offset (um) and depth."""

    cu: float
    cv: float
    z: float
    kx: float
    ky: float
    major: tuple[float, float]
    minor: tuple[float, float]
    a: float
    b: float
    tilt: float
    off: tuple[float, float]
    z_bottom: float


def _hole_image(scene: Scene, view: View) -> _HoleImage:
    hole, opt = scene.hole, scene.optics
    h, n, o, a = (np.asarray(x, dtype=float) for x in (hole.axis, view.n, view.o, view.a))
    cu, cv, z = project(view, opt, hole.centre_um)
    m = opt.magnification(z)
    e1 = a - (a @ h) * h
    if np.linalg.norm(e1) < 1e-9:  # looking straight down the bore: any rim direction
        e1 = n - (n @ h) * h
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(h, e1)
    major = np.array([n @ e2, o @ e2]) / np.hypot(n @ e2, o @ e2)
    perp = np.array([-major[1], major[0]])
    minor = perp if perp @ np.array([n @ e1, o @ e1]) >= 0 else -perp
    off = -hole.depth_um * np.array([n @ h, o @ h])
    return _HoleImage(
        cu,
        cv,
        z,
        view.scale[0] / m,
        view.scale[1] / m,
        (float(major[0]), float(major[1])),
        (float(minor[0]), float(minor[1])),
        hole.radius_um,
        max(hole.radius_um * abs(float(a @ h)), 1e-3 * hole.radius_um),
        float(a @ e1) * hole.radius_um,
        (float(off @ major), float(off @ minor)),
        z - hole.depth_um * float(a @ h),
    )


def _hole_fields(g: _HoleImage, uu: FA, vv: FA) -> tuple[FA, FA, FA, FA]:
    """Signed distances (um) to the rim and bottom ellipses and the depth of the nearest point."""
    x, y = (uu - g.cu) * g.kx, (vv - g.cv) * g.ky
    pm = x * g.major[0] + y * g.major[1]
    pn = x * g.minor[0] + y * g.minor[1]
    _, qn, d_rim = ellipse_nearest(pm, pn, g.a, g.b)
    _, qb, d_bot = ellipse_nearest(pm - g.off[0], pn - g.off[1], g.a, g.b)
    return d_rim, g.z + g.tilt * qn / g.b, d_bot, g.z_bottom + g.tilt * qb / g.b


def _hole_transmission(
    scene: Scene, g: _HoleImage, fields: tuple[F32, F32, F32, F32], focus_um: float, edge: EdgeResponse
) -> F32:
    hole, opt = scene.hole, scene.optics
    d_rim, z_rim, d_bot, z_bot = fields
    pix = (g.kx**2 + g.ky**2) / 24
    s_rim = opt.sigma_um(z_rim - focus_um, pix).astype(np.float32)
    s_bot = opt.sigma_um(z_bot - focus_um, pix).astype(np.float32)
    half = hole.rim_width_um / 2
    in_rim, in_bot = edge(-d_rim, s_rim), edge(-d_bot, s_bot)
    t = 1.0 - hole.rim_contrast * line(d_rim, half, s_rim, edge)
    t *= 1.0 - hole.bottom_contrast * line(d_bot, half, s_bot, edge)
    t *= 1.0 - hole.wall_contrast * (in_rim + in_bot - 2.0 * in_rim * in_bot)  # crosses the bore wall once
    t *= 1.0 + hole.interior_gain * in_rim * in_bot
    return t.astype(np.float32)


@lru_cache(maxsize=8)
def _hole_cached(
    g: _HoleImage, size: tuple[int, int], reach_um: float
) -> tuple[tuple[int, int, int, int], tuple[F32, F32, F32, F32]] | None:
    """The hole's fields on full-resolution pixels within ``reach_um`` of its extent."""
    box = clip_box(
        size, g.cu - reach_um / g.kx, g.cu + reach_um / g.kx, g.cv - reach_um / g.ky, g.cv + reach_um / g.ky
    )
    if box is None:
        return None
    u0, v0, w, h = box
    uu = np.arange(u0, u0 + w, dtype=np.float32)[None, :]
    vv = np.arange(v0, v0 + h, dtype=np.float32)[:, None]
    fields = tuple(np.ascontiguousarray(np.broadcast_to(f, (h, w))) for f in _hole_fields(g, uu, vv))
    return box, fields  # type: ignore[return-value]


def _hole(img: F32, scene: Scene, view: View, focus_um: float, edge: EdgeResponse) -> None:
    """Multiply the hole's layer into ``img`` (in place)."""
    hole, opt = scene.hole, scene.optics
    g = _hole_image(scene, view)
    k = (g.kx + g.ky) / 2
    extent = hole.radius_um + math.hypot(*g.off) + hole.rim_width_um
    spread = abs(g.tilt) + hole.depth_um
    s_min = float(opt.sigma_um(max(0.0, abs(g.z - focus_um) - spread), 2 * k * k / 24))
    s_max = float(opt.sigma_um(abs(g.z - focus_um) + spread, 2 * k * k / 24))
    st = stride(s_min / k)
    reach = extent + 5 * float(opt.extent_um(s_max))
    if st == 1:  # the widest blur at stride 1: the nearest rim point ~6 px sigma from focus
        dz6 = math.sqrt(max(0.0, (6 * k) ** 2 - opt.sigma0_um**2 - k * k / 12)) / opt.beta
        dz6 += opt.dof_plateau_um / 2
        widest = float(opt.sigma_um(2 * spread + dz6, 2 * k * k / 24))
        cached = _hole_cached(g, view.size, extent + 5 * float(opt.extent_um(widest)))
        if cached is None:
            return
        (cu0, cv0, cw, ch), fields = cached
        box = clip_box(
            view.size, g.cu - reach / g.kx, g.cu + reach / g.kx, g.cv - reach / g.ky, g.cv + reach / g.ky
        )
        if box is None:
            return
        u0, v0 = max(box[0], cu0), max(box[1], cv0)
        u1, v1 = min(box[0] + box[2], cu0 + cw), min(box[1] + box[3], cv0 + ch)
        sub = tuple(f[v0 - cv0 : v1 - cv0, u0 - cu0 : u1 - cu0] for f in fields)
        img[v0:v1, u0:u1] *= _hole_transmission(scene, g, sub, focus_um, edge)  # type: ignore[arg-type]
        return
    box = clip_box(
        view.size, g.cu - reach / g.kx, g.cu + reach / g.kx, g.cv - reach / g.ky, g.cv + reach / g.ky
    )
    if box is None:
        return
    u0, v0, w, h = box

    def layer(uu: F32, vv: F32) -> F32:
        return _hole_transmission(scene, g, _hole_fields(g, uu, vv), focus_um, edge)

    img[v0 : v0 + h, u0 : u0 + w] *= eval_box(layer, u0, v0, w, h, st)


def _tube(img: F32, scene: Scene, view: View, focus_um: float, edge: EdgeResponse) -> None:
    """Multiply the tube's layer into ``img`` (in place). The blur varies along the tube, so
    the tube is drawn in stretches of equal grid stride, blended by weights that sum to 1."""
    tb, opt = scene.tube, scene.optics
    ut, vt, zt = project(view, opt, tb.tip_um)
    m = opt.magnification(zt)
    kx, ky = view.scale[0] / m, view.scale[1] / m
    k, pix = (kx + ky) / 2, (kx * kx + ky * ky) / 24
    t = np.asarray(tb.axis)
    gx, gy, at = float(np.dot(view.n, t)), float(np.dot(view.o, t)), float(np.dot(view.a, t))
    gl = math.hypot(gx, gy)
    if gl < 0.05:  # seen end-on: the sim draws no tube (not a scene of this bench)
        return
    hx, hy = gx / gl, gy / gl
    step_px = (gx / kx, gy / ky)
    w_img, h_img = view.size

    def sig(s: NDArray[np.floating] | float) -> NDArray[np.floating]:
        return opt.sigma_um(zt + at * np.asarray(s) - focus_um, pix)

    def wide(s: NDArray[np.floating] | float) -> float:  # the widest blur size over s
        return float(np.max(opt.extent_um(sig(s))))

    s0, s1 = -5 * wide(0.0) / gl, tb.length_um + 5 * wide(tb.length_um) / gl
    r_ext = tb.outer_extent_um()  # the outer radius, or the halo's outer edge
    margin = r_ext / k
    for _ in range(2):  # widen the image by the blur reached at the ends of the visible part
        a, b = clip_segment((ut, vt), step_px, (-margin, -margin), (w_img - 1 + margin, h_img - 1 + margin))
        a, b = max(a, s0), min(b, s1)
        if a > b:
            return
        margin = (r_ext + 5 * wide(np.array([a, b]))) / k
    ss = np.linspace(a, b, int(np.clip((b - a) * math.hypot(*step_px) / 2, 8, 4000)))
    lv = np.clip(np.log2(np.maximum(1.0, sig(ss) / k / 3)), 0, 5)
    (r_first, d_first), *steps = tb.cross_steps()
    for level in range(6):
        on = np.abs(lv - level) < 1
        edges = np.flatnonzero(np.diff(np.concatenate(([0], on.astype(np.int8), [0]))))
        for ja, jb in zip(edges[::2], edges[1::2] - 1, strict=True):
            sa = float(ss[ja - 1]) if ja > 0 else a
            sb = float(ss[jb + 1]) if jb + 1 < len(ss) else b
            reach = r_ext + 4.5 * wide(np.array([sa, sb]))
            corners = [
                (s * gl * hx - e * hy * reach, s * gl * hy + e * hx * reach)
                for s in (sa, sb)
                for e in (-1, 1)
            ]
            us = [ut + x / kx for x, _ in corners]
            vs = [vt + y / ky for _, y in corners]
            box = clip_box(view.size, min(us), max(us), min(vs), max(vs))
            if box is None:
                continue

            def layer(
                uu: F32, vv: F32, level: int = level, sa: float = sa, sb: float = sb, reach: float = reach
            ) -> F32:
                x, y = (uu - ut) * kx, (vv - vt) * ky
                along, d = x * hx + y * hy, y * hx - x * hy
                s = along / gl
                sigma = sig(s).astype(np.float32, copy=False)
                lvp = np.clip(np.log2(np.maximum(1.0, sigma / (3 * k))), 0, 5)
                weight = np.maximum(0.0, 1.0 - np.abs(lvp - level)) * ((s > sa) & (s < sb))
                cross = d_first * line(d, r_first, sigma, edge)
                for radius, delta in steps:
                    cross += delta * line(d, radius, sigma, edge)
                if sa * gl < 6 * reach:  # near the tip (its open end)
                    cross *= edge(along, sigma)
                if (tb.length_um - sb) * gl < 6 * reach:  # near the far end
                    cross *= 1.0 - edge(along - tb.length_um * gl, sigma)
                # levels blend in the log domain: the factors of overlapping stretches multiply
                factor = np.maximum(1.0 + cross, 1e-6)
                out: F32 = np.exp(weight * np.log(factor)).astype(np.float32, copy=False)
                return out

            u0, v0, w, h = box
            img[v0 : v0 + h, u0 : u0 + w] *= eval_box(layer, u0, v0, w, h, 1 << level)


@lru_cache(maxsize=1)
def _normal_pair() -> F32:
    """Normal quantiles at ``(i + 0.5)/256`` scaled so that the sum of two independent draws
    has unit variance (tails to 4.1 sigma): two random bytes make one normal deviate."""
    nd = statistics.NormalDist()
    q = np.array([nd.inv_cdf((i + 0.5) / 256) for i in range(256)])
    out: F32 = (q / (q.std() * math.sqrt(2))).astype(np.float32)
    out.flags.writeable = False
    return out


def _expose(img: F32, sensor: Sensor, rng: np.random.Generator) -> NDArray[np.uint8] | NDArray[np.uint16]:
    """Add shot and read noise to the expected signal (DN, modified in place) and quantise."""
    full = (1 << sensor.bit_depth) - 1
    if sensor.noise:  # the signal is >= 0: transmissions and background are
        e_per_dn = sensor.full_well_e / full
        draw = rng.bit_generator.random_raw(img.size // 4 + 1).view(np.uint8)[: 2 * img.size]
        draw = draw.reshape(2, *img.shape)
        noise = cast(F32, cv2.LUT(draw[0], _normal_pair(), dst=scratch("noise", img.shape, np.float32)))
        sd = cast(F32, cv2.LUT(draw[1], _normal_pair(), dst=scratch("sd", img.shape, np.float32)))
        cv2.add(noise, sd, dst=noise)
        if sensor.bit_depth == 8:  # sigma(signal) from a table of the rounded signal
            rounded = cv2.convertScaleAbs(img, dst=scratch("u8", img.shape, np.uint8))
            sd = cast(F32, cv2.LUT(rounded, _noise_sd(sensor.full_well_e, sensor.read_noise_e), dst=sd))
        else:
            sd = np.sqrt(img / e_per_dn + (sensor.read_noise_e / e_per_dn) ** 2)
        noise *= sd
        cv2.add(img, noise, dst=img)
        cv2.threshold(img, 0.0, 0.0, cv2.THRESH_TOZERO, dst=img)
    if sensor.bit_depth == 8:  # rounds to nearest and saturates at 255
        return cast(NDArray[np.uint8], cv2.convertScaleAbs(img))
    img += 0.5
    np.clip(img, 0.0, float(full), out=img)
    return img.astype(np.uint16)


@lru_cache(maxsize=4)
def _noise_sd(full_well_e: float, read_noise_e: float) -> F32:
    """Noise sigma (DN) of an 8-bit signal of 0..255 DN: shot plus read noise."""
    e_per_dn = full_well_e / 255
    out = np.sqrt(np.arange(256) / e_per_dn + (read_noise_e / e_per_dn) ** 2).astype(np.float32)
    out.flags.writeable = False
    return out
