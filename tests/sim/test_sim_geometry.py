"""Rendered geometry against analytic projections (docs/method.md conventions, computed here from the
truth's calibration): silhouette edge points, the hole rim's centre, platform rotations."""

from __future__ import annotations

import math

import numpy as np
import pytest
from simhelpers import (
    PLAIN_HOLE,
    QUIET,
    build_rig,
    fit_conic_centre,
    ncdf,
    npdf,
    project_truth,
)


def silhouette_edges(
    img: np.ndarray, cam: dict, band_um: float, bin_deg: float = 2.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sub-pixel silhouette edge points along radial profiles.

    Pixels within -3.5..+3 um of the projected circle (signed distance ``s``, um) are grouped in
    angular bins; per bin the edge model ``b (1 - c1 Phi((d - s)/sg) + c2 Phi((d - w - s)/sg))``
    (the outer edge of the dark band and its inner side, ``w`` the band width) is fitted by
    Gauss-Newton. Returns the bins' angles (rad), the edge offsets ``d`` (um, outward positive)
    and those offsets in px along the normal."""
    (cu, cv), (kx, ky) = cam["sphere_centre_px"], cam["scale_um_per_px"]
    radius = cam["sphere_radius_px"][0] * kx
    vv, uu = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    x, y = (uu - cu) * kx, (vv - cv) * ky
    s = np.hypot(x, y) - radius
    near = (s > -3.5) & (s < 3.0)
    ang, s, val = np.arctan2(y[near], x[near]), s[near], img[near].astype(float)
    bins = np.floor(np.degrees(ang) / bin_deg).astype(int)
    out_a, out_d, out_px = [], [], []
    for b in np.unique(bins):
        sel = bins == b
        if sel.sum() < 150:
            continue
        si, fi = s[sel], val[sel]
        p = np.array([np.percentile(fi, 95), 0.8, 0.5, 0.0, 0.5])
        for _ in range(30):
            lev, c1, c2, d, sg = p
            x1, x2 = (d - si) / sg, (d - band_um - si) / sg
            f1, f2, g1, g2 = ncdf(x1), ncdf(x2), npdf(x1), npdf(x2)
            model = lev * (1 - c1 * f1 + c2 * f2)
            jac = np.column_stack(
                [
                    model / lev,
                    -lev * f1,
                    lev * f2,
                    lev * (-c1 * g1 + c2 * g2) / sg,
                    lev * (c1 * g1 * x1 - c2 * g2 * x2) / sg,
                ]
            )
            step, *_ = np.linalg.lstsq(jac, fi - model, rcond=None)
            p = p + step
            if abs(step[3]) < 1e-7:
                break
        a = math.radians((b + 0.5) * bin_deg)
        out_a.append(a)
        out_d.append(p[3])
        out_px.append(p[3] * math.hypot(math.cos(a) / kx, math.sin(a) / ky))
    return np.array(out_a), np.array(out_d), np.array(out_px)


def circle_fit(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """Geometric circle fit (Gauss-Newton from the algebraic fit)."""
    design = np.column_stack([x, y, np.ones_like(x)])
    (a, b, c), *_ = np.linalg.lstsq(design, x * x + y * y, rcond=None)
    cx, cy = a / 2, b / 2
    r = math.sqrt(c + cx * cx + cy * cy)
    for _ in range(20):
        dx, dy = x - cx, y - cy
        rho = np.hypot(dx, dy)
        jac = np.column_stack([-dx / rho, -dy / rho, -np.ones_like(x)])
        step, *_ = np.linalg.lstsq(jac, -(rho - r), rcond=None)
        cx, cy, r = cx + step[0], cy + step[1], r + step[2]
    return cx, cy, r


@pytest.mark.parametrize("camera", ["L", "R"])
def test_silhouette_edge_points_lie_on_projected_circle(camera: str) -> None:
    rig = build_rig()
    cam = rig.truth()["cameras"][camera]
    img = rig.grab_at(camera, cam["focus_equator_um"])
    ang, d_um, d_px = silhouette_edges(img, cam, band_um=2.5)
    arc = math.degrees(ang.max() - ang.min())
    assert arc > 90, arc
    print(
        f"{camera}: {len(ang)} bins over {arc:.0f} deg, edge bias {d_px.mean():+.4f} px, "
        f"rms {d_px.std():.4f} px"
    )
    assert abs(d_px.mean()) < 0.05
    assert d_px.std() < 0.1
    kx, ky = cam["scale_um_per_px"]
    radius = cam["sphere_radius_px"][0] * kx
    cx, cy, _ = circle_fit((radius + d_um) * np.cos(ang), (radius + d_um) * np.sin(ang))
    print(f"{camera}: circle centre off by ({cx / kx:+.4f}, {cy / ky:+.4f}) px")
    assert math.hypot(cx / kx, cy / ky) < 0.1


def rim_points(
    img: np.ndarray,
    centre_px: tuple[float, float],
    scale: tuple[float, float],
    reach_um: float = 14.0,
    rays: int = 360,
) -> tuple[np.ndarray, np.ndarray]:
    """Points (um, relative to ``centre_px``) of the darkest line crossed by rays from
    ``centre_px``, sub-pixel by a parabola through the three samples around each minimum."""
    import cv2

    kx, ky = scale
    t = np.arange(1.0, reach_um, 0.05)
    th = np.linspace(0, 2 * np.pi, rays, endpoint=False)
    map_u = (centre_px[0] + np.outer(np.cos(th), t) / kx).astype(np.float32)
    map_v = (centre_px[1] + np.outer(np.sin(th), t) / ky).astype(np.float32)
    prof = cv2.remap(img.astype(np.float32), map_u, map_v, cv2.INTER_LINEAR)
    i = np.clip(prof.argmin(axis=1), 1, len(t) - 2)
    rows = np.arange(rays)
    y0, y1, y2 = prof[rows, i - 1], prof[rows, i], prof[rows, i + 1]
    tm = t[i] + 0.05 * 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)
    return tm * np.cos(th), tm * np.sin(th)


@pytest.mark.parametrize(
    ("camera", "quiet", "tol_px"),
    [("L", True, 0.05), ("R", True, 0.05), ("L", False, 0.15), ("R", False, 0.15)],
)
def test_hole_rim_centre_is_the_projected_hole_centre(camera: str, quiet: bool, tol_px: float) -> None:
    """The rim line (bore, bottom edge and see-through drawn off) centres on the projection of
    the hole centre: noise-free and 16-bit, then with the default noise and 8 bits."""
    rig = build_rig({**(QUIET if quiet else {}), "hole": PLAIN_HOLE})
    truth = rig.truth()
    cam = truth["cameras"][camera]
    img = rig.grab_at(camera, cam["focus_hole_um"])
    hu, hv = cam["hole_centre_px"]
    assert np.allclose(project_truth(cam, np.asarray(truth["hole_centre_um"]))[:2], (hu, hv))
    start = (hu + 2.0, hv - 1.5)  # the locator starts off-centre
    x, y = rim_points(img, start, cam["scale_um_per_px"])
    cx, cy = fit_conic_centre(x, y)
    kx, ky = cam["scale_um_per_px"]
    err = (start[0] + cx / kx - hu, start[1] + cy / ky - hv)
    print(f"{camera}: rim centre off by ({err[0]:+.4f}, {err[1]:+.4f}) px")
    assert math.hypot(*err) < tol_px


def rot_x(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


@pytest.mark.parametrize(("stacking", "angles"), [("Rx.Ry", (8.0, -6.0)), ("Ry.Rx", (-5.0, 12.0))])
def test_platform_rotation_moves_the_hole_image_where_predicted(
    stacking: str, angles: tuple[float, float]
) -> None:
    rig = build_rig({**QUIET, "hole": PLAIN_HOLE, "platform": {"stacking": stacking}})
    before = rig.truth()
    tx, ty = angles
    rot = rot_x(tx) @ rot_y(ty) if stacking == "Rx.Ry" else rot_y(ty) @ rot_x(tx)
    h = rot @ np.asarray(before["hole_vector_initial"])
    radius, r = before["sphere_radius_um"], before["hole_diameter_um"] / 2
    hole_c = np.asarray(before["sphere_centre_um"]) + math.sqrt(radius**2 - r**2) * h
    rig.platform.rotate_to(angles)
    after = rig.truth()
    assert np.allclose(after["hole_vector_final"], h, atol=1e-12)
    assert np.allclose(after["hole_vector_initial"], before["hole_vector_initial"])
    for camera in ("L", "R"):
        cam = after["cameras"][camera]
        pu, pv, depth = project_truth(cam, hole_c)
        u0, v0, _ = project_truth(cam, np.asarray(before["hole_centre_um"]))
        assert math.hypot(pu - u0, pv - v0) > 50  # the move is large in the image
        assert np.allclose(cam["hole_centre_px"], (pu, pv), atol=1e-9)
        assert cam["focus_hole_um"] == pytest.approx(depth, abs=1e-9)
        img = rig.grab_at(camera, depth)
        start = (pu - 1.5, pv + 2.0)
        x, y = rim_points(img, start, cam["scale_um_per_px"])
        cx, cy = fit_conic_centre(x, y)
        kx, ky = cam["scale_um_per_px"]
        err = math.hypot(start[0] + cx / kx - pu, start[1] + cy / ky - pv)
        print(
            f"{stacking} {angles} {camera}: hole moved {math.hypot(pu - u0, pv - v0):.1f} px, "
            f"located {err:.4f} px from the prediction"
        )
        assert err < 0.06


def tube_centreline(ratio: np.ndarray, rows: np.ndarray, guess_u: float) -> np.ndarray:
    """Per row, the centroid (px) of the tube's darkness ``1 - ratio`` within +-45 px."""
    out = []
    for v in rows:
        p, c = 1.0 - ratio[v], guess_u
        for _ in range(6):
            x = np.arange(int(c) - 45, int(c) + 46)
            c = float((p[x] * x).sum() / p[x].sum())
        out.append(c)
    return np.array(out)


def test_manipulator_move_shifts_the_tube_image_by_the_projected_displacement() -> None:
    """A move across the tube in camera L's image plane (no depth change, so the same blur)
    shifts the tube's centreline by the projected displacement of the rounded move."""
    rig = build_rig(QUIET)
    cam = rig.truth()["cameras"]["L"]
    r = np.asarray(cam["rotation"])
    n, o, a = r[:, 0], r[:, 1], r[:, 2]
    focus = cam["focus_tube_tip_um"] + 25.0
    start = np.asarray(rig.manipulator.position_um())
    rig.manipulator.move_by((3000.0, 0.0, 0.0))  # out of view: the frame without the tube
    empty = rig.grab_at("L", focus).astype(float)
    rig.manipulator.move_to(tuple(start))
    first = rig.grab_at("L", focus) / empty
    t = np.asarray(rig.truth()["tube_vector"])
    across = np.cross(a, t - (a @ t) * a)
    rig.manipulator.move_by(tuple(6.0 * across / np.linalg.norm(across)))
    second = rig.grab_at("L", focus) / empty
    assert np.allclose(rig.manipulator.position_um(), rig.truth()["tube_tip_um"])
    moved = np.asarray(rig.manipulator.position_um()) - start  # rounded to the 0.04 um steps
    assert abs(float(a @ moved)) < 0.05
    kx, ky = cam["scale_um_per_px"]
    du, dv = float(n @ moved) / kx, float(o @ moved) / ky
    tu, tv = cam["tube_tip_px"]
    rows = np.arange(int(tv) + 60, int(tv) + 140)
    c1 = tube_centreline(first, rows, tu)
    c2 = tube_centreline(second, rows, tu + du)
    slope = np.polyfit(rows, c1, 1)[0]
    expect = du - slope * dv  # the line moved by (du, dv): compare row by row
    got = float(np.median(c2 - c1))
    print(f"tube centreline shift {got:.4f} px, predicted {expect:.4f} px")
    assert abs(got - expect) < 0.05


def test_focus_moves_change_blur_not_image_coordinates() -> None:
    rig = build_rig()
    cam = rig.truth()["cameras"]["L"]
    (cu, cv), (kx, ky) = cam["sphere_centre_px"], cam["scale_um_per_px"]
    for offset in (-1.5, 2.0):
        img = rig.grab_at("L", cam["focus_equator_um"] + offset)
        ang, d_um, _ = silhouette_edges(img, cam, band_um=2.5)
        radius = cam["sphere_radius_px"][0] * kx
        cx, cy, _ = circle_fit((radius + d_um) * np.cos(ang), (radius + d_um) * np.sin(ang))
        assert math.hypot(cx / kx, cy / ky) < 0.1
    assert rig.truth()["cameras"]["L"]["sphere_centre_px"] == [cu, cv]


def test_default_frame_holds_hole_arc_and_tube() -> None:
    """Default layout: hole, tube tip and a >= 90 deg silhouette arc inside each frame; the hole
    ~60 deg from each optical axis, its centre ~130-150 um deep and 600-700 px from the sphere's."""
    truth = build_rig().truth()
    h = np.asarray(truth["hole_vector_final"])
    for cam in truth["cameras"].values():
        w, hgt = cam["image_size_px"]
        (cu, cv), (rx, ry) = cam["sphere_centre_px"], cam["sphere_radius_px"]
        t = np.radians(np.arange(0, 360, 0.1))
        u, v = cu + rx * np.cos(t), cv + ry * np.sin(t)
        assert ((u >= 0) & (u < w) & (v >= 0) & (v < hgt)).sum() * 0.1 >= 95
        for pu, pv in (cam["hole_centre_px"], cam["tube_tip_px"]):
            assert 40 < pu < w - 40 and 40 < pv < hgt - 40
        hu, hv = cam["hole_centre_px"]
        assert 600 < math.hypot(hu - cu, hv - cv) < 700
        assert 120 < cam["focus_hole_um"] - cam["focus_equator_um"] < 160
        angle = math.degrees(math.acos(np.asarray(cam["rotation"])[:, 2] @ h))
        assert 50 < angle < 62


def test_rotation_about_an_offset_centre_moves_the_silhouette_where_predicted() -> None:
    pivot = np.array([0.0, 40.0, -30.0])
    rig = build_rig({"platform": {"rotation_centre_um": tuple(pivot)}})
    rig.platform.rotate_to((4.0, -3.0))
    truth = rig.truth()
    centre = pivot + rot_x(4.0) @ rot_y(-3.0) @ (np.zeros(3) - pivot)
    assert np.allclose(truth["sphere_centre_um"], centre, atol=1e-12)
    cam = truth["cameras"]["L"]
    assert np.allclose(cam["sphere_centre_px"], project_truth(cam, centre)[:2], atol=1e-9)
    img = rig.grab_at("L", cam["focus_equator_um"])
    _, _, d_px = silhouette_edges(img, cam, band_um=2.5)
    assert abs(d_px.mean()) < 0.05


@pytest.mark.parametrize(
    "bench",
    [
        {"hole": {"vector": [-0.054, 0.856, 0.514]}},  # the hole faces camera L's axis
        {"hole": {"vector": [1.0, 0.0, 0.05]}},  # the hole seen nearly edge-on
        {"tube": {"vector": [-0.876, -0.033, 0.482]}},  # the tube end-on in camera R
        {"tube": {"vector": [1.0, 0.0, 0.105]}},  # the tube across the image
        {"sensor": {"dust_specks": 50, "vignetting": 0.3}, "optics": {"perspective_distance_um": 1e4}},
    ],
)
def test_unusual_scenes_render(bench: dict) -> None:
    rig = build_rig(bench)
    truth = rig.truth()
    for camera in ("L", "R"):
        cam = truth["cameras"][camera]
        for focus in (cam["focus_equator_um"], cam["focus_hole_um"], cam["focus_tube_tip_um"]):
            img = rig.grab_at(camera, focus)
            assert img.shape == (960, 1280) and 0 < img.mean() < 255
