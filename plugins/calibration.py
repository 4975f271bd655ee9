"""Calibration files: the cameras' rotations and pixel scales, loaded strictly and located.

The format (``microalign.calibration/1``), a YAML file::

    format: microalign.calibration/1
    made:
      when: "2014-01-01"            # ISO 8601 date or date-time, when the calibration was made
      how: "the paper's Section 4 matrices, R_R's 0.0482 corrected to 0.482"
      residuals_px: null            # optional, per camera: RMS residual of the fit, px
    cameras:
      L:
        rotation:                   # ^M R_c as rows; its columns are n, o, a in M
          - [-0.999, 0.012, -0.054]
          - [-0.051, -0.514, 0.856]
          - [-0.019, 0.858, 0.514]
        scale_um_per_px: [0.310, 0.313]   # (k_x, k_y), um per pixel along u and v
        principal_point_px: null          # optional (u0, v0), px
        uncertainty:                      # optional: 1-sigma of the calibration itself
          axis_sigma_deg: [0.004, 0.004, 0.005]   # of the columns n, o, a, deg
          scale_sigma_pct: [0.01, 0.01]           # of k_x, k_y, percent
      R: {...}

Conventions are those of docs/method.md: frame M (x, y horizontal, z up); for camera c the columns of
``^M R_c`` are the image's u axis ``n`` (to the right), its v axis ``o`` (downward) and the
optical axis ``a = n x o``, each a unit vector in M; a displacement ``(du, dv)`` px is the M
vector ``k_x du n + k_y dv o`` um (Eq. 1).

Checks (every problem is reported at once as ``FILE:LINE:COL: message``):

- unknown keys, missing keys, wrong types and non-finite numbers (the YAML is parsed by
  :func:`microalign.engine.load_file`: no tags, no duplicate keys);
- each rotation is 3x3 with columns orthonormal within :data:`ORTHONORMAL_TOLERANCE` (the
  largest entry of ``|R^T R - I|``) and a positive determinant; otherwise an error at that
  camera's rotation names the camera and the columns at fault;
- each scale is > 0 (an error at that number, naming the camera and the axis);
- ``residuals_px`` names only cameras that the file lists.

An accepted rotation that is not orthonormal to the digits written (``|R^T R - I|`` over
:data:`EXACT_TOLERANCE`) is replaced by its nearest proper rotation (SVD polar factor), and
:attr:`Calibration.warnings` says by how many degrees it was off. (The paper's corrected
matrices load with a warning of about 0.9 deg; its printed ``0.0482`` is rejected.)
:func:`save_calibration` writes the same format, with the rotations as stored, so a saved file
reloads without warnings.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from datetime import date, datetime
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from microalign.engine import (
    DataPath,
    Diagnostics,
    Located,
    hookimpl,
    load_file,
    model_keys,
    report_validation,
    validate_strict,
)
from microalign.plugins.geometry.camera import CameraModel, nearest_rotation

__all__ = [
    "EXACT_TOLERANCE",
    "FORMAT",
    "ORTHONORMAL_TOLERANCE",
    "Calibration",
    "CalibrationInfo",
    "CameraUncertainty",
    "load_calibration",
    "save_calibration",
]

FORMAT = "microalign.calibration/1"
ORTHONORMAL_TOLERANCE = 0.02
"""Largest entry of ``|R^T R - I|`` a calibration file's rotation may have (docs/method.md)."""
EXACT_TOLERANCE = 1e-9
"""Up to this ``|R^T R - I|`` a rotation counts as orthonormal to the digits written: it is
kept as written, without a warning."""

_COLUMNS = ("n", "o", "a")
_AXES = ("k_x, along u", "k_y, along v")

