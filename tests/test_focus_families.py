"""The focus search on focus curves of point-spread families other than the simulator's.

The simulator blurs with a Gaussian whose sigma grows linearly with defocus, and the search's
edge model is that curve's shape. Other optics give other shapes: a defocus disc; a Gaussian
core with a halo and a flat top across the depth of field; a shallow curve that rises only a
third above its tails. Here each family is a Tenengrad-like curve of its own (the gradient energy
of a blurred edge goes as 1/sigma, summed over the PSF's parts), with 1 % multiplicative noise,
the peak up to 8 um from the start, a +-30 um range and the 12-frame budget of the shipped
recipes. The search must converge and, when it says it converged, be within its tolerance.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest

from microalign.plugins.vision.focus import search_focus

TOLERANCE_UM = 0.35


def _gaussian(dz: float) -> float:
    return 1 / math.sqrt(0.4**2 + (0.12 * dz) ** 2)


def _disc(dz: float) -> float:
    return 1 / math.hypot(0.5, 0.12 * dz)


def _halo(dz: float) -> float:
    core = math.sqrt(0.4**2 + (0.12 * max(abs(dz) - 2.0, 0.0)) ** 2)  # flat across +-2 um
    halo, h = 3 * core + 2.0, 0.4
    return (1 - h) ** 2 / core + 2 * h * (1 - h) / math.sqrt((core**2 + halo**2) / 2) + h**2 / halo


def _shallow(dz: float) -> float:
    return 1 + 0.5 / (1 + (dz / 6.0) ** 2)


@dataclass(frozen=True)
class Family:
    id: str
    shape: Callable[[float], float]
    mean_error_um: float  # what the search reaches on it (measured, with some room)


FAMILIES = [
    Family("gaussian", _gaussian, 0.06),
    Family("disc", _disc, 0.07),
    Family("core-and-halo, flat top", _halo, 0.12),
    Family("shallow", _shallow, 0.18),
]


def _search_all(family: Family, max_frames: int) -> tuple[list[float], int]:
    """Errors over 40 seeded curves, and how many searches converged; a converged search must be
    within its tolerance (a small stated sigma on a wrong peak is the failure that matters)."""
    errors, converged = [], 0
    for seed in range(40):
        rng = np.random.default_rng(seed)
        z0 = float(rng.uniform(-8, 8))

        def at(z: float, z0: float = z0, rng: np.random.Generator = rng) -> float:
            return (1000 * family.shape(z - z0) + 50) * (1 + 0.01 * float(rng.normal()))

        result = search_focus(at, 0.0, 30.0, tolerance_um=TOLERANCE_UM, max_frames=max_frames)
        assert len(result.samples) <= max_frames
        error = abs(result.best_um - z0)
        errors.append(error)
        if result.converged:
            converged += 1
            assert error <= TOLERANCE_UM, f"seed {seed}: converged ({result.peak_fit}) but {error:.3f} um off"
    return errors, converged


@pytest.mark.parametrize("family", FAMILIES, ids=lambda f: f.id)
def test_the_search_converges_on_every_point_spread_family(family: Family) -> None:
    errors, converged = _search_all(family, 12)
    assert converged >= 38, f"{converged} of 40 converged"
    assert float(np.mean(errors)) <= family.mean_error_um


@pytest.mark.parametrize("family", FAMILIES[:3], ids=lambda f: f.id)
def test_eight_frames_suffice_where_the_peak_stands_well_above_its_tails(family: Family) -> None:
    """The equator's focus in the shipped recipes has 8 frames. A flat top across the depth of
    field misfits the edge model on both slopes alike, which inflated its 1-sigma past the
    tolerance in every search; the plateau model fits it and states a sigma that holds."""
    errors, converged = _search_all(family, 8)
    assert converged >= 38, f"{converged} of 40 converged"
    assert float(np.mean(errors)) <= family.mean_error_um
