"""Planning the platform move (docs/method.md, Eqs. 10-12): the paper's alignment example, the exact
two-axis solution for both stackings, second iterations, limits and random cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from microalign.engine._core.errors import MeasurementError
from microalign.plugins.geometry.alignment import plan_alignment
from microalign.plugins.geometry.camera import Stacking, angle_between_deg, platform_rotation

HOLE = np.array([-0.0599, 0.1073, 0.9924])
TUBE = np.array([0.0303, 0.0115, 0.9995])
STACKINGS: tuple[Stacking, Stacking] = ("Rx.Ry", "Ry.Rx")


def unit(v: np.ndarray | list[float]) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    return a / np.linalg.norm(a)


def rx(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rotation(angles: tuple[float, float], stacking: Stacking) -> np.ndarray:
    """The platform's rotation, written here from docs/method.md independently of the code."""
    return rx(angles[0]) @ ry(angles[1]) if stacking == "Rx.Ry" else ry(angles[1]) @ rx(angles[0])


@pytest.mark.parametrize("stacking", STACKINGS)
def test_the_papers_alignment_example(stacking: Stacking) -> None:
    plan = plan_alignment(HOLE, TUBE, stacking=stacking)
    assert plan.angle_deg == pytest.approx(7.555, abs=0.0005)  # printed 7.55
    assert np.round(plan.axis, 4).tolist() == [0.7288, 0.6840, -0.0300]
    assert plan.small_angle_deg == pytest.approx((5.507, 5.168), abs=0.01)
    assert plan.small_angle_deg == pytest.approx((5.50, 5.16), abs=0.01)  # the paper's, theta rounded first
    assert plan.stacking == stacking
    assert plan.exact_deg is not None and plan.residual_exact_deg is not None
    assert plan.residual_exact_deg < 1e-9
    assert plan.reachable_small and plan.reachable_exact and plan.note == ""


@pytest.mark.parametrize(("stacking", "residual"), [("Rx.Ry", 0.032), ("Ry.Rx", 0.005)])
def test_the_small_angle_rule_leaves_methods_residual(stacking: Stacking, residual: float) -> None:
    plan = plan_alignment(HOLE, TUBE, stacking=stacking)
    assert plan.residual_small_deg == pytest.approx(residual, abs=0.001)
    by_hand = angle_between_deg(rotation(plan.small_angle_deg, stacking) @ unit(HOLE), unit(TUBE))
    assert plan.residual_small_deg == pytest.approx(by_hand, abs=1e-12)


@pytest.mark.parametrize("stacking", STACKINGS)
def test_the_exact_angles_really_map_the_hole_onto_the_tube(stacking: Stacking) -> None:
    plan = plan_alignment(HOLE, TUBE, stacking=stacking)
    assert plan.exact_deg is not None
    assert np.abs(rotation(plan.exact_deg, stacking) @ unit(HOLE) - unit(TUBE)).max() < 1e-12
    assert np.allclose(platform_rotation(plan.exact_deg, stacking), rotation(plan.exact_deg, stacking))
    # the exact move is close to the small-angle one (the nearer of the two roots)
    assert np.allclose(plan.exact_deg, plan.small_angle_deg, atol=0.05)


@pytest.mark.parametrize("stacking", STACKINGS)
def test_a_second_iteration_from_non_zero_angles(stacking: Stacking) -> None:
    h0 = unit(HOLE)
    first = plan_alignment(h0, TUBE, stacking=stacking)
    current = first.small_angle_deg
    measured = rotation(current, stacking) @ h0  # the hole as seen after the first move
    second = plan_alignment(measured, TUBE, stacking=stacking, current_deg=current)
    assert second.angle_deg == pytest.approx(first.residual_small_deg, abs=1e-12)
    assert second.exact_deg == pytest.approx(first.exact_deg, abs=1e-9)  # the same absolute angles
    assert second.residual_small_deg < first.residual_small_deg / 10
    shift = np.subtract(second.small_angle_deg, current)
    assert np.allclose(shift, second.axis[:2] * second.angle_deg)  # the rule is relative


def test_limits_make_moves_unreachable() -> None:
    plan = plan_alignment(HOLE, TUBE, stacking="Rx.Ry", limits_deg=((-5.0, 5.0), (-30.0, 30.0)))
    assert not plan.reachable_small and not plan.reachable_exact
    assert plan.exact_deg is not None  # still solved, only not reachable
    wide = plan_alignment(HOLE, TUBE, stacking="Rx.Ry", limits_deg=((-30.0, 30.0), (-30.0, 30.0)))
    assert wide.reachable_small and wide.reachable_exact