Finite = Annotated[float, Field(allow_inf_nan=False)]
# lists of fixed length rather than tuples: a short tuple reads as a "missing key" to a user
Row = Annotated[list[Finite], Field(min_length=3, max_length=3)]
RotationRow = Annotated[
    list[Annotated[float, Field(allow_inf_nan=False, ge=-1.5, le=1.5)]], Field(min_length=3, max_length=3)
]
"""A rotation's row: its entries lie in [-1, 1]; beyond 1.5 no tolerance makes it one."""
Pair = Annotated[list[Finite], Field(min_length=2, max_length=2)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class _Made(_Model):
    when: str = Field(description="When the calibration was made: an ISO 8601 date or date-time.")
    how: str = Field(description="How it was made: the procedure, the data, any correction.")
    residuals_px: dict[str, Annotated[Finite, Field(ge=0)]] | None = Field(
        None, description="Per camera name, the RMS residual of the calibration fit in px."
    )

    @field_validator("when")
    @classmethod
    def _iso(cls, value: str) -> str:
        try:
            datetime.fromisoformat(value)
        except ValueError:
            try:
                date.fromisoformat(value)
            except ValueError:
                raise ValueError("not an ISO 8601 date or date-time, such as 2014-01-01") from None
        return value


class _Uncertainty(_Model):
    axis_sigma_deg: Annotated[list[Finite], Field(min_length=3, max_length=3)] = Field(
        description="1-sigma angular uncertainty of the columns n, o, a, deg."
    )
    scale_sigma_pct: Annotated[list[Finite], Field(min_length=2, max_length=2)] = Field(
        description="1-sigma uncertainty of k_x, k_y, percent."
    )

    @field_validator("axis_sigma_deg", "scale_sigma_pct")
    @classmethod
    def _non_negative(cls, value: list[float]) -> list[float]:
        if any(x < 0 for x in value):
            raise ValueError(f"uncertainties are >= 0, got {value}")
        return value


class _Camera(_Model):
    rotation: Annotated[list[RotationRow], Field(min_length=3, max_length=3)] = Field(
        description="^M R_c as three rows; its columns are n (image u), o (image v), a (optical axis)."
    )
    scale_um_per_px: Pair = Field(description="(k_x, k_y): um per pixel along u and v.")
    principal_point_px: Pair | None = Field(
        None, description="(u0, v0): where the optical axis meets the image, px; optional."
    )
    uncertainty: _Uncertainty | None = Field(None, description="1-sigma of this calibration; optional.")


class _File(_Model):
    format: Literal["microalign.calibration/1"] = Field(description="The format and its version.")
    made: _Made = Field(description="Where the calibration came from.")
    cameras: dict[str, _Camera] = Field(min_length=1, description="Per camera name, its calibration.")


@dataclass(frozen=True)
class CalibrationInfo:
    """Provenance: ``when`` (ISO 8601), ``how`` (free text), ``residuals_px`` per camera or None."""

    when: str
    how: str
    residuals_px: dict[str, float] | None = None


@dataclass(frozen=True)
class CameraUncertainty:
    """1-sigma of one camera's calibration: its axes n, o, a (deg) and scales k_x, k_y (%)."""

    axis_sigma_deg: tuple[float, float, float]
    scale_sigma_pct: tuple[float, float]


@dataclass(frozen=True)
class Calibration:
    """A loaded calibration: cameras by name (rotations replaced by their nearest rotation),
    the warnings loading gave (``FILE:LINE:COL: message`` each), the file and its provenance."""

    cameras: dict[str, CameraModel]
    made: CalibrationInfo
    warnings: tuple[str, ...] = ()
    path: Path | None = None
    uncertainty: dict[str, CameraUncertainty] | None = None
    """Per camera, when the file gives it (a calibration microalign made itself does)."""

    def pair(self, left: str = "L", right: str = "R") -> tuple[CameraModel, CameraModel]:
        """The two cameras a pose measurement uses, in this order; a KeyError naming the
        cameras the file has when one is missing."""
        missing = [n for n in (left, right) if n not in self.cameras]
        if missing:
            raise KeyError(
                f"calibration {self.path}: no camera {missing[0]!r}; it has {sorted(self.cameras)}"
            )
        return self.cameras[left], self.cameras[right]


def _fields_at(data: Any, path: DataPath) -> list[str] | None:
    if path == ():
        return model_keys(_File)
    if path == ("made",):
        return model_keys(_Made)
    if len(path) == 2 and path[0] == "cameras":
        return model_keys(_Camera)
    return None


def _rotation_problems(name: str, rot: np.ndarray[Any, np.dtype[np.float64]]) -> list[str]:
    """What makes ``rot`` (3x3) unacceptable as a calibration rotation, one phrase each."""
    gram = rot.T @ rot - np.eye(3)
    bad = []
    tol = ORTHONORMAL_TOLERANCE
    for i, col in enumerate(_COLUMNS):
        if abs(gram[i, i]) > tol:
            norm = math.sqrt(max(gram[i, i] + 1.0, 0.0))
            bad.append(
                f"column {col} has norm {norm:.4f} (|{col}|^2 - 1 = {gram[i, i]:+.4f}, not 0 within {tol})"
            )
    for i, j in ((0, 1), (0, 2), (1, 2)):
        if abs(gram[i, j]) > tol:
            pair = f"columns {_COLUMNS[i]} and {_COLUMNS[j]}"
            bad.append(f"{pair} have dot product {gram[i, j]:+.4f} (not 0 within {tol})")
    out = []
    if bad:
        out.append(
            f"camera {name!r}: rotation is not orthonormal within {ORTHONORMAL_TOLERANCE}: "
            + "; ".join(bad)
            + " (a mistyped entry? the columns are n, o, a)"
        )
    det = float(np.linalg.det(rot))
    if det <= 0:
        out.append(
            f"camera {name!r}: rotation has determinant {det:.4f} <= 0; columns n, o, a must be "
            "right-handed (a = n x o): is a column's sign flipped?"
        )
    return out


def _deviation_deg(rot: np.ndarray[Any, np.dtype[np.float64]]) -> float:
    """The largest departure from perpendicular, in degrees, of two columns of ``rot``."""
    unit = rot / np.linalg.norm(rot, axis=0)
    dots = [abs(float(unit[:, i] @ unit[:, j])) for i, j in ((0, 1), (0, 2), (1, 2))]
    return math.degrees(math.asin(min(1.0, max(dots))))


SCALE_RANGE = (1e-3, 1e3)
"""Plausible um per pixel: from 1 nm (beyond any optical microscope) to 1 mm per pixel."""
MAX_PRINCIPAL_PX = 1e6
"""The principal point lies within a million pixels of the image's corner."""


def _camera(
    name: str, spec: _Camera, src: Located, diag: Diagnostics, warnings: list[str], as_written: bool
) -> CameraModel | None:
    where = ("cameras", name, "rotation")
    rot = np.array(spec.rotation, dtype=np.float64)
    ok = True
    for message in _rotation_problems(name, rot):
        err = src.error(where, message)
        diag.extend(err)
        ok = False
    faults: list[tuple[DataPath, str]] = []  # (where, what) of each implausible number
    for i, k in enumerate(spec.scale_um_per_px):
        at: DataPath = ("cameras", name, "scale_um_per_px", i)
        if not k > 0:
            faults.append(
                (at, f"camera {name!r}: scale_um_per_px[{i}] ({_AXES[i]}) must be > 0 um/px, got {k:g}")
            )
        elif not SCALE_RANGE[0] <= k <= SCALE_RANGE[1]:
            faults.append(
                (
                    at,
                    f"camera {name!r}: scale_um_per_px[{i}] ({_AXES[i]}) = {k:g} um/px is not a microscope's "
                    f"(expected {SCALE_RANGE[0]:g} .. {SCALE_RANGE[1]:g}: a unit or a typo?)",
                )
            )
    for i, c in enumerate(spec.principal_point_px or ()):
        if not abs(c) <= MAX_PRINCIPAL_PX:
            faults.append(
                (
                    ("cameras", name, "principal_point_px", i),
                    f"camera {name!r}: principal_point_px[{i}] = {c:g} px lies beyond any sensor "
                    f"(at most {MAX_PRINCIPAL_PX:g} px from the corner)",
                )
            )
    for at, message in faults:
        diag.extend(src.error(at, message))
        ok = False
    if not ok:
        return None
    defect = float(np.max(np.abs(rot.T @ rot - np.eye(3))))
    nearest = rot  # a rotation to the digits written is kept as written: save and load are exact
    if defect > EXACT_TOLERANCE and as_written:
        file, span = src.locate(where)
        warnings.append(
            f"{file}:{span.line}:{span.col}: camera {name!r}: rotation used as written, "
            f"{_deviation_deg(rot):.2f} deg from orthonormal (to reproduce figures computed that way)"
        )
    elif defect > EXACT_TOLERANCE:
        nearest, turned = nearest_rotation(rot)
        file, span = src.locate(where)
        warnings.append(
            f"{file}:{span.line}:{span.col}: camera {name!r}: rotation is not exactly orthonormal: "
            f"its columns are up to {_deviation_deg(rot):.2f} deg from perpendicular (largest "
            f"|R^T R - I| entry {defect:.4f}); replaced by its nearest rotation (SVD polar factor), "
            f"which turns a column by up to {turned:.2f} deg"
        )
    pp = spec.principal_point_px
    return CameraModel(
        name=name,
        rotation=nearest,
        scale_um_per_px=(spec.scale_um_per_px[0], spec.scale_um_per_px[1]),
        principal_point_px=None if pp is None else (pp[0], pp[1]),
        orthonormal_tol=ORTHONORMAL_TOLERANCE if as_written else 1e-6,
    )


def _a_calibration_file(src: Located) -> None:
    """Refuse a file that is no calibration file at all (a recipe, a text file, a key given by
    mistake) in one problem that quotes none of it: the checks of its fields would echo its
    lines back (``got 'root:x:0:0:...'``, ``unknown key 'user:secret'``)."""
    data = src.data
    if isinstance(data, dict) and ("format" in data or "cameras" in data):
        return
    what = (
        "it is empty"
        if data is None
        else "it holds no `format:` or `cameras:`"
        if isinstance(data, dict)
        else "it is not a mapping of keys"
    )
    raise src.error(
        (), f"not a calibration file ({what}); one holds `format: {FORMAT}`, `made:` and `cameras:`"
    )


def load_calibration(path: str | Path, *, as_written: bool = False) -> Calibration:
    """Load and check a calibration file (format in the module docstring).

    ``as_written`` keeps accepted rotations exactly as written instead of replacing them by
    their nearest rotation: only to reproduce figures computed with such matrices (the paper's
    error examples in docs/method.md use its matrices as printed).

    Raises :class:`~microalign.engine.RecipeError` with every problem found, each
    as ``FILE:LINE:COL: message``."""
    src = load_file(path)
    _a_calibration_file(src)
    diag = Diagnostics()
    try:
        model = validate_strict(_File, src.data)
    except ValidationError as exc:
        report_validation(exc, src.data, (), src, diag, fields_at=lambda p: _fields_at(src.data, p))
        diag.raise_if_any()
        raise  # pragma: no cover - report_validation reports every pydantic error
    warnings: list[str] = []
    cameras: dict[str, CameraModel] = {}
    for name, spec in model.cameras.items():
        cam = _camera(name, spec, src, diag, warnings, as_written)
        if cam is not None:
            cameras[name] = cam
    for name in model.made.residuals_px or {}:
        if name not in model.cameras:
            diag.extend(
                src.error(
                    ("made", "residuals_px", name),
                    f"residuals_px names camera {name!r}, which is not under cameras "
                    f"({', '.join(sorted(model.cameras))})",
                    key=True,
                )
            )
    diag.raise_if_any()
    made = CalibrationInfo(
        when=model.made.when,
        how=model.made.how,
        residuals_px=dict(model.made.residuals_px) if model.made.residuals_px is not None else None,
    )
    uncertainty = {
        name: CameraUncertainty(
            (
                spec.uncertainty.axis_sigma_deg[0],
                spec.uncertainty.axis_sigma_deg[1],
                spec.uncertainty.axis_sigma_deg[2],
            ),
            (spec.uncertainty.scale_sigma_pct[0], spec.uncertainty.scale_sigma_pct[1]),
        )
        for name, spec in model.cameras.items()
        if spec.uncertainty is not None
    }
    return Calibration(
        cameras=cameras, made=made, warnings=tuple(warnings), path=Path(path), uncertainty=uncertainty or None
    )


@hookimpl
def microalign_check_calibration(path: Path) -> None:
    """``validate`` and ``run`` check a recipe's calibration file with :func:`load_calibration`."""
    load_calibration(path)


def _num(x: float) -> str:
    return repr(float(x))


def _pair(p: tuple[float, float] | None) -> str:
    return "null" if p is None else f"[{_num(p[0])}, {_num(p[1])}]"


def save_calibration(cal: Calibration, path: str | Path) -> None:
    """Write ``cal`` as a ``microalign.calibration/1`` file at ``path`` (floats in full
    precision, so :func:`load_calibration` gives back the same numbers and no warnings)."""
    lines = [
        f"format: {FORMAT}",
        "made:",
        f"  when: {json.dumps(cal.made.when)}",
        f"  how: {json.dumps(cal.made.how)}",
    ]
    if cal.made.residuals_px is None:
        lines.append("  residuals_px: null")
    elif not cal.made.residuals_px:
        lines.append("  residuals_px: {}")
    else:
        lines.append("  residuals_px:")
        lines += [f"    {json.dumps(k)}: {_num(v)}" for k, v in cal.made.residuals_px.items()]
    lines.append("cameras:")
    for name, cam in cal.cameras.items():
        lines.append(f"  {json.dumps(name)}:")
        lines.append("    rotation:  # ^M R_c as rows; columns n, o, a")
        lines += [f"      - [{', '.join(_num(x) for x in row)}]" for row in cam.rotation]
        lines.append(f"    scale_um_per_px: {_pair(cam.scale_um_per_px)}")
        lines.append(f"    principal_point_px: {_pair(cam.principal_point_px)}")
        u = (cal.uncertainty or {}).get(name)
        if u is not None:
            lines.append("    uncertainty:  # 1-sigma")
            lines.append(f"      axis_sigma_deg: [{', '.join(_num(x) for x in u.axis_sigma_deg)}]  # n, o, a")
            lines.append(
                f"      scale_sigma_pct: [{', '.join(_num(x) for x in u.scale_sigma_pct)}]  # k_x, k_y"
            )
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")
