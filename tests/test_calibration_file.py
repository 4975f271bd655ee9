"""Calibration files (microalign.calibration/1): located rejections, the paper's corrected
matrices, nearest rotations, save/load round trips and random perturbations around the
tolerance.

Each rejected fixture in tests/fixtures/calibration/ starts with ``# expect: LINE:COL: message``
lines, in report order; files named ``good-*.yaml`` must load.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from microalign.engine._core.errors import RecipeError
from microalign.plugins.calibration import (
    ORTHONORMAL_TOLERANCE,
    Calibration,
    CalibrationInfo,
    load_calibration,
    save_calibration,
)
from microalign.plugins.geometry.camera import CameraModel

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "tests" / "fixtures" / "calibration"
PAPER = ROOT / "recipes" / "calibration" / "paper.yaml"
BAD = sorted(p for p in FIXTURES.glob("*.yaml") if not p.name.startswith("good-"))

R_L = [[-0.999, 0.012, -0.054], [-0.051, -0.514, 0.856], [-0.019, 0.858, 0.514]]
R_R = [[0.031, 0.482, -0.876], [-0.999, 0.010, -0.033], [0.012, 0.876, 0.482]]


def polar(m: list[list[float]] | np.ndarray) -> np.ndarray:
    """The SVD polar factor with det +1, computed here independently of the loader."""
    u, _, vt = np.linalg.svd(np.asarray(m, dtype=float))
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def expectations(path: Path) -> list[str]:
    out = []
    for line in path.read_text(encoding="utf-8").splitlines():
        if not line.startswith("#"):
            break
        if line.startswith("# expect: "):
            out.append(line.removeprefix("# expect: "))
    return out


def test_the_corpus_has_bad_and_good_files() -> None:
    assert len(BAD) >= 10
    assert all(expectations(p) for p in BAD), "every rejected fixture says what it expects"


@pytest.mark.parametrize("path", BAD, ids=[p.stem for p in BAD])
def test_every_rejection_is_located(path: Path) -> None:
    with pytest.raises(RecipeError) as info:
        load_calibration(path)
    expected = [f"{path}:{e}" for e in expectations(path)]
    assert str(info.value).splitlines() == expected
    assert [f"{p.file}:{p.line}:{p.col}: {p.message}" for p in info.value.problems] == expected


def test_the_papers_printed_matrix_is_rejected_at_its_rotation() -> None:
    path = FIXTURES / "printed-typo.yaml"
    with pytest.raises(RecipeError) as info:
        load_calibration(path)
    (problem,) = info.value.problems
    assert (problem.file, problem.line, problem.col) == (str(path), 14, 7)
    assert problem.message.startswith(
        "camera 'R': rotation is not orthonormal within 0.02: column o has norm 0.8774"
    )
    assert "columns o and a have dot product +0.3797" in problem.message


def test_the_corrected_paper_matrices_load_with_a_warning() -> None:
    cal = load_calibration(PAPER)
    assert sorted(cal.cameras) == ["L", "R"]
    assert cal.path == PAPER
    assert cal.made.when == "2014-01-01" and "0.482" in cal.made.how and cal.made.residuals_px is None
    left, right = cal.pair()
    assert np.abs(left.rotation - polar(R_L)).max() < 1e-15
    assert np.abs(right.rotation - polar(R_R)).max() < 1e-15
    assert left.scale_um_per_px == (0.310, 0.313) and right.scale_um_per_px == (0.310, 0.311)
    assert left.principal_point_px is None
    warn_l, warn_r = cal.warnings
    assert warn_l.startswith(f"{PAPER}:23:7: camera 'L': rotation is not exactly orthonormal")
    assert warn_r == (
        f"{PAPER}:30:7: camera 'R': rotation is not exactly orthonormal: its columns are up to 0.89 deg "
        "from perpendicular (largest |R^T R - I| entry 0.0155); replaced by its nearest rotation "
        "(SVD polar factor), which turns a column by up to 0.55 deg"
    )


def test_a_good_file_loads_without_warnings() -> None:
    cal = load_calibration(FIXTURES / "good-exact.yaml")
    assert cal.warnings == ()
    assert cal.made == CalibrationInfo(
        when="2024-05-17T14:03:00",
        how="five-move least squares on the bench, projected onto the nearest rotation",
        residuals_px={"A": 0.04, "B": 0.06},
    )
    a, b = cal.pair("A", "B")
    assert a.principal_point_px == (639.5, 479.5) and b.principal_point_px is None
    assert np.array_equal(a.rotation, [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    with pytest.raises(KeyError, match=r"no camera 'L'; it has \['A', 'B'\]"):
        cal.pair()


def test_a_missing_file_is_a_located_error(tmp_path: Path) -> None:
    path = tmp_path / "nope.yaml"
    with pytest.raises(RecipeError, match=f"^{path}:1:1: no such file$"):
        load_calibration(path)


def same(a: Calibration, b: Calibration) -> None:
    assert a.made == b.made
    assert list(a.cameras) == list(b.cameras)
    for name, cam in a.cameras.items():
        other = b.cameras[name]
        assert np.array_equal(cam.rotation, other.rotation)
        assert cam.scale_um_per_px == other.scale_um_per_px
        assert cam.principal_point_px == other.principal_point_px


@pytest.mark.parametrize("source", [PAPER, FIXTURES / "good-exact.yaml"], ids=["paper", "good-exact"])
def test_save_and_load_round_trip(source: Path, tmp_path: Path) -> None:
    cal = load_calibration(source)
    out = tmp_path / "saved.yaml"
    save_calibration(cal, out)
    again = load_calibration(out)
    assert again.warnings == ()  # the nearest rotations, written in full precision
    same(cal, again)
    save_calibration(again, tmp_path / "twice.yaml")
    assert (tmp_path / "twice.yaml").read_text() == out.read_text()


def test_saving_text_that_needs_quoting(tmp_path: Path) -> None:
    cal = Calibration(
        cameras={"left cam": CameraModel("left cam", np.eye(3), (1.5e-3, 2.5), (0.0, -1.5))},
        made=CalibrationInfo(
            when="2024-01-02", how='a "quoted": value, with µ and #', residuals_px={"left cam": 0.1}
        ),
    )
    save_calibration(cal, tmp_path / "q.yaml")
    same(cal, load_calibration(tmp_path / "q.yaml"))


def random_rotation(q: tuple[float, float, float, float]) -> np.ndarray:
    w, x, y, z = np.array(q) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


FILE = """\
format: microalign.calibration/1
made: {{when: "2024-01-01", how: "perturbed"}}
cameras:
  C:
    rotation: {rows}
    scale_um_per_px: [0.31, 0.313]
