"""Parameters of the simulated bench (``sim.bench``'s ``with:`` block), checked by pydantic, and
of the sim devices' ``fault:`` knob.

Units are in the names; vectors are in the manipulator frame M and normalised on input (a zero
vector is refused); ranges are ``(low, high)``. The true calibration defaults to the paper's
matrices (docs/method.md) with R_R's typo corrected (0.0482 -> 0.482), each replaced by its nearest
proper rotation (SVD polar factor), and the printed scales.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_validator, model_validator

from microalign.engine.protocols import Stacking

__all__ = [
    "PAPER_ROTATIONS",
    "PAPER_SCALES",
    "BenchParams",
    "CameraParams",
    "FaultParams",
    "HoleParams",
    "ManipulatorFaultParams",
    "ManipulatorParams",
    "OpticsParams",
    "PlatformParams",
    "SensorParams",
    "SphereParams",
    "StageFaultParams",
    "TubeParams",
    "nearest_rotation",
]

Vec3 = tuple[float, float, float]
Pair = tuple[float, float]
Rows = tuple[Vec3, Vec3, Vec3]

PAPER_ROTATIONS: dict[str, Rows] = {
    "L": ((-0.999, 0.012, -0.054), (-0.051, -0.514, 0.856), (-0.019, 0.858, 0.514)),
    "R": ((0.031, 0.482, -0.876), (-0.999, 0.010, -0.033), (0.012, 0.876, 0.482)),
}
"""The paper's ^M R_c as rows (columns n, o, a), R_R's 0.0482 corrected to 0.482."""
PAPER_SCALES: dict[str, Pair] = {"L": (0.310, 0.313), "R": (0.310, 0.311)}
"""The paper's (k_x, k_y) in um/px."""
ORTHONORMAL_TOLERANCE = 0.02


def _unit(v: Vec3) -> Vec3:
    scale = max(abs(float(c)) for c in v)  # scaled first: (1e308, 1e308, 0) has a direction too
    norm = scale * float(np.linalg.norm([float(c) / scale for c in v])) if 0 < scale < math.inf else 0.0
    if norm < 1e-9:
        raise ValueError(
            f"{list(v)} is a zero vector and has no direction: give a non-zero "
            "vector in the manipulator frame (it is normalised)"
        )
    x, y, z = (float(c) / norm for c in v)
    return (x, y, z)


def _ordered(r: Pair) -> Pair:
    if not r[0] < r[1]:
        raise ValueError(f"limits {list(r)} must be (low, high) with low < high")
    return r


UnitVector = Annotated[Vec3, AfterValidator(_unit)]
Limits = Annotated[Pair, AfterValidator(_ordered)]


def nearest_rotation(rows: Rows, what: str) -> NDArray[np.float64]:
    """The proper rotation nearest (SVD polar factor) to a matrix given as rows whose columns
    ``n, o, a`` are orthonormal within 0.02; :class:`ValueError` naming the column otherwise."""
    m = np.asarray(rows, dtype=float)
    det = float(np.linalg.det(m))
    if det <= 0:
        raise ValueError(
            f"{what}: rotation has determinant {det:.4f} <= 0; columns n, o, a "
            "must be a right-handed orthonormal frame (a = n x o)"
        )
    gram = m.T @ m - np.eye(3)
    if np.abs(gram).max() > ORTHONORMAL_TOLERANCE:
        names = "noa"
        norms = np.sqrt(np.diag(gram) + 1)
        off = np.abs(gram - np.diag(np.diag(gram)))
        i, j = np.unravel_index(int(np.argmax(off)), off.shape)
        bad = [
            f"column {names[k]} has norm {norms[k]:.4f}"
            for k in range(3)
            if abs(norms[k] - 1) > ORTHONORMAL_TOLERANCE / 2
        ]
        if off[i, j] > ORTHONORMAL_TOLERANCE:
            bad.append(f"columns {names[i]} and {names[j]} have dot product {gram[i, j]:.4f}")
        raise ValueError(
            f"{what}: rotation is not orthonormal within {ORTHONORMAL_TOLERANCE}: " + "; ".join(bad)
        )
    u, _, vt = np.linalg.svd(m)
    rot: NDArray[np.float64] = u @ vt
    return rot


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, validate_default=True)


