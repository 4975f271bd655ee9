"""The simulated bench's world: the scene's parameters, the state of every axis, ground truth.

Frames and units (docs/method.md): every position is in um and every vector a unit vector in the
manipulator frame M (x, y horizontal, z up); angles are degrees. The sphere sits on a two-axis
platform turning it by ``R = Rx(theta_x) @ Ry(theta_y)`` (stacking ``"Rx.Ry"``) or
``Ry(theta_y) @ Rx(theta_x)`` (``"Ry.Rx"``), right-handed, about the rotation centre (the sphere
centre by default). The manipulator's reading is the tube tip's position in M, in steps of
``resolution_um``. A focus stage's reading is the depth ``a.(p - p_c)`` of its camera's focal
plane; moving it changes blur only. The hole centre is the centre of the rim circle,
``O + sqrt(R^2 - r^2) h``.

Frames are deterministic: the noise of frame ``k`` (counted per camera from 0) of camera ``c``
is drawn from ``SFC64(SeedSequence([seed, crc32(c), k]))``; the rest is a function of the state.
"""

from __future__ import annotations

import math
import zlib
from typing import Any

import numpy as np
from numpy.typing import NDArray

from microalign.devices.sim.params import (
    PAPER_ROTATIONS,
    PAPER_SCALES,
    BenchParams,
    CameraParams,
    nearest_rotation,
)
from microalign.devices.sim.render import render
from microalign.devices.sim.scene import Hole, Optics, Scene, Sensor, Sphere, Tube, View, project
from microalign.engine import LimitError
from microalign.engine.protocols import Stacking

__all__ = ["World", "rotation_matrix"]

Vec3 = tuple[float, float, float]
Range = tuple[float, float]


def rotation_matrix(angles_deg: tuple[float, float], stacking: Stacking) -> NDArray[np.float64]:
    """The platform's rotation (3x3, acting on the sample's vectors in M) for ``(tx, ty)`` deg."""
    tx, ty = (math.radians(a) for a in angles_deg)
    rx = np.array([[1, 0, 0], [0, math.cos(tx), -math.sin(tx)], [0, math.sin(tx), math.cos(tx)]])
    ry = np.array([[math.cos(ty), 0, math.sin(ty)], [0, 1, 0], [-math.sin(ty), 0, math.cos(ty)]])
    rot: NDArray[np.float64] = rx @ ry if stacking == "Rx.Ry" else ry @ rx
    return rot


def _vec(x: NDArray[np.float64] | tuple[float, ...]) -> Vec3:
    a, b, c = (float(v) for v in x)
    return (a, b, c)


def _outside(value: float, limits: Range) -> bool:
    return not (math.isfinite(value) and limits[0] <= value <= limits[1])


