"""``compute_alignment``, ``rotate`` and ``verify``: from two poses to a platform move and back.

``compute_alignment`` takes the measured hole and tube vectors and the platform (its stacking
order, current angles and limits) and gives the rotation axis and angle (Eqs. 10-11), the
platform angles by the paper's small-angle rule (Eq. 12) and by the exact two-axis solution,
the residual each predicts, and whether each is reachable. ``rotate`` moves the platform to
absolute angles, refusing a move outside its limits before anything moves. ``verify`` compares a
re-measured hole with the tube; inside a ``repeat`` with ``until: ${verify_step.within}`` it
closes the loop.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from microalign.engine import DeviceRef, LimitError, MeasurementError, StepContext, hookimpl, step
from microalign.engine.protocols import Platform
from microalign.plugins.steps.common import Model, Vec3

Angles = tuple[float, float]


class AlignParams(Model):
    hole: Vec3 = Field(description="Hole vector measured at the platform's current angles (M).")
    tube: Vec3 = Field(description="Tube vector (M).")
    platform: Annotated[str, DeviceRef(Platform)] = Field(
        description="The rotary platform carrying the sphere."
    )
    method: Literal["exact", "small_angle"] = Field(
        "exact",
        description="Which solution theta_x_deg/theta_y_deg give: the exact two-axis one or the paper's rule.",
    )
    max_angle_deg: float = Field(
        20.0, gt=0, le=180, description="Refuse to plan a turn larger than this (a measurement gone wrong)."
    )


class AlignOutputs(Model):
    angle_deg: float = Field(description="Angle between hole and tube, deg (Eq. 11).")
    axis: Vec3 = Field(description="Rotation axis f = hole x tube, normalised (Eq. 10).")
    theta_x_deg: float = Field(description="Platform angle about x to move to (absolute), deg.")
    theta_y_deg: float = Field(description="Platform angle about y to move to (absolute), deg.")
    method: str = Field(description="Which solution theta_x/theta_y are.")
    small_angle_deg: Angles = Field(description="(theta_x, theta_y) by the paper's small-angle rule, deg.")
    exact_deg: Angles | None = Field(
        description="(theta_x, theta_y) solving the two-axis problem exactly, deg."
    )
    residual_small_deg: float = Field(description="Angle the small-angle move would leave, deg.")
    residual_exact_deg: float | None = Field(description="Angle the exact move would leave, deg.")
    stacking: str = Field(description="The platform's stacking order (Rx.Ry or Ry.Rx).")
    reachable: bool = Field(description="Whether the chosen angles lie within the platform's limits.")


@step("compute_alignment", params=AlignParams, outputs=AlignOutputs)
def compute_alignment(ctx: StepContext, params: AlignParams) -> AlignOutputs:
    """Rotation axis and angle, and the platform angles that bring the hole onto the tube."""
    from microalign.plugins.geometry.alignment import plan_alignment

    platform = ctx.device(params.platform, Platform)
    current = platform.angles_deg()
    limits = platform.limits_deg()
    plan = plan_alignment(
        params.hole, params.tube, stacking=platform.stacking(), current_deg=current, limits_deg=limits
    )
    if plan.angle_deg > params.max_angle_deg:
        raise MeasurementError(
            f"hole and tube are {plan.angle_deg:.2f} deg apart, more than max_angle_deg "
            f"{params.max_angle_deg:g}: check the measurements before turning the sample that far"
        )
    if params.method == "exact" and plan.exact_deg is None:
        raise MeasurementError(f"no exact two-axis solution: {plan.note}")
    chosen = (
        plan.exact_deg if params.method == "exact" and plan.exact_deg is not None else plan.small_angle_deg
    )
    reachable = plan.reachable_exact if params.method == "exact" else plan.reachable_small
    ctx.log.scalar("alignment.angle", plan.angle_deg, "deg")
    ctx.log.vector("rotation_axis", tuple(100.0 * plan.axis))
    ctx.log.text(
        f"{ctx.step.id}: turn {plan.angle_deg:.4f} deg about {_fmt(plan.axis)}; platform to "
        f"({chosen[0]:.4f}, {chosen[1]:.4f}) deg ({params.method}); residuals: small-angle "
        f"{plan.residual_small_deg:.4f} deg, exact {_opt(plan.residual_exact_deg)} deg"
    )
    return AlignOutputs(
        angle_deg=plan.angle_deg,
        axis=_vec(plan.axis),
        theta_x_deg=chosen[0],
        theta_y_deg=chosen[1],
        method=params.method,
        small_angle_deg=plan.small_angle_deg,
        exact_deg=plan.exact_deg,
        residual_small_deg=plan.residual_small_deg,
        residual_exact_deg=plan.residual_exact_deg,
        stacking=plan.stacking,
        reachable=reachable,
    )


class RotateParams(Model):
    platform: Annotated[str, DeviceRef(Platform)] = Field(description="The rotary platform.")
    angles_deg: Angles = Field(description="Absolute (theta_x, theta_y) to move to, deg.")


class RotateOutputs(Model):
    angles_deg: Angles = Field(description="(theta_x, theta_y) read back after the move, deg.")
    moved_deg: Angles = Field(description="How far each axis moved, deg.")


@step("rotate", params=RotateParams, outputs=RotateOutputs)
def rotate(ctx: StepContext, params: RotateParams) -> RotateOutputs:
    """Turn the platform to absolute angles; a move outside its limits is refused before moving."""
    platform = ctx.device(params.platform, Platform)
    target = params.angles_deg
    for axis, value, (lo, hi) in zip("xy", target, platform.limits_deg(), strict=True):
        if not lo <= value <= hi:
            raise LimitError(
                params.platform,
                f"rotate_to({target[0]:.4f}, {target[1]:.4f})",
                None,
                f"theta_{axis} = {value:.4f} deg is outside the limits [{lo:g}, {hi:g}] deg; nothing was moved",
            )
    before = platform.angles_deg()
    platform.rotate_to(target)
    after = platform.angles_deg()
    for axis, value in zip("xy", after, strict=True):
        ctx.log.scalar(f"platform.theta_{axis}", value, "deg")
    return RotateOutputs(angles_deg=after, moved_deg=(after[0] - before[0], after[1] - before[1]))


class VerifyParams(Model):
    hole: Vec3 = Field(description="The re-measured hole vector (M).")
    tube: Vec3 = Field(description="The tube vector (M).")
    tolerance_deg: float = Field(
        0.05, gt=0, description="Aligned when the angle between them is at most this."
    )


class VerifyOutputs(Model):
    angle_deg: float = Field(description="Angle between the hole and the tube, deg.")
    within: bool = Field(description="Whether the angle is within the tolerance.")
    tolerance_deg: float = Field(description="The tolerance, deg.")


@step("verify", params=VerifyParams, outputs=VerifyOutputs)
def verify(ctx: StepContext, params: VerifyParams) -> VerifyOutputs:
    """Compare the re-measured hole with the tube against a tolerance."""
    from microalign.plugins.geometry.camera import angle_between_deg

    angle = angle_between_deg(params.hole, params.tube)
    within = angle <= params.tolerance_deg
    ctx.log.scalar("verify.angle", angle, "deg")
    ctx.log.text(
        f"{ctx.step.id}: hole and tube {angle:.4f} deg apart, "
        + ("within" if within else "outside")
        + f" the tolerance {params.tolerance_deg:g} deg",
        "info",
    )
    return VerifyOutputs(angle_deg=angle, within=within, tolerance_deg=params.tolerance_deg)


def _vec(v: object) -> Vec3:
    x, y, z = (float(c) for c in v)  # type: ignore[attr-defined]
    return (x, y, z)


def _fmt(v: object) -> str:
    return "[" + ", ".join(f"{float(c):.4f}" for c in v) + "]"  # type: ignore[attr-defined]


def _opt(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.4f}"


@hookimpl
def microalign_register_steps(register) -> None:  # type: ignore[no-untyped-def]
    register(compute_alignment)
    register(rotate)
    register(verify)