"""


@settings(max_examples=200, deadline=None)
@given(
    st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: np.linalg.norm(q) > 0.2),
    st.lists(st.floats(-1, 1), min_size=9, max_size=9),
    st.floats(0.0, 0.03),
)
def test_perturbed_rotations_load_within_the_tolerance_and_not_beyond(
    q: tuple[float, float, float, float], noise: list[float], size: float
) -> None:
    rot = random_rotation(q) + size * np.array(noise).reshape(3, 3)
    defect = np.abs(rot.T @ rot - np.eye(3)).max()
    assume(abs(defect - ORTHONORMAL_TOLERANCE) > 1e-6)  # not on the edge, where the last digit decides
    rows = "[" + ", ".join("[" + ", ".join(repr(float(x)) for x in row) + "]" for row in rot) + "]"
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "c.yaml"
        path.write_text(FILE.format(rows=rows), encoding="utf-8")
        if defect <= ORTHONORMAL_TOLERANCE:
            cal = load_calibration(path)
            exact = defect <= 1e-9  # a rotation to the digits written is kept as written
            assert np.abs(cal.cameras["C"].rotation - (rot if exact else polar(rot))).max() < 1e-12
            assert len(cal.warnings) == (0 if exact else 1)
        else:
            with pytest.raises(RecipeError) as info:
                load_calibration(path)
            (problem,) = info.value.problems
            assert (problem.line, problem.col) == (5, 15)
            assert problem.message.startswith("camera 'C': rotation is not orthonormal within 0.02: ")


def test_validate_and_run_refuse_a_recipe_whose_calibration_is_broken(tmp_path) -> None:
    """The file is checked before any device opens: the paper's printed typo, located."""
    from support import run_cli

    (tmp_path / "cal.yaml").write_text((FIXTURES / "printed-typo.yaml").read_text())
    recipe = tmp_path / "r.yaml"
    recipe.write_text("name: r\ncalibration: cal.yaml\nsteps:\n  - {id: b, use: error_budget}\n")
    for args in (["validate", str(recipe)], ["run", str(recipe), "--logs", str(tmp_path / "logs")]):
        res = run_cli(*args)
        assert res.returncode == 2
        assert (
            f"{tmp_path / 'cal.yaml'}:14:7: camera 'R': rotation is not orthonormal within 0.02" in res.stderr
        )
        assert "Traceback" not in res.stderr
    assert not (tmp_path / "logs").exists()


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        (
            "scale_um_per_px: [0.310, 0.313]",
            "scale_um_per_px: [1.0e-300, 0.313]",
            "26:23: camera 'L': scale_um_per_px[0] (k_x, along u) = 1e-300 um/px is not a microscope's "
            "(expected 0.001 .. 1000: a unit or a typo?)",
        ),
        (
            "scale_um_per_px: [0.310, 0.313]",
            "scale_um_per_px: [0.310, 310000]",
            "26:30: camera 'L': scale_um_per_px[1] (k_y, along v) = 310000 um/px is not a microscope's",
        ),
        (
            "principal_point_px: null",
            "principal_point_px: [1.0e300, 5]",
            "27:26: camera 'L': principal_point_px[0] = 1e+300 px lies beyond any sensor",
        ),
    ],
)
def test_implausible_scales_and_principal_points_are_refused(
    tmp_path: Path, old: str, new: str, message: str
) -> None:
    """Accepted, they made numpy warn of overflows on stderr (under --json too) and gave nonsense."""
    text = (ROOT / "recipes" / "calibration" / "paper.yaml").read_text()
    path = tmp_path / "cal.yaml"
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(RecipeError) as info:
        load_calibration(path)
    assert f"{path}:{message}" in str(info.value)
