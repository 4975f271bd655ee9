"""The shipped recipes and calibration files: found by name, listed, copied, and installed with
the package (a wheel installed outside the checkout runs a shipped recipe by name)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest
from support import ROOT, run_cli, uv_bin

from microalign.engine._core.errors import RecipeError
from microalign.engine._recipe import shipped
from microalign.engine._recipe.load import load_recipe

SHIPPED_NAMES = sorted(p.stem for p in (ROOT / "recipes").glob("*.yaml"))


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("paper", True),
        ("align_tube_to_hole.hardware", True),
        ("my-bench_2", True),
        ("paper.yaml", False),
        ("paper.YML", False),
        ("./paper", False),
        ("calibration/paper", False),
        ("", False),
        (".hidden", False),
        ("-rf", False),
        ("x" * 101, False),
        ("a b", False),
    ],
)
def test_is_name_tells_names_from_paths(text: str, expected: bool) -> None:
    assert shipped.is_name(text) is expected


def test_the_shipped_folder_is_the_checkouts_recipes_folder() -> None:
    # an editable install serves the checkout's files: what the tests check is what ships
    assert shipped.shipped_dir().resolve() == (ROOT / "recipes").resolve()
    assert shipped.recipe_names() == SHIPPED_NAMES
    assert shipped.calibration_names() == ["paper"]


def test_a_file_wins_over_a_shipped_name(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert shipped.resolve_recipe("measure_hole") == shipped.shipped_dir() / "measure_hole.yaml"
    assert shipped.resolve_recipe("measure_hole.yaml") == shipped.shipped_dir() / "measure_hole.yaml"
    (tmp_path / "measure_hole").write_text("name: mine\n")
    assert shipped.resolve_recipe("measure_hole") == Path("measure_hole")
    # a path that does not exist stays a path: the loader reports "no such file" at it
    assert shipped.resolve_recipe("sub/measure_hole.yaml") == Path("sub/measure_hole.yaml")


def test_an_unknown_name_lists_the_shipped_recipes() -> None:
    with pytest.raises(RecipeError) as info:
        shipped.resolve_recipe("align_tube_to_hol")
    problem = info.value.problems[0]
    assert (problem.file, problem.line, problem.col) == ("align_tube_to_hol", 1, 1)
    assert "no such file, and no shipped recipe of that name" in problem.message
    assert "align_tube_to_hole, align_tube_to_hole.hardware, bench_tour" in problem.message


def test_calibration_by_name_is_the_shipped_file(tmp_path: Path, registry) -> None:
    recipe = tmp_path / "r.yaml"
    recipe.write_text("name: r\ncalibration: paper\nsteps:\n  - {id: m, use: message, with: {text: hi}}\n")
    compiled = load_recipe(recipe, registry)
    assert compiled.calibration == shipped.shipped_dir() / "calibration" / "paper.yaml"
    assert compiled.calibration.read_text() == (ROOT / "recipes/calibration/paper.yaml").read_text()


def test_an_unknown_calibration_name_is_located(tmp_path: Path) -> None:
    recipe = tmp_path / "r.yaml"
    recipe.write_text("name: r\n\ncalibration: papper\nsteps:\n  - {id: m, use: message, with: {text: hi}}\n")
    res = run_cli("validate", str(recipe))
    assert res.returncode == 2
    assert res.stderr.strip() == (
        f"{recipe}:3:14: no shipped calibration 'papper' (shipped: paper; a file beside the recipe is "
        "written as a path, e.g. ./my_calibration.yaml)"
    )


def test_a_calibration_path_beside_the_recipe_still_works(tmp_path: Path, registry) -> None:
    shutil.copy(ROOT / "recipes/calibration/paper.yaml", tmp_path / "bench.yaml")
    recipe = tmp_path / "r.yaml"
    recipe.write_text(
        "name: r\ncalibration: ./bench.yaml\nsteps:\n  - {id: m, use: message, with: {text: hi}}\n"
    )
    assert load_recipe(recipe, registry).calibration == (tmp_path / "bench.yaml").resolve()


def test_recipes_lists_every_shipped_recipe_and_calibration() -> None:
    res = run_cli("recipes", "--json")
    assert res.returncode == 0, res.stderr
    listing = res.json()
    assert [r["name"] for r in listing["recipes"]] == SHIPPED_NAMES
    for r in listing["recipes"]:
        assert r["description"], f"{r['name']} has no description"
        assert Path(r["path"]).read_bytes() == (ROOT / "recipes" / f"{r['name']}.yaml").read_bytes()
    assert [c["name"] for c in listing["calibrations"]] == ["paper"]
    text = run_cli("recipes").stdout
    for name in SHIPPED_NAMES:
        assert f"\n  {name} " in text


def test_recipes_copy_writes_the_recipe_and_never_overwrites(tmp_path: Path) -> None:
    res = run_cli("recipes", "copy", "measure_tube", str(tmp_path))
    assert res.returncode == 0, res.stderr
    copy = tmp_path / "measure_tube.yaml"
    assert copy.read_bytes() == (ROOT / "recipes" / "measure_tube.yaml").read_bytes()
    copy.write_text("# mine\n")
    again = run_cli("recipes", "copy", "measure_tube", str(tmp_path))
    assert again.returncode == 2
    assert again.stderr.strip() == f"error: {copy} exists already; not overwritten (--force overwrites it)"
    assert copy.read_text() == "# mine\n"
    assert run_cli("recipes", "copy", "measure_tube", str(tmp_path), "--force").returncode == 0
    assert copy.read_bytes() == (ROOT / "recipes" / "measure_tube.yaml").read_bytes()
    # the copy is self-contained: it validates where no recipes/ folder is
    assert run_cli("validate", "measure_tube.yaml", cwd=tmp_path).returncode == 0


def test_recipes_copy_and_show_refuse_an_unknown_name(tmp_path: Path) -> None:
    res = run_cli("recipes", "show", "nope")
    assert res.returncode == 2
    assert res.stderr.startswith("error: no shipped recipe 'nope' (shipped: align_tube_to_hole, ")
    assert run_cli("recipes", "show", "bench_tour").stdout == (ROOT / "recipes/bench_tour.yaml").read_text()
    res = run_cli("recipes", "copy", "bench_tour", str(tmp_path / "missing"))
    assert res.returncode == 2
    assert res.stderr.strip() == f"error: recipes copy: {tmp_path / 'missing'} is not a folder"


def test_version_is_the_installed_distributions() -> None:
    res = run_cli("--version")
    assert res.returncode == 0
    assert res.stdout.strip() == f"microalign {version('microalign')} (Python {sys.version.split()[0]})"


def _locked_constraints(path: Path) -> None:
    """The lock's versions as pip constraints, so the wheel's dependencies install from uv's cache."""
    proc = subprocess.run(
        [
            uv_bin(),
            "export",
            "--locked",
            "--no-hashes",
            "--no-emit-project",
            "--extra",
            "dev",
            "-o",
            str(path),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ, UV_PYTHON=sys.executable, UV_PYTHON_DOWNLOADS="never"),
    )
    assert proc.returncode == 0, proc.stderr


