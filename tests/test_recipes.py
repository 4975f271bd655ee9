"""Every recipe shipped in recipes/ validates and dry-runs on the simulated bench, and its
recording passes Rerun's own verifier."""

from __future__ import annotations

from pathlib import Path

import pytest
from support import ROOT, assert_verifies, run_cli

RECIPES = sorted((ROOT / "recipes").glob("*.yaml"))


def test_there_are_recipes() -> None:
    assert RECIPES


@pytest.mark.parametrize("recipe", RECIPES, ids=lambda p: p.stem)
@pytest.mark.slow
def test_recipe_validates_and_dry_runs(recipe: Path, tmp_path, rerun_env) -> None:
    assert run_cli("validate", str(recipe)).returncode == 0
    res = run_cli("run", str(recipe), "--dry-run", "--json", "--logs", str(tmp_path), HOME=rerun_env["HOME"])
    assert res.returncode == 0, res.stderr
    out = res.json()
    assert out["status"] == "succeeded"
    assert {"hole_vector_initial", "hole_vector_final", "tube_vector"} <= set(out["truth"])
    assert_verifies(rerun_env, Path(out["run_dir"]) / "run.rrd")


def test_bench_tour_is_deterministic(tmp_path, rerun_env) -> None:
    recipe = ROOT / "recipes" / "bench_tour.yaml"
    runs = [
        run_cli(
            "run",
            str(recipe),
            "--dry-run",
            "--json",
            "--no-rrd",
            "--set",
            f"vars.seed={seed}",
            "--logs",
            str(tmp_path),
        ).json()
        for seed in (4, 4, 5)
    ]
    assert runs[0]["outputs"] == runs[1]["outputs"]
    assert runs[0]["outputs"]["mean_grey_l"] != runs[2]["outputs"]["mean_grey_l"]