def test_the_root_within_the_limits_or_nearest_the_current_angles_is_chosen() -> None:
    # Rx.Ry with the hole at zero along z and the tube along z has the roots (0, 0) and (180, 180)
    z = np.array([0.0, 0.0, 1.0])
    current = (170.0, 175.0)
    measured = rotation(current, "Rx.Ry") @ z
    plan = plan_alignment(measured, z, stacking="Rx.Ry", current_deg=current)
    assert plan.exact_deg == pytest.approx((180.0, 180.0), abs=1e-9)
    assert plan.residual_exact_deg is not None and plan.residual_exact_deg < 1e-9
    limits = ((-30.0, 30.0), (-30.0, 30.0))
    near_zero = plan_alignment(measured, z, stacking="Rx.Ry", current_deg=current, limits_deg=limits)
    assert near_zero.exact_deg == pytest.approx((0.0, 0.0), abs=1e-9)
    assert near_zero.reachable_exact and not near_zero.reachable_small


@pytest.mark.parametrize(
    ("stacking", "hole", "tube", "kept"),
    [
        ("Rx.Ry", [0.0, 1.0, 0.0], [1.0, 0.0, 0.0], "x"),
        ("Rx.Ry", [0.1, 0.99, 0.1], [0.9, 0.0, 0.43], "x"),
        ("Ry.Rx", [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], "y"),
    ],
)
def test_no_exact_solution_says_why(
    stacking: Stacking, hole: list[float], tube: list[float], kept: str
) -> None:
    plan = plan_alignment(hole, tube, stacking=stacking)
    assert plan.exact_deg is None and plan.residual_exact_deg is None and not plan.reachable_exact
    assert (
        f"no exact solution with stacking {stacking}: the outer rotation keeps the {kept} component"
        in plan.note
    )


def test_parallel_vectors_need_no_move() -> None:
    plan = plan_alignment(TUBE, TUBE, stacking="Ry.Rx", current_deg=(1.0, -2.0))
    assert plan.angle_deg == 0.0
    assert plan.small_angle_deg == (1.0, -2.0)
    assert plan.residual_small_deg < 1e-12
    assert np.linalg.norm(plan.axis) == pytest.approx(1.0) and abs(plan.axis @ unit(TUBE)) < 1e-12
    assert "arbitrary" in plan.note


def test_a_zero_vector_is_refused() -> None:
    with pytest.raises(MeasurementError, match=r"hole: \[0\.0, 0\.0, 0\.0\] is not a direction"):
        plan_alignment([0.0, 0.0, 0.0], TUBE, stacking="Rx.Ry")
    with pytest.raises(ValueError, match="unknown platform stacking"):
        plan_alignment(HOLE, TUBE, stacking="Rz")


def near_z(max_deg: float) -> st.SearchStrategy[np.ndarray]:
    """Unit vectors within ``max_deg`` of +z."""
    return st.tuples(st.floats(0, max_deg), st.floats(-180, 180)).map(
        lambda p: np.array(
            [
                math.sin(math.radians(p[0])) * math.cos(math.radians(p[1])),
                math.sin(math.radians(p[0])) * math.sin(math.radians(p[1])),
                math.cos(math.radians(p[0])),
            ]
        )
    )


@settings(max_examples=300, deadline=None)
@given(near_z(20), near_z(20), st.sampled_from(STACKINGS), st.tuples(st.floats(-10, 10), st.floats(-10, 10)))
def test_random_holes_and_tubes_near_z_have_an_exact_solution(
    h0: np.ndarray, tube: np.ndarray, stacking: Stacking, current: tuple[float, float]
) -> None:
    measured = rotation(current, stacking) @ h0
    plan = plan_alignment(measured, tube, stacking=stacking, current_deg=current)
    assert plan.exact_deg is not None and plan.residual_exact_deg is not None
    assert plan.residual_exact_deg < 1e-9
    assert angle_between_deg(rotation(plan.exact_deg, stacking) @ h0, tube) < 1e-9
    assert all(abs(a) < 60 for a in plan.exact_deg)  # the root near the current angles, not the far one