class SphereParams(_Model):
    """The hollow sphere."""

    radius_um: float = Field(250.0, gt=0, description="Outer radius of the sphere.")
    centre_um: Vec3 = Field((0.0, 0.0, 0.0), description="Sphere centre (M) at the initial platform angles.")
    shell_thickness_um: float = Field(
        12.0, gt=0, description="Shell thickness; its inner wall shows as a faint ring."
    )
    edge_band_um: float = Field(
        2.5, gt=0, description="Width of the dark refraction band inside the silhouette."
    )
    edge_transmission: float = Field(0.18, ge=0, le=1, description="Transmission of the refraction band.")
    interior_transmission: float = Field(
        0.8, ge=0, le=1, description="Transmission of the sphere inside the band."
    )
    limb_halo_contrast: float = Field(
        0.0,
        ge=0,
        le=1,
        description="A bright refraction ring at the limb, as transmission added to what it lies on "
        "(light the shell's edge bends into a narrow ring); 0: none.",
    )
    limb_halo_width_um: float = Field(
        2.0, gt=0, description="Width of the limb's bright ring (used when limb_halo_contrast > 0)."
    )
    limb_halo_side: Literal["outside", "inside"] = Field(
        "outside",
        description="Where the limb's bright ring lies: 'outside' the silhouette (from it outwards: the "
        "silhouette stays the step into the dark band) or 'inside', between the refraction band and "
        "the interior.",
    )


class HoleParams(_Model):
    """The hole: a short cylinder into the shell."""

    vector: UnitVector = Field(
        (-0.0599, 0.1073, 0.9924),
        description="Hole direction at the initial platform angles: "
        "from the sphere centre out through the hole centre (M); normalised.",
    )
    diameter_um: float = Field(20.0, gt=0, description="Diameter of the hole.")
    depth_um: float = Field(8.0, ge=0, description="Length of the bore into the shell.")
    rim_width_um: float = Field(1.2, gt=0, description="Width of the dark line at the rim.")
    rim_contrast: float = Field(0.55, ge=0, le=1, description="Darkness of the rim line.")
    bottom_contrast: float = Field(
        0.25, ge=0, le=1, description="Darkness of the line at the bore's bottom edge."
    )
    wall_contrast: float = Field(0.15, ge=0, le=1, description="Darkening where the bore's wall is seen.")
    interior_gain: float = Field(0.12, ge=0, le=1, description="Brightening where one sees through the bore.")


class TubeParams(_Model):
    """The glass tube on the manipulator."""

    vector: UnitVector = Field(
        (0.0303, 0.0115, 0.9995), description="Tube axis from the tip towards the body (M); normalised."
    )
    outer_diameter_um: float = Field(17.0, gt=0, description="Outer diameter of the tube.")
    wall_thickness_um: float = Field(1.2, gt=0, description="Glass wall thickness.")
    length_um: float = Field(3000.0, gt=0, description="Length of the tube from its tip.")
    tip_um: Vec3 | None = Field(
        None,
        description="Initial tip position (M), which is the manipulator's reading; "
        "None: standoff_um from the hole centre along the tube vector.",
    )
    standoff_um: float = Field(100.0, description="Tip distance from the hole centre when tip_um is None.")
    wall_transmission: float = Field(0.3, ge=0, le=1, description="Transmission of the walls seen edge-on.")
    lumen_transmission: float = Field(
        0.92,
        ge=0,
        le=1.5,
        description="Transmission of the tube between its walls; above 1 the capillary focuses light "
        "into its lumen (brighter than the background, clipped at full scale by the sensor).",
    )
    wall_edge_width_um: float | None = Field(
        None,
        gt=0,
        description="Width of the dark band at each wall's outer surface (grazing rays refracted out "
        "of the aperture): None: the whole wall is dark (wall_transmission across wall_thickness_um); "
        "a width below wall_thickness_um: only that band, the rest of the wall transmitting "
        "wall_glass_transmission.",
    )
    wall_glass_transmission: float = Field(
        0.9,
        ge=0,
        le=1.5,
        description="Transmission of the wall's glass between its outer dark band and the inner wall "
        "(used only with wall_edge_width_um).",
    )
    halo_contrast: float = Field(
        0.0,
        ge=0,
        le=1,
        description="A bright refraction halo just outside each outer wall (Becke-like), as "
        "transmission added to the background's 1; 0: none.",
    )
    halo_width_um: float = Field(
        1.5, gt=0, description="Width of the halo outside each wall (used when halo_contrast > 0)."
    )
    inner_wall_contrast: float = Field(
        0.0,
        ge=0,
        le=1,
        description="Darkness of the inner wall's line (a second, thinner dark line wall_thickness_um "
        "inside each outer edge), relative to what it lies on; 0: none.",
    )
    inner_wall_width_um: float = Field(
        0.4,
        gt=0,
        description="Width of the inner wall's line, centred on the inner wall (used when "
        "inner_wall_contrast > 0; at most wall_thickness_um).",
    )

    @model_validator(mode="after")
    def _glass_only_with_edge(self) -> TubeParams:
        if "wall_glass_transmission" in self.model_fields_set and self.wall_edge_width_um is None:
            raise ValueError(
                "wall_glass_transmission is used only with wall_edge_width_um (without it the whole "
                "wall transmits wall_transmission): give wall_edge_width_um or leave it out"
            )
        return self


