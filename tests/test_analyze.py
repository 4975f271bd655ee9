"""`microalign analyze` and the error_budget step: the paper's tube example, the calibration's
own uncertainty, and bad input."""

from __future__ import annotations

import json

import pytest
from support import ROOT, run_cli

PAPER = ROOT / "recipes" / "calibration" / "paper.yaml"


def test_analyze_reproduces_the_papers_tube_example() -> None:
    """docs/method.md: +4 px on all four components of (16, -623) L and (-12, -660) R gives 0.435 deg
    with the paper's matrices as printed (R_R corrected), 0.462 deg in the worst case of +-4 px."""
    res = run_cli("analyze", "--as-written", "--json", "--calibration", str(PAPER))
    assert res.returncode == 0, res.stderr
    out = res.json()
    assert round(out["shifted_deg"], 3) == 0.435
    assert out["worst_case_deg"] == pytest.approx(0.462, abs=0.001)
    # 0.1 px per point, no calibration error: a hundredth of a degree or so
    assert 0.005 < out["monte_carlo_mean_deg"] < 0.03 and out["calibration_only_mean_deg"] == 0


def test_analyze_with_the_nearest_rotations_and_a_calibration_uncertainty() -> None:
    res = run_cli("analyze", "--json", "--calibration", str(PAPER), "--axis-sigma-deg", "0.1")
    out = res.json()
    assert out["shifted_deg"] == pytest.approx(0.4335, abs=0.0005)
    # docs/method.md: a 0.1 deg error in a camera's rotation costs up to 0.1 deg, in both 0.14
    assert 0.05 < out["calibration_only_mean_deg"] < 0.15
    assert out["monte_carlo_mean_deg"] > out["points_only_mean_deg"]


def test_analyze_prints_a_table() -> None:
    res = run_cli("analyze", "--calibration", str(PAPER), "--vector", "L=19,-761", "--vector", "R=-27,-796")
    assert res.returncode == 0, res.stderr
    rows = dict(line.split() for line in res.stdout.splitlines())
    assert float(rows["worst_case_deg"]) == pytest.approx(0.385, abs=0.002)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--vector", "L=16"], "--vector 'L=16': expected CAM=DU,DV, such as L=16,-623"),
        (["--vector", "L=16,-623"], "an error budget needs exactly two cameras, got 1: ['L']"),
        (["--vector", "L=1,2", "--vector", "X=3,4"], "has no camera 'X' (it has: L, R)"),
        (["--e-px", "-1"], "e_px: Input should be greater than or equal to 0"),
        (["--calibration", "nowhere.yaml"], "calibration file nowhere.yaml not found"),
        (["--calibration", "papr"], "--calibration: no shipped calibration 'papr' (shipped: paper;"),
        (["--calibration", "/dev/null"], "calibration file /dev/null is not a regular file (a directory,"),
        (["--calibration", str(ROOT / "docs")], f"calibration file {ROOT / 'docs'} is not a regular file (a"),
    ],
    ids=[
        "short-vector",
        "one-camera",
        "unknown-camera",
        "negative-e",
        "no-file",
        "no-name",
        "device",
        "folder",
    ],
)
def test_analyze_refuses_bad_input(args, message) -> None:
    if "--calibration" not in args:
        args = [*args, "--calibration", str(PAPER)]
    res = run_cli("analyze", *args)
    assert res.returncode == 1
    assert message in res.stderr and "Traceback" not in res.stderr


def test_analyze_defaults_to_the_shipped_papers_calibration(tmp_path) -> None:
    # from a folder with no recipes/ in it: the default is found by name, not by a relative path
    by_default = run_cli("analyze", "--json", cwd=tmp_path)
    assert by_default.returncode == 0, by_default.stderr
    assert by_default.json() == run_cli("analyze", "--json", "--calibration", str(PAPER)).json()


def test_the_error_budget_uses_the_calibration_files_uncertainty(tmp_path) -> None:
    cal = PAPER.read_text().replace(
        "scale_um_per_px: [0.310, 0.313]",
        "scale_um_per_px: [0.310, 0.313]\n    uncertainty: {axis_sigma_deg: [0.01, 0.02, 0.03], scale_sigma_pct: [0.1, 0.2]}",
    )
    assert "uncertainty" in cal
    (tmp_path / "cal.yaml").write_text(cal)
    (tmp_path / "r.yaml").write_text(
        "name: budget\ncalibration: cal.yaml\nsteps:\n  - {id: b, use: error_budget, with: {samples: 500}}\n"
        "outputs:\n  mean: ${b.monte_carlo_mean_deg}\n  axis: ${b.axis_sigma_deg}\n"
    )
    res = run_cli("run", str(tmp_path / "r.yaml"), "--json", "--no-rrd", "--logs", str(tmp_path / "logs"))
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)["outputs"]
    assert out["axis"] == 0.03
