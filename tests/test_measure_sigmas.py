"""``measure`` propagates each point's own uncertainty (its fit's ``center_sigma_px``)."""

from __future__ import annotations

import math

import pytest
from support import ROOT

from microalign.engine._run.standalone import run_alone

PAPER = ROOT / "recipes" / "calibration" / "paper.yaml"
# the paper's hole example: sphere centre to hole centre, px, in L and R
HOLE = {"L": ((600.0, 1200.0), (619.0, 439.0)), "R": ((700.0, 1250.0), (673.0, 454.0))}


def _measure(registry, **per_view) -> float:
    cameras = {
        name: {"from_px": list(a), "to_px": list(b), **per_view.get(name, {})}
        for name, (a, b) in HOLE.items()
    }
    outputs, _ = run_alone(registry, "measure", {"cameras": cameras}, PAPER)
    return float(outputs["uncertainty_deg"])


def test_the_uncertainty_scales_with_the_point_sigma(registry) -> None:
    base = _measure(registry)  # the step's default: 0.1 px on every point
    tenfold = _measure(registry, L={"sigma_px": 1.0}, R={"sigma_px": 1.0})
    assert tenfold == pytest.approx(10 * base, rel=1e-9)


def test_each_points_own_sigma_replaces_the_default(registry) -> None:
    # the image vector's error per coordinate is sqrt(s_from^2 + s_to^2): (0.3, 0.4) is 0.5, as
    # is sigma_px 0.5 / sqrt(2) on both points
    own = _measure(
        registry, L={"from_sigma_px": 0.3, "to_sigma_px": 0.4}, R={"from_sigma_px": 0.3, "to_sigma_px": 0.4}
    )
    same = _measure(registry, L={"sigma_px": 0.5 / math.sqrt(2)}, R={"sigma_px": 0.5 / math.sqrt(2)})
    assert own == pytest.approx(same, rel=1e-9)
    # a rim fit of 0.57 px (a poor one) is reported as such, not as the default's 0.1 px
    poor = _measure(registry, L={"to_sigma_px": 0.57}, R={"to_sigma_px": 0.57})
    assert poor > 4 * _measure(registry)


def test_only_the_given_end_changes(registry) -> None:
    half = _measure(registry, L={"from_sigma_px": 0.1, "to_sigma_px": 0.1}, R={"from_sigma_px": 0.1})
    assert half == pytest.approx(_measure(registry), rel=1e-9)