class PlatformParams(_Model):
    """The two-axis rotary platform carrying the sphere."""

    stacking: Stacking = Field(
        "Rx.Ry", description="'Rx.Ry': R = Rx(theta_x) @ Ry(theta_y); 'Ry.Rx': R = Ry(theta_y) @ Rx(theta_x)."
    )
    limits_x_deg: Limits = Field((-30.0, 30.0), description="Limits of theta_x.")
    limits_y_deg: Limits = Field((-30.0, 30.0), description="Limits of theta_y.")
    initial_deg: Pair = Field((0.0, 0.0), description="Initial (theta_x, theta_y).")
    rotation_centre_um: Vec3 | None = Field(
        None, description="Point the platform turns about (M); None: the sphere centre."
    )


class ManipulatorParams(_Model):
    """The three-axis manipulator holding the tube."""

    resolution_um: float = Field(0.04, gt=0, description="Step size; targets are rounded to it.")
    limits_x_um: Limits = Field((-12700.0, 12700.0), description="Travel limits of x.")
    limits_y_um: Limits = Field((-12700.0, 12700.0), description="Travel limits of y.")
    limits_z_um: Limits = Field((-12700.0, 12700.0), description="Travel limits of z.")


class OpticsParams(_Model):
    """The microscopes' optics (both cameras)."""

    numerical_aperture: float = Field(
        0.28, gt=0, lt=1, description="NA; depth of field = wavelength / (2 NA^2)."
    )
    wavelength_um: float = Field(0.55, gt=0, description="Illumination wavelength.")
    perspective_distance_um: float | None = Field(
        None,
        gt=0,
        description="Slight perspective: magnification D/(D + depth) per object; None: orthographic.",
    )
    psf: Literal["gaussian", "disc", "halo"] = Field(
        "gaussian",
        description="Point-spread family of the defocus blur: 'gaussian' (sigma^2 = sigma0^2 + (beta dz)^2), "
        "'disc' (a uniform defocus disc of radius tan(asin NA) |dz|, the in-focus blur in quadrature), "
        "'halo' (the Gaussian core plus a wide Gaussian halo).",
    )
    halo_fraction: float = Field(
        0.35, ge=0, le=1, description="psf 'halo': the fraction of the light in the halo."
    )
    halo_scale: float = Field(
        3.0,
        ge=1,
        description="psf 'halo': the halo's sigma is halo_scale times the core's plus halo_offset_um.",
    )
    halo_offset_um: float = Field(
        2.0, ge=0, description="psf 'halo': added to the halo's sigma (its size in focus, over the core's)."
    )
    dof_plateau_um: float = Field(
        0.0,
        ge=0,
        description="Depth across which defocus does not count (a flat-topped focus curve): "
        "the blur grows with max(|dz| - dof_plateau_um/2, 0).",
    )

    @model_validator(mode="after")
    def _halo_only(self) -> OpticsParams:
        given = sorted(f for f in self.model_fields_set if f.startswith("halo_"))
        if given and self.psf != "halo":
            verb = "is" if len(given) == 1 else "are"
            raise ValueError(
                f"{', '.join(given)} {verb} used only with psf: halo (psf is {self.psf!r}): "
                "set psf: halo or leave them out"
            )
        return self