class World:
    """The scene, the state of the platform, manipulator and focus stages, and the truth.

    Devices call the ``move_*``/``rotate_*`` methods with their own name as ``who``; a target
    outside the limits raises :class:`LimitError` and changes nothing."""

    def __init__(self, params: BenchParams, name: str = "bench") -> None:
        self.params, self.name = params, name
        opt = params.optics
        na, lam = opt.numerical_aperture, opt.wavelength_um
        self.optics = Optics(
            0.21 * lam / na,
            na / (2 * math.sqrt(1 - na * na)),
            opt.perspective_distance_um or math.inf,
            opt.psf,
            opt.halo_fraction,
            opt.halo_scale,
            opt.halo_offset_um,
            opt.dof_plateau_um,
        )
        self.depth_of_field_um = lam / (2 * na * na)
        pl = params.platform
        self._angles: tuple[float, float] = pl.initial_deg
        r0 = rotation_matrix(pl.initial_deg, pl.stacking)
        o_init = np.asarray(params.sphere.centre_um, dtype=float)
        self._pivot = np.asarray(pl.rotation_centre_um or params.sphere.centre_um, dtype=float)
        self._o_zero = self._pivot + r0.T @ (o_init - self._pivot)
        self._h_zero = r0.T @ np.asarray(params.hole.vector)
        self._h_initial = _vec(params.hole.vector)
        tb = params.tube
        tip = tb.tip_um or _vec(self.hole_centre_um() + tb.standoff_um * np.asarray(tb.vector))
        self._tip = self._checked_tip(tip, "initialise")
        self.views = {c: self._make_view(c, cam) for c, cam in params.cameras.items()}
        self.focus_limits = {c: cam.focus_limits_um for c, cam in params.cameras.items()}
        self._focus = {
            c: cam.equator_focus_um if cam.focus_initial_um is None else cam.focus_initial_um
            for c, cam in params.cameras.items()
        }
        for c, f in self._focus.items():
            if _outside(f, self.focus_limits[c]):
                raise LimitError(
                    name,
                    "initialise",
                    None,
                    f"camera {c!r}: initial focus {f} um "
                    f"is outside the focus limits {self.focus_limits[c]} um",
                )
        self._frames = dict.fromkeys(params.cameras, 0)
        s = params.sensor
        self._sensors = {
            c: Sensor(
                s.bit_depth,
                s.background_level,
                s.full_well_e,
                s.read_noise_e,
                s.noise,
                s.gradient,
                s.vignetting,
                s.dust_specks,
                params.seed * 7919 + zlib.crc32(c.encode()),
                s.prnu,
                s.dsnu,
                s.hot_pixels,
            )
            for c in params.cameras
        }

    # ------------------------------------------------------------------ geometry
    def rotation(self) -> NDArray[np.float64]:
        """The platform's current rotation (3x3) from its zero position."""
        return rotation_matrix(self._angles, self.params.platform.stacking)

    def sphere_centre_um(self) -> NDArray[np.float64]:
        """Where the sphere centre is now (M)."""
        centre: NDArray[np.float64] = self._pivot + self.rotation() @ (self._o_zero - self._pivot)
        return centre

    def hole_vector(self) -> NDArray[np.float64]:
        """The hole's current unit direction (M), outward from the sphere centre."""
        h: NDArray[np.float64] = self.rotation() @ self._h_zero
        return h

    def hole_centre_um(self) -> NDArray[np.float64]:
        """The rim circle's centre now (M): ``O + sqrt(R^2 - r^2) h``."""
        radius, r = self.params.sphere.radius_um, self.params.hole.diameter_um / 2
        return self.sphere_centre_um() + math.sqrt(radius**2 - r**2) * self.hole_vector()

    def _make_view(self, name: str, cam: CameraParams) -> View:
        rot = nearest_rotation(cam.rotation or PAPER_ROTATIONS[name], f"camera {name!r}")
        n, o, a = rot[:, 0], rot[:, 1], rot[:, 2]
        kx, ky = cam.scale_um_per_px or PAPER_SCALES[name]
        w, h = cam.image_size_px
        u0, v0 = cam.principal_point_px or ((w - 1) / 2, (h - 1) / 2)
        centre = self.sphere_centre_um()
        if cam.sphere_centre_px is not None:
            su, sv = cam.sphere_centre_px
        else:  # sphere centre's image on the frame's mid-line, the hole 1/6 frame from the edge
            dh = self.hole_centre_um() - centre
            du, dv = float(n @ dh) / kx, float(o @ dh) / ky
            su, sv = (w - 1) / 2, (h - 1) / 2
            if abs(dv) >= abs(du):
                sv -= math.copysign(h / 3, dv) + dv
            else:
                su -= math.copysign(w / 3, du) + du
        z0 = cam.equator_focus_um
        m = self.optics.magnification(z0)
        origin = centre - (su - u0) * kx / m * n - (sv - v0) * ky / m * o - z0 * a
        return View(_vec(n), _vec(o), _vec(a), (kx, ky), (w, h), (u0, v0), _vec(origin))

    def scene(self) -> Scene:
        """The snapshot the renderer draws."""
        sp, ho, tb = self.params.sphere, self.params.hole, self.params.tube
        edge, inner = sp.edge_transmission, sp.interior_transmission
        mid = (edge + inner) / 2
        e = sp.shell_thickness_um
        steps: tuple[tuple[float, float], ...] = (
            (0.0, edge - 1.0),
            (-sp.edge_band_um, mid - edge),
            (-2 * sp.edge_band_um, inner - mid),
            (-e + 0.5, -0.2 * inner),
            (-e - 0.5, 0.2 * inner),
        )
        if sp.limb_halo_contrast > 0:  # a bright ring, +c across its width, on either side of the band
            c, wr = sp.limb_halo_contrast, sp.limb_halo_width_um
            outer = wr if sp.limb_halo_side == "outside" else -2 * sp.edge_band_um
            steps = (*steps, (outer, c), (outer - wr, -c))
        # the renderer reads the profile's reach from its first and last steps: keep them in order
        steps = tuple(sorted(steps, key=lambda step: -step[0]))
        sphere = Sphere(_vec(self.sphere_centre_um()), sp.radius_um, steps)
        hole = Hole(
            _vec(self.hole_centre_um()),
            _vec(self.hole_vector()),
            ho.diameter_um / 2,
            ho.depth_um,
            ho.rim_width_um,
            ho.rim_contrast,
            ho.bottom_contrast,
            ho.wall_contrast,
            ho.interior_gain,
        )
        r_out = tb.outer_diameter_um / 2
        tube = Tube(
            self._tip,
            tb.vector,
            r_out,
            r_out - tb.wall_thickness_um,
            tb.length_um,
            tb.wall_transmission,
            tb.lumen_transmission,
            tb.halo_contrast,
            tb.halo_width_um,
            tb.inner_wall_contrast,
            tb.inner_wall_width_um,
            tb.wall_edge_width_um,
            tb.wall_glass_transmission,
        )
        return Scene(sphere, hole, tube, self.optics)

    # ------------------------------------------------------------------ cameras
    def grab(self, camera: str) -> NDArray[np.uint8] | NDArray[np.uint16]:
        """Render the next frame of ``camera`` (advances its frame counter)."""
        k = self._frames[camera]
        self._frames[camera] = k + 1
        seq = np.random.SeedSequence([self.params.seed, zlib.crc32(camera.encode()), k])
        rng = np.random.Generator(np.random.SFC64(seq))
        return render(self.scene(), self.views[camera], self._sensors[camera], self._focus[camera], rng)

    def bit_depth(self, camera: str) -> int:
        """The camera's sensor bit depth (a 12-bit sensor's frames are uint16 up to 4095)."""
        return self._sensors[camera].bit_depth

    def frame_count(self, camera: str) -> int:
        """How many frames ``camera`` has grabbed (the next frame's sequence number)."""
        return self._frames[camera]

    # ------------------------------------------------------------------ axes
    def focus_um(self, camera: str) -> float:
        """The focus stage position (um) of ``camera``."""
        return self._focus[camera]

    def move_focus(self, camera: str, position_um: float, who: str) -> None:
        """Move ``camera``'s focus stage; :class:`LimitError` outside its limits."""
        lim = self.focus_limits[camera]
        if _outside(position_um, lim):
            raise LimitError(
                who,
                f"move_to({position_um})",
                None,
                f"{position_um} um is outside the focus limits {lim} um; nothing was moved",
            )
        self._focus[camera] = float(position_um)

    def manipulator_um(self) -> Vec3:
        """The manipulator's reading: the tube tip (M), um."""
        return self._tip

    def manipulator_limits(self) -> tuple[Range, Range, Range]:
        """Travel limits of x, y, z (um)."""
        mp = self.params.manipulator
        return (mp.limits_x_um, mp.limits_y_um, mp.limits_z_um)

    def _checked_tip(self, target: Vec3, command: str, who: str | None = None) -> Vec3:
        for axis, value, lim in zip("xyz", target, self.manipulator_limits(), strict=True):
            if _outside(value, lim):
                raise LimitError(
                    who or self.name,
                    command,
                    None,
                    f"{axis} = {value} um is outside the travel limits {lim} um; nothing was moved",
                )
        res = self.params.manipulator.resolution_um
        return _vec(tuple(round(v / res) * res for v in target))

    def move_manipulator(self, target_um: Vec3, who: str) -> None:
        """Move the tube tip to ``target_um`` (rounded to the resolution)."""
        self._tip = self._checked_tip(target_um, f"move_to({tuple(target_um)})", who)

    def platform_deg(self) -> tuple[float, float]:
        """The platform's ``(theta_x, theta_y)`` in degrees."""
        return self._angles

    def platform_limits(self) -> tuple[Range, Range]:
        """Limits of theta_x and theta_y (deg)."""
        return (self.params.platform.limits_x_deg, self.params.platform.limits_y_deg)

    def rotate_platform(self, angles_deg: tuple[float, float], who: str) -> None:
        """Turn the platform to absolute ``(theta_x, theta_y)`` deg."""
        for axis, value, lim in zip("xy", angles_deg, self.platform_limits(), strict=True):
            if _outside(value, lim):
                raise LimitError(
                    who,
                    f"rotate_to({tuple(angles_deg)})",
                    None,
                    f"theta_{axis} = {value} deg is outside the limits {lim} deg; nothing was moved",
                )
        self._angles = (float(angles_deg[0]), float(angles_deg[1]))

    # ------------------------------------------------------------------ truth
    def truth(self) -> dict[str, Any]:
        """Ground truth, JSON-compatible: unit vectors in M, positions um, image points px."""
        h, t = self.hole_vector(), np.asarray(self.params.tube.vector)
        centre, hole_c = self.sphere_centre_um(), self.hole_centre_um()
        radius = self.params.sphere.radius_um
        cams: dict[str, Any] = {}
        for c, view in self.views.items():
            su, sv, sz = project(view, self.optics, _vec(centre))
            hu, hv, hz = project(view, self.optics, _vec(hole_c))
            tu, tv, tz = project(view, self.optics, self._tip)
            m = self.optics.magnification(sz)
            rot = np.column_stack([view.n, view.o, view.a])
            cams[c] = {
                "sphere_centre_px": [su, sv],
                "sphere_radius_px": [radius * m / view.scale[0], radius * m / view.scale[1]],
                "hole_centre_px": [hu, hv],
                "tube_tip_px": [tu, tv],
                "focus_um": self._focus[c],
                "focus_equator_um": sz,
                "focus_hole_um": hz,
                "focus_tube_tip_um": tz,
                "rotation": rot.tolist(),
                "scale_um_per_px": list(view.scale),
                "image_size_px": list(view.size),
                "principal_point_px": list(view.principal),
                "origin_um": list(view.origin),
                "frames": self._frames[c],
            }
        return {
            "simulated": True,
            "seed": self.params.seed,
            "hole_vector_initial": list(self._h_initial),
            "hole_vector_final": h.tolist(),
            "tube_vector": t.tolist(),
            "hole_tube_angle_deg": math.degrees(
                math.atan2(float(np.linalg.norm(np.cross(h, t))), float(h @ t))
            ),
            "sphere_centre_um": centre.tolist(),
            "sphere_radius_um": radius,
            "hole_centre_um": hole_c.tolist(),
            "hole_diameter_um": self.params.hole.diameter_um,
            "tube_tip_um": list(self._tip),
            "tube_outer_diameter_um": self.params.tube.outer_diameter_um,
            "platform_angles_deg": list(self._angles),
            "platform_stacking": self.params.platform.stacking,
            "manipulator_position_um": list(self._tip),
            "depth_of_field_um": self.depth_of_field_um,
            "cameras": cams,
        }
