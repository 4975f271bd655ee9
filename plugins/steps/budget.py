"""``error_budget``: how wrong a pose measurement can be, from its points and its calibration.

Given two cameras' image vectors (as ``measure`` takes them) and the calibration, it reports:

- the error when all four image-vector components are off by ``+e`` px (the paper's example:
  its tube, (16, -623) and (-12, -660) px, +4 px on all four: 0.435 deg);
- the worst case over the 16 sign combinations of ``+-e`` px;
- a Monte-Carlo estimate for points with ``sigma_px`` of Gaussian error per coordinate, with
  the calibration's own uncertainty included (its axes and scales, from the calibration file's
  ``uncertainty`` when it has one, or given here), and each part alone.

``microalign analyze`` runs this step from the command line.
"""

from __future__ import annotations

from pydantic import Field, model_validator

from microalign.engine import StepContext, hookimpl, step
from microalign.plugins.steps.common import Model, Pixel, camera_model, load_calibration_cached

PAPER_TUBE: dict[str, Pixel] = {"L": (16.0, -623.0), "R": (-12.0, -660.0)}
"""The paper's tube example (docs/method.md): its image vectors in cameras L and R, px."""


class BudgetView(Model):
    image_vector_px: Pixel | None = Field(
        None, description="(du, dv) from the start point's image to the end point's, px."
    )
    from_px: Pixel | None = Field(None, description="Or: the start point's image (u, v), px.")
    to_px: Pixel | None = Field(None, description="And the end point's image (u, v), px.")

    @model_validator(mode="after")
    def _one_way(self) -> BudgetView:
        if (self.image_vector_px is None) == (self.from_px is None or self.to_px is None):
            raise ValueError("give image_vector_px, or from_px and to_px")
        return self

    def vector(self) -> Pixel:
        if self.image_vector_px is not None:
            return self.image_vector_px
        (u0, v0), (u1, v1) = self.from_px or (0.0, 0.0), self.to_px or (0.0, 0.0)
        return (u1 - u0, v1 - v0)


def _paper_tube() -> dict[str, BudgetView]:
    return {name: BudgetView(image_vector_px=v) for name, v in PAPER_TUBE.items()}


class BudgetParams(Model):
    cameras: dict[str, BudgetView] = Field(
        default_factory=_paper_tube,
        description="Exactly two cameras, by name in the calibration file; default: the paper's tube example.",
    )
    e_px: float = Field(
        4.0, ge=0, description="The error of each image-vector component for the worst case, px."
    )
    sigma_px: float = Field(
        0.1, ge=0, description="1-sigma point error per coordinate for the Monte-Carlo, px."
    )
    axis_sigma_deg: float | None = Field(
        None,
        ge=0,
        description="1-sigma error of each camera axis, deg; default: the calibration file's, else 0.",
    )
    scale_sigma_pct: float | None = Field(
        None, ge=0, description="1-sigma error of each scale, %; default: the calibration file's, else 0."
    )
    samples: int = Field(4000, ge=100, le=1_000_000, description="Monte-Carlo samples.")
    seed: int = Field(0, ge=0, description="Seed of the Monte-Carlo.")
    as_written: bool = Field(
        False,
        description="Use the calibration's rotations exactly as written, not their nearest rotations "
        "(the paper's figures were computed so).",
    )

    @model_validator(mode="after")
    def _two(self) -> BudgetParams:
        if len(self.cameras) != 2:
            raise ValueError(
                f"an error budget needs exactly two cameras, got {len(self.cameras)}: {sorted(self.cameras)}"
            )
        return self


class BudgetOutputs(Model):
    shifted_deg: float = Field(description="Error with +e px on all four image-vector components, deg.")
    worst_case_deg: float = Field(description="Largest error over the 16 sign combinations of +-e px, deg.")
    monte_carlo_mean_deg: float = Field(description="Mean error, points and calibration uncertain, deg.")
    monte_carlo_p95_deg: float = Field(description="95th percentile of the same, deg.")
    monte_carlo_max_deg: float = Field(description="Largest of the same, deg.")
    points_only_mean_deg: float = Field(description="Mean error from the points alone, deg.")
    calibration_only_mean_deg: float = Field(description="Mean error from the calibration alone, deg.")
    axis_sigma_deg: float = Field(description="The axis uncertainty used, deg.")
    scale_sigma_pct: float = Field(description="The scale uncertainty used, %.")
    e_px: float = Field(description="The e used, px.")
    sigma_px: float = Field(description="The point sigma used, px.")


@step("error_budget", params=BudgetParams, outputs=BudgetOutputs)
def error_budget(ctx: StepContext, params: BudgetParams) -> BudgetOutputs:
    """Worst-case and Monte-Carlo error of a pose measurement, calibration uncertainty included."""
    from microalign.plugins.geometry.budget import error_budget as budget
    from microalign.plugins.geometry.budget import shifted_error_deg

    names = tuple(params.cameras)
    w = params.as_written
    cams = (camera_model(ctx, names[0], as_written=w), camera_model(ctx, names[1], as_written=w))
    vectors = (params.cameras[names[0]].vector(), params.cameras[names[1]].vector())
    axis, scale = params.axis_sigma_deg, params.scale_sigma_pct
    if axis is None or scale is None:
        file_axis, file_scale = _file_uncertainty(ctx, names)
        axis = file_axis if axis is None else axis
        scale = file_scale if scale is None else scale
    b = budget(
        cams,
        vectors,
        e_px=params.e_px,
        sigma_px=params.sigma_px,
        axis_sigma_deg=axis,
        scale_sigma_pct=scale,
        samples=params.samples,
        seed=params.seed,
    )
    shifted = shifted_error_deg(cams, vectors, shift_px=(params.e_px,) * 4)
    for name, value in (
        ("shifted", shifted),
        ("worst_case", b.worst_case_deg),
        ("monte_carlo_mean", b.monte_carlo_mean_deg),
    ):
        ctx.log.scalar(f"error_budget.{name}", value, "deg")
    return BudgetOutputs(
        shifted_deg=shifted,
        worst_case_deg=b.worst_case_deg,
        monte_carlo_mean_deg=b.monte_carlo_mean_deg,
        monte_carlo_p95_deg=b.monte_carlo_p95_deg,
        monte_carlo_max_deg=b.monte_carlo_max_deg,
        points_only_mean_deg=b.points_only_mean_deg,
        calibration_only_mean_deg=b.calibration_only_mean_deg,
        axis_sigma_deg=axis,
        scale_sigma_pct=scale,
        e_px=params.e_px,
        sigma_px=params.sigma_px,
    )


def _file_uncertainty(ctx: StepContext, names: tuple[str, ...]) -> tuple[float, float]:
    """The largest axis (deg) and scale (%) 1-sigma the calibration file gives these cameras;
    zero when it gives none (the paper's file)."""
    cal = load_calibration_cached(ctx, as_written=False)
    axis = scale = 0.0
    for name in names:
        u = cal.uncertainty.get(name) if cal.uncertainty else None
        if u is not None:
            axis = max(axis, *u.axis_sigma_deg)
            scale = max(scale, *u.scale_sigma_pct)
    return axis, scale


@hookimpl
def microalign_register_steps(register) -> None:  # type: ignore[no-untyped-def]
    register(error_budget)