class SensorParams(_Model):
    """Exposure, noise and the optional realism knobs (both cameras)."""

    bit_depth: Literal[8, 10, 12, 16] = Field(8, description="Bits per pixel (uint8 or uint16).")
    background_level: float = Field(
        0.78, gt=0, le=1, description="Background brightness, fraction of full scale."
    )
    full_well_e: float = Field(8000.0, gt=0, description="Electrons at full scale (shot noise).")
    read_noise_e: float = Field(30.0, ge=0, description="Read noise, electrons rms.")
    noise: bool = Field(True, description="Add shot and read noise.")
    gradient: tuple[Annotated[float, Field(ge=-1, le=1)], Annotated[float, Field(ge=-1, le=1)]] = Field(
        (0.06, -0.04),
        description="Illumination change across the width and the height, as fractions of the background.",
    )
    vignetting: float = Field(0.0, ge=0, lt=1, description="Relative light loss at the corners.")
    dust_specks: int = Field(0, ge=0, le=500, description="Out-of-focus dust specks per camera.")
    prnu: float = Field(
        0.0,
        ge=0,
        le=0.2,
        description="Photo-response non-uniformity: per-pixel gain spread, relative rms (e.g. 0.01); "
        "fixed per camera for a seed.",
    )
    dsnu: float = Field(
        0.0,
        ge=0,
        le=0.1,
        description="Dark-signal non-uniformity: per-pixel offset spread, rms as a fraction of full "
        "scale (zero mean: the black level is subtracted); fixed per camera for a seed.",
    )
    hot_pixels: int = Field(
        0,
        ge=0,
        le=100000,
        description="Hot pixels per camera: fixed pixels with a dark signal of 5 % to 100 % of full "
        "scale (log-uniform), at most one pixel in a hundred.",
    )


class CameraParams(_Model):
    """One camera's true calibration, image and focus stage."""

    rotation: Rows | None = Field(
        None,
        description="^M R_c as rows (columns n, o, a in M); replaced by its nearest "
        "rotation. None: the paper's (for L or R).",
    )
    scale_um_per_px: Pair | None = Field(None, description="(k_x, k_y); None: the paper's.")
    image_size_px: tuple[int, int] = Field((1280, 960), description="(width, height).")
    principal_point_px: Pair | None = Field(None, description="(u0, v0); None: image centre.")
    sphere_centre_px: Pair | None = Field(
        None,
        description="Where the sphere centre images; None: on the frame's mid-line, with "
        "the hole a sixth of the frame from the edge nearest the sphere centre's image.",
    )
    equator_focus_um: float = Field(
        0.0, description="Stage position focused on the sphere centre at the initial platform angles."
    )
    focus_limits_um: Limits = Field((-5000.0, 5000.0), description="Focus stage travel limits.")
    focus_initial_um: float | None = Field(None, description="Initial stage position; None: equator.")

    @model_validator(mode="after")
    def _check(self) -> CameraParams:
        if self.scale_um_per_px is not None and min(self.scale_um_per_px) <= 0:
            raise ValueError(f"scale_um_per_px {list(self.scale_um_per_px)} must be positive")
        if min(self.image_size_px) < 16:
            raise ValueError(f"image_size_px {list(self.image_size_px)} is too small (>= 16)")
        return self


def _cameras() -> dict[str, CameraParams]:
    return {"L": CameraParams(), "R": CameraParams()}