@pytest.mark.slow
def test_a_wheel_installed_outside_the_checkout_runs_a_shipped_recipe_by_name(tmp_path: Path) -> None:
    """``python -m build`` makes the wheel from a copy of the source; a fresh venv outside the
    checkout gets it (and the locked dependencies); there, with no recipes/ in sight, the shipped
    alignment runs by name and its calibration is found by name."""
    src = tmp_path / "src"
    shutil.copytree(
        ROOT,
        src,
        ignore=shutil.ignore_patterns(
            ".git",
            ".venv*",
            ".tools",
            "logs",
            "build",
            "dist",
            "*.egg-info",
            "__pycache__",
            ".*_cache",
            ".typecheck",
        ),
    )
    (src / "logs").mkdir()
    build = subprocess.run(
        [
            sys.executable,
            "-m",
            "build",
            "--wheel",
            "--installer",
            "uv",
            "--outdir",
            str(tmp_path / "dist"),
            str(src),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]
    (wheel,) = (tmp_path / "dist").glob("microalign-*.whl")

    venv = tmp_path / "venv"
    uv_env = dict(os.environ, UV_PYTHON_DOWNLOADS="never")
    uv_env.pop("VIRTUAL_ENV", None)
    subprocess.run(
        [uv_bin(), "venv", "--quiet", "--python", sys.executable, str(venv)], check=True, env=uv_env
    )
    constraints = tmp_path / "constraints.txt"
    _locked_constraints(constraints)
    install = subprocess.run(
        [
            uv_bin(),
            "pip",
            "install",
            "--quiet",
            "--python",
            str(venv / "bin" / "python"),
            "-c",
            str(constraints),
            str(wheel),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        env=uv_env,
    )
    assert install.returncode == 0, install.stderr

    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "MICROALIGN", "VIRTUAL_ENV"))}
    env["MICROALIGN_DISABLE_PLUGIN_AUTOLOAD"] = "1"

    def microalign(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [str(venv / "bin" / "microalign"), *args],
            cwd=work,
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
        )

    listing = json.loads(microalign("recipes", "--json").stdout)
    assert [r["name"] for r in listing["recipes"]] == SHIPPED_NAMES
    where = Path(listing["recipes"][0]["path"])
    assert where.is_relative_to(venv), f"{where} is not inside the installed package"
    assert not where.is_relative_to(ROOT)

    res = microalign(
        "run", "align_tube_to_hole", "--dry-run", "--json", "--no-rrd", "--no-frames", "--logs", "logs"
    )
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout)
    assert out["status"] == "succeeded"
    assert out["outputs"]["final_angle_deg"] < 0.05
    assert (work / out["run_dir"] / "summary.json").is_file()
