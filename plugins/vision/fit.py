"""Circle, ellipse and line fits to 2-D points, with honest uncertainties and optional RANSAC.

Points are an ``(N, 2)`` array of ``(x, y)`` in any one unit (px, or um after scaling edge points
by ``(k_x, k_y)``: round objects are round in um, docs/method.md). Every fit first moves the points to
their centroid and divides by their RMS distance from it, so that far-shifted or tiny-scale data
are solved at unit scale, then checks the rank of what it solves. Results come back in the
points' units.

Uncertainties are the usual linearised ones: with the geometric residuals ``d`` and their
Jacobian ``J`` with respect to the parameters at the solution, ``cov = s^2 (J^T J)^-1`` with
``s^2 = sum(d^2) / (n - p)``. They assume independent, equal noise on the points and are
``inf`` when ``n == p`` (nothing is left to estimate the noise from).

The fits live in one module per shape (``circle``, ``ellipse``, ``line``) over shared tools
(``lsq``); this module is their public face.
"""

from __future__ import annotations

from microalign.plugins.vision.circle import CircleFit, CircleMethod, fit_circle
from microalign.plugins.vision.ellipse import EllipseFit, EllipseMethod, fit_ellipse
from microalign.plugins.vision.line import LineFit, fit_line

__all__ = [
    "CircleFit",
    "CircleMethod",
    "EllipseFit",
    "EllipseMethod",
    "LineFit",
    "fit_circle",
    "fit_ellipse",
    "fit_line",
]