class BenchParams(_Model):
    """Parameters of sim.bench: the world both cameras look at."""

    seed: int = Field(0, ge=0, description="Seed of the noise (frames are reproducible).")
    sphere: SphereParams = Field(default_factory=SphereParams, description="The sphere.")
    hole: HoleParams = Field(default_factory=HoleParams, description="The hole in the sphere.")
    tube: TubeParams = Field(default_factory=TubeParams, description="The glass tube.")
    platform: PlatformParams = Field(default_factory=PlatformParams, description="The rotary platform.")
    manipulator: ManipulatorParams = Field(
        default_factory=ManipulatorParams, description="The tube's manipulator."
    )
    optics: OpticsParams = Field(default_factory=OpticsParams, description="The optics.")
    sensor: SensorParams = Field(default_factory=SensorParams, description="The image sensors.")
    cameras: dict[str, CameraParams] = Field(
        default_factory=_cameras,
        min_length=1,
        description="Cameras by name with their true calibration: L and R (the paper's) always, "
        "updated by what is given here, plus any others named.",
    )

    @field_validator("cameras")
    @classmethod
    def _keep_l_and_r(cls, value: dict[str, CameraParams]) -> dict[str, CameraParams]:
        # after validation, not before: a "before" validator hands pydantic Python objects, and
        # strict validation would then refuse the lists that JSON and YAML give for tuples
        return {"L": value.get("L", CameraParams()), "R": value.get("R", CameraParams()), **value}

    @model_validator(mode="after")
    def _check(self) -> BenchParams:
        for name, cam in self.cameras.items():
            if name not in PAPER_ROTATIONS and (cam.rotation is None or cam.scale_um_per_px is None):
                raise ValueError(
                    f"camera {name!r}: give rotation and scale_um_per_px (the "
                    "paper's defaults exist only for L and R)"
                )
            nearest_rotation(cam.rotation or PAPER_ROTATIONS[name], f"camera {name!r}")
            lo, hi = cam.focus_limits_um
            for what, f in (
                ("equator_focus_um", cam.equator_focus_um),
                ("focus_initial_um", cam.focus_initial_um),
            ):
                if (
                    f is not None
                    and not lo <= f <= hi
                    and (what != "equator_focus_um" or cam.focus_initial_um is None)
                ):
                    raise ValueError(
                        f"camera {name!r}: {what} {f} is outside the focus limits {list(cam.focus_limits_um)}"
                    )
        if self.hole.diameter_um >= 2 * self.sphere.radius_um:
            raise ValueError("hole.diameter_um must be smaller than the sphere's diameter")
        if self.tube.wall_thickness_um >= self.tube.outer_diameter_um / 2:
            raise ValueError("tube.wall_thickness_um must be less than the tube's outer radius")
        tb = self.tube
        if tb.wall_edge_width_um is not None and tb.wall_edge_width_um >= tb.wall_thickness_um:
            raise ValueError(
                f"tube.wall_edge_width_um {tb.wall_edge_width_um} must be less than "
                f"tube.wall_thickness_um {tb.wall_thickness_um} (the band lies within the wall)"
            )
        if tb.inner_wall_contrast > 0 and tb.inner_wall_width_um > tb.wall_thickness_um:
            raise ValueError(
                f"tube.inner_wall_width_um {tb.inner_wall_width_um} must be at most "
                f"tube.wall_thickness_um {tb.wall_thickness_um}: the inner wall's line is thinner than the wall"
            )
        if (
            tb.inner_wall_contrast > 0
            and tb.wall_edge_width_um is not None
            and tb.wall_edge_width_um + tb.inner_wall_width_um / 2 > tb.wall_thickness_um
        ):
            raise ValueError(
                f"tube: the outer dark band (wall_edge_width_um {tb.wall_edge_width_um}) and half the "
                f"inner wall's line (inner_wall_width_um {tb.inner_wall_width_um}) must fit in "
                f"wall_thickness_um {tb.wall_thickness_um}"
            )
        if (
            tb.inner_wall_contrast > 0
            and tb.inner_wall_width_um >= tb.outer_diameter_um - 2 * tb.wall_thickness_um
        ):
            raise ValueError(
                f"tube.inner_wall_width_um {tb.inner_wall_width_um} must be less than the lumen's "
                "diameter (outer_diameter_um - 2 wall_thickness_um)"
            )
        sp = self.sphere
        if sp.limb_halo_contrast > 0 and sp.limb_halo_side == "inside":
            depth = 2 * sp.edge_band_um + sp.limb_halo_width_um
            if depth >= sp.radius_um:
                raise ValueError(
                    f"sphere: the inside limb ring reaches {depth} um in (2 edge_band_um + "
                    f"limb_halo_width_um), beyond the radius {sp.radius_um} um"
                )
        for name, cam in self.cameras.items():
            w, h = cam.image_size_px
            if self.sensor.hot_pixels > w * h // 100:
                raise ValueError(
                    f"sensor.hot_pixels {self.sensor.hot_pixels} is more than one pixel in a hundred "
                    f"of camera {name!r}'s {w} x {h} frame ({w * h // 100})"
                )
        pl = self.platform
        for axis, value, (lo, hi) in zip(
            "xy", pl.initial_deg, (pl.limits_x_deg, pl.limits_y_deg), strict=True
        ):
            if not lo <= value <= hi:
                raise ValueError(
                    f"platform.initial_deg theta_{axis} = {value} is outside its limits {[lo, hi]}"
                )
        return self


class FaultParams(_Model):
    """A simulated device fault (the ``fault:`` knob of sim.camera, sim.focus_stage,
    sim.manipulator and sim.platform): when it trips, how long it lasts, how often."""

    after: int = Field(
        ge=0,
        description="Successful commands (grabs, moves) before the fault: it trips on command after + 1, "
        "and again after as many more once it has cleared.",
    )
    lasts_s: float = Field(
        1.0, gt=0, description="How long the fault lasts from the moment it trips, on the run's clock."
    )
    times: int = Field(1, ge=1, description="How many times the fault trips in all.")


class StageFaultParams(FaultParams):
    """A simulated stall of a focus stage or platform: moves are refused while it lasts."""

    flag: str = Field(
        "FS", pattern=r"^[A-Z]{2}$", description="The warning flag reported while the stage is stalled."
    )


class ManipulatorFaultParams(FaultParams):
    """A simulated knock of the manipulator: the reading is off the true tip while it lasts."""

    offset_um: Vec3 = Field(
        description="Added to the reading (M, um) from the move the fault trips on (which completes) "
        "until it clears; the tip itself, as the cameras see it, does not move."
    )
