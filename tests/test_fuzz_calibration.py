"""Fuzzing the calibration loader: mutated calibration files never give a traceback.

The calibration corpus (tests/fixtures/calibration/) and recipes/calibration/paper.yaml are
mutated at the text level and at the data level as in test_fuzz_recipes.py, plus numeric
mutations of the cameras: NaN, infinities, zero, negative, subnormal and huge numbers, strings
and booleans for numbers, rotations scaled, perturbed, transposed, reflected, random or of the
wrong shape, scales and principal points of the wrong length, bad dates and formats.

:func:`load_calibration` must return a valid :class:`Calibration` (every rotation 3x3, finite,
orthonormal, right-handed; every scale finite and > 0; saved and loaded again, the same) or
raise :class:`RecipeError` whose every problem is located inside the file with a message.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from support import ROOT
from test_fuzz_recipes import (
    EXAMPLES,
    Found,
    Mutant,
    Tally,
    by_size,
    data_mutants,
    outcome,
    tally_fixture,
    text_mutants,
)

from microalign.plugins.calibration import (
    ORTHONORMAL_TOLERANCE,
    Calibration,
    load_calibration,
    save_calibration,
)

TALLY = Tally("tests/test_fuzz_calibration.py")
_write_counts = tally_fixture(TALLY)

SOURCES = by_size(
    [
        *(ROOT / "tests" / "fixtures" / "calibration").glob("*.yaml"),
        ROOT / "recipes" / "calibration" / "paper.yaml",
    ]
)

BAD_NUMBERS: list[Any] = [
    math.nan,
    math.inf,
    -math.inf,
    0,
    0.0,
    -0.0,
    -1.0,
    -0.31,
    1e308,
    -1e308,
    5e-324,
    1e-300,
    10**400,
    -(10**30),
    2**63,
    "0.31",
    "1e-3",
    "",
    "nan",
    True,
    False,
    None,
    [],
    [0.31],
    {},
]
SHAPES: list[Any] = [
    [],
    [[]],
    [[], [], []],
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
    [[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]],
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]],
    [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]],
    [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
    [[[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]], [[0.0, 0.0, 1.0]]],
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], None],
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], "0 0 1"],
    {"n": [1.0, 0.0, 0.0]},
    "identity",
    1.0,
    None,
]
DATES = [
    "2014-13-01",
    "2014-02-30",
    "",
    " ",
    "2014-01-01T25:00",
    "2014-01-01T00:00:00+99:00",
    "1st of May",
    "0000-00-00",
    "9999-12-31T23:59:59.999999+23:59",
    "2014-W01-1",
    "20140101",
]

_rows = st.floats(-2, 2, allow_nan=False)
_bad_numbers = st.sampled_from(BAD_NUMBERS).map(copy.deepcopy)  # fresh: later mutations change them in place


def _rotation(draw: st.DrawFn) -> list[list[float]]:
    """A proper rotation (from a random unit quaternion), as rows."""
    q = np.array([draw(st.floats(-1, 1)) for _ in range(4)])
    if np.linalg.norm(q) < 1e-3:
        q = np.array([1.0, 0.0, 0.0, 0.0])
    w, x, y, z = q / np.linalg.norm(q)
    m = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return [[float(v) for v in row] for row in m]


def _matrix(value: Any) -> list[list[Any]] | None:
    if (
        isinstance(value, list)
        and len(value) == 3
        and all(isinstance(r, list) and len(r) == 3 for r in value)
    ):
        return value
    return None


def numeric_ops(draw: st.DrawFn, data: Any, ops: list[str]) -> Any:
    """Change one number, matrix or field of a camera (or of ``made``) in a calibration file."""
    cameras = data.get("cameras") if isinstance(data, dict) else None
    names = [k for k, v in cameras.items() if isinstance(v, dict)] if isinstance(cameras, dict) else []
    kind = draw(
        st.sampled_from(
            [
                "entry",
                "entry",
                "scale-matrix",
                "perturb",
                "transpose",
                "reflect",
                "swap-rows",
                "random",
                "rotation",
                "shape",
                "scale",
                "scale",
                "principal",
                "uncertainty",
                "residuals",
                "when",
                "format",
                "camera-name",
            ]
        )
    )
    if kind == "when" and isinstance(data.get("made"), dict):
        data["made"]["when"] = value = draw(st.sampled_from(DATES) | st.integers() | st.none())
        ops.append(f"made.when := {value!r}")
        return data
    if kind == "format":
        data["format"] = value = draw(
            st.sampled_from(["microalign.calibration/2", "microalign.calibration/1 ", "", 1, None])
        )
        ops.append(f"format := {value!r}")
        return data
    if kind == "residuals" and isinstance(data.get("made"), dict):
        value = draw(
            st.dictionaries(
                st.sampled_from([*names, "Q", ""]),
                st.sampled_from([0.05, -0.1, math.nan, math.inf, "0.1", None]),
                max_size=3,
            )
            | _bad_numbers
        )
        data["made"]["residuals_px"] = value
        ops.append(f"made.residuals_px := {value!r}")
        return data
    if not names:
        return data
    name = draw(st.sampled_from(names))
    cam = cameras[name]
    rot = _matrix(cam.get("rotation"))
    where = f"cameras.{name}"
    if kind == "camera-name":
        new = draw(st.sampled_from(["", " ", "é", "a" * 300, "L\u2028R", "0", "true"]) | st.text(max_size=6))
        if new not in cameras:
            cameras[new] = cameras.pop(name)
            ops.append(f"rename camera {name!r} to {new!r}")
    elif kind == "entry" and rot is not None:
        i, j = draw(st.integers(0, 2)), draw(st.integers(0, 2))
        rot[i][j] = value = draw(_bad_numbers | st.floats())
        ops.append(f"{where}.rotation[{i}][{j}] := {value!r}")
    elif kind == "scale-matrix" and rot is not None:
        f = draw(st.sampled_from([0.0, -1.0, 0.98, 0.99, 1.0099, 1.01, 1.02, 2.0, 1e-308, 1e308]))
        cam["rotation"] = [[_times(v, f) for v in row] for row in rot]
        ops.append(f"{where}.rotation *= {f!r}")
    elif kind == "perturb" and rot is not None:
        i, j = draw(st.integers(0, 2)), draw(st.integers(0, 2))
        delta = draw(
            st.sampled_from([0.0099, 0.01, 0.0101, 0.02, -0.02, 1e-9, 1e-10]) | st.floats(-0.05, 0.05)
        )
        old = rot[i][j]
        rot[i][j] = value = old + delta if _is_number(old) else delta
        ops.append(f"{where}.rotation[{i}][{j}] := {value!r}")
    elif kind == "transpose" and rot is not None:
        cam["rotation"] = [list(col) for col in zip(*rot, strict=True)]
        ops.append(f"transpose {where}.rotation")
    elif kind == "reflect" and rot is not None:
        j = draw(st.integers(0, 2))
        for row in rot:
            row[j] = -row[j] if _is_number(row[j]) else row[j]
        ops.append(f"negate column {j} of {where}.rotation")
    elif kind == "swap-rows" and rot is not None:
        i, j = draw(st.integers(0, 2)), draw(st.integers(0, 2))
        rot[i], rot[j] = rot[j], rot[i]
        ops.append(f"swap rows {i} and {j} of {where}.rotation")
    elif kind == "random":
        cam["rotation"] = value = [[draw(_rows) for _ in range(3)] for _ in range(3)]
        ops.append(f"{where}.rotation := {value!r}")
    elif kind == "rotation":
        cam["rotation"] = value = _rotation(draw)
        ops.append(f"{where}.rotation := {value!r}")
    elif kind == "shape":
        cam["rotation"] = value = draw(st.sampled_from(SHAPES).map(copy.deepcopy))
        ops.append(f"{where}.rotation := {value!r}")
    elif kind in ("scale", "principal"):
        key = "scale_um_per_px" if kind == "scale" else "principal_point_px"
        value = draw(
            st.lists(_bad_numbers | st.floats(), min_size=2, max_size=2)
            | st.lists(st.floats(0.01, 1), max_size=4)
            | _bad_numbers
        )
        cam[key] = value
        ops.append(f"{where}.{key} := {value!r}")
    elif kind == "uncertainty":
        value = draw(
            st.fixed_dictionaries(
                {
                    "axis_sigma_deg": st.lists(
                        st.sampled_from([0.004, -0.004, 0.0, math.nan, math.inf, "0.1"]), max_size=4
                    ),
                    "scale_sigma_pct": st.lists(
                        st.sampled_from([0.01, -0.01, 0.0, math.nan, None]), max_size=3
                    ),
                }
            )
            | _bad_numbers
        )
        cam["uncertainty"] = value
        ops.append(f"{where}.uncertainty := {value!r}")
    return data


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _times(v: Any, f: float) -> Any:
    return v * f if _is_number(v) else v


def assert_valid(cal: Calibration, as_written: bool, workdir: Path) -> None:
    """What a loaded calibration promises, and that it saves and loads back the same."""
    assert isinstance(cal, Calibration) and cal.cameras
    tol = ORTHONORMAL_TOLERANCE if as_written else 1e-6
    for name, cam in cal.cameras.items():
        rot = np.asarray(cam.rotation, dtype=float)
        assert rot.shape == (3, 3) and np.isfinite(rot).all(), name
        assert float(np.max(np.abs(rot.T @ rot - np.eye(3)))) <= tol, (name, rot)
        assert float(np.linalg.det(rot)) > 0, (name, rot)
        assert all(1e-3 <= k <= 1e3 for k in cam.scale_um_per_px), (name, cam.scale_um_per_px)  # plausible
        if cam.principal_point_px is not None:
            assert all(abs(v) <= 1e6 for v in cam.principal_point_px), name
    if as_written:
        return
    again = workdir / "saved.yaml"
    save_calibration(cal, again)
    back = load_calibration(again)
    assert back.warnings == ()
    assert back.made == cal.made
    assert back.uncertainty == cal.uncertainty
    assert list(back.cameras) == list(cal.cameras)
    for name, cam in cal.cameras.items():
        assert np.array_equal(back.cameras[name].rotation, cam.rotation), name
        assert back.cameras[name].scale_um_per_px == cam.scale_um_per_px
        assert back.cameras[name].principal_point_px == cam.principal_point_px


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz-calibration")


def _check(test: str, mutant: Mutant, as_written: bool, workdir: Path) -> None:
    path = workdir / "mutant.yaml"
    path.write_bytes(mutant.data)

    def load() -> Calibration:
        cal = load_calibration(path, as_written=as_written)
        assert_valid(cal, as_written, workdir)
        return cal

    outcome(TALLY, test, load, {str(path): mutant.data})


def test_the_sources_exist() -> None:
    assert len(SOURCES) >= 10


@settings(max_examples=2 * EXAMPLES)
@given(mutant=text_mutants(SOURCES), as_written=st.booleans())
def test_text_mutants_load_or_fail_located(mutant: Mutant, as_written: bool, workdir: Path) -> None:
    _check("test_text_mutants_load_or_fail_located", mutant, as_written, workdir)


@settings(max_examples=2 * EXAMPLES)
@given(mutant=data_mutants(SOURCES), as_written=st.booleans())
def test_data_mutants_load_or_fail_located(mutant: Mutant, as_written: bool, workdir: Path) -> None:
    _check("test_data_mutants_load_or_fail_located", mutant, as_written, workdir)


@settings(max_examples=3 * EXAMPLES)
@given(mutant=data_mutants(SOURCES, extra_ops=numeric_ops), as_written=st.booleans())
def test_numeric_mutants_load_or_fail_located(mutant: Mutant, as_written: bool, workdir: Path) -> None:
    _check("test_numeric_mutants_load_or_fail_located", mutant, as_written, workdir)


_IDENTITY = b"[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]"
FOUND = [
    Found(
        "empty-residuals-do-not-round-trip",
        b"format: microalign.calibration/1\nmade: {when: '2014-01-01', how: t, residuals_px: {}}\n"
        b"cameras:\n  L:\n    rotation: " + _IDENTITY + b"\n    scale_um_per_px: [0.31, 0.313]\n",
        "save_calibration writes residuals_px: {} as null: it loads back as None",
    ),
    Found(
        "rotation-entries-overflow",
        b"format: microalign.calibration/1\nmade: {when: '2014-01-01', how: t}\ncameras:\n  L:\n"
        b"    rotation: [[1e308, 0.0, 0.0], [0.0, 1e308, 0.0], [0.0, 0.0, 1e308]]\n"
        b"    scale_um_per_px: [0.31, 0.313]\n",
        "RuntimeWarning (overflow in R.T @ R) from _rotation_problems",
    ),
]


@pytest.mark.parametrize("as_written", [False, True], ids=["nearest", "as-written"])
@pytest.mark.parametrize("case", FOUND, ids=[c.id for c in FOUND])
def test_what_fuzzing_found(case: Found, as_written: bool, workdir: Path) -> None:
    _check("test_what_fuzzing_found", Mutant(case.id, (case.was,), case.data), as_written, workdir)
