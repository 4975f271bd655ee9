"""The example plugin (examples/microalign-example-plugin) as a user gets it, and the guide
that quotes it.

The package is installed by uv's pip into a folder of its own (never into the project's
environment, where every other test would see it); with that folder on PYTHONPATH the real
``microalign`` command finds it through its ``.dist-info`` entry point, autoload on. Every code
snippet of docs/plugins.md must be the example's code, verbatim.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from support import ROOT, uv_bin

EXAMPLE = ROOT / "examples" / "microalign-example-plugin"
GUIDE = ROOT / "docs" / "plugins.md"
BOX_PX = [1000, 150, 1140, 250]  # the recipe's box: a stretch of camera L's silhouette


@pytest.fixture(scope="module")
def example(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """``(copy, site)``: a copy of the example's folder and the folder uv installed it into.
    setuptools builds in the source folder (``build/``, ``*.egg-info``): hence the copy. The build
    runs in an isolated environment (the project's setuptools cannot build wheels alone)."""
    base = tmp_path_factory.mktemp("example-plugin")
    copy, site = base / "src", base / "site"
    shutil.copytree(
        EXAMPLE, copy, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__", ".*_cache")
    )
    proc = subprocess.run(
        [uv_bin(), "pip", "install", "--no-deps", "--quiet", "--target", str(site), str(copy)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (site / "microalign_example" / "plugin.py").is_file()
    return copy, site


def microalign(site: Path, *args: str, cwd: Path, **env: str) -> subprocess.CompletedProcess[str]:
    """The installed ``microalign`` command with only ``site`` on PYTHONPATH (not the toy test
    plugin ``support.run_cli`` adds) and entry-point autoload on unless ``env`` turns it off."""
    base = {
        k: v
        for k, v in os.environ.items()
        if k not in ("PYTHONPATH", "MICROALIGN_PLUGINS", "MICROALIGN_DISABLE_PLUGIN_AUTOLOAD")
    }
    script = Path(sys.executable).with_name("microalign")
    command = [str(script)] if script.exists() else [sys.executable, "-m", "microalign.engine"]
    return subprocess.run(
        [*command, *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=120,
        env={**base, "PYTHONPATH": str(site), **env},
    )


def test_plugins_lists_both_types_from_the_entry_point(example: tuple[Path, Path], tmp_path: Path) -> None:
    _, site = example
    listing = microalign(site, "plugins", "--json", cwd=tmp_path)
    assert listing.returncode == 0, listing.stderr
    info = json.loads(listing.stdout)
    steps = {s["name"]: s for s in info["steps"]}
    devices = {d["name"]: d for d in info["devices"]}
    step, light = steps["example.sharpness"], devices["example.ring_light"]
    assert step["description"].startswith("Grab a frame and score its sharpness inside a box")
    assert step["plugin"] == "microalign_example.sharpness"
    assert light["description"].startswith("A simulated LED ring light")
    assert light["simulated"] is True
    for fields in (step["params"], step["outputs"], light["params"]):
        assert all(f["description"] for f in fields)
    params = {f["name"]: f for f in step["params"]}
    assert params["camera"]["device"] == "Camera" and params["camera"]["required"]
    assert params["light"]["device"] == "Light" and not params["light"]["required"]
    assert {f["name"] for f in step["outputs"]} >= {"tenengrad", "normalized_variance", "light_pct"}

    text = microalign(site, "plugins", cwd=tmp_path).stdout
    assert "example.sharpness  [microalign_example.sharpness]" in text
    assert "example.ring_light (simulated)  [microalign_example.light]" in text
    assert "light: string | null = None (device: Light)" in text

    off = microalign(site, "plugins", "--json", cwd=tmp_path, MICROALIGN_DISABLE_PLUGIN_AUTOLOAD="1")
    assert off.returncode == 0, off.stderr
    assert "example.sharpness" not in {s["name"] for s in json.loads(off.stdout)["steps"]}


def test_its_command_is_found_through_its_entry_point(example: tuple[Path, Path], tmp_path: Path) -> None:
    _, site = example
    listed = microalign(site, "--help", cwd=tmp_path)
    assert listed.returncode == 0 and "ring-light" in listed.stdout, listed.stderr
    ran = microalign(site, "ring-light", "40", "--levels", "5", cwd=tmp_path)
    assert (ran.returncode, ran.stdout, ran.stderr) == (0, "40 % asked, 50.000 % given (5 steps)\n", "")
    over = microalign(site, "ring-light", "140", cwd=tmp_path)
    assert (over.returncode, over.stderr) == (
        1,
        "error: device 'ring': set_intensity_pct(140.0): outside 0..100.0 percent\n",
    )
    off = microalign(site, "ring-light", "40", cwd=tmp_path, MICROALIGN_DISABLE_PLUGIN_AUTOLOAD="1")
    assert off.returncode == 2 and "invalid choice: 'ring-light'" in off.stderr


def test_the_recipe_is_sharper_with_the_equator_in_focus(example: tuple[Path, Path], tmp_path: Path) -> None:
    copy, site = example
    recipe = tmp_path / "sharpness.yaml"
    recipe.write_text((copy / "recipes" / "sharpness.yaml").read_text())
    args = ("run", str(recipe), "--dry-run", "--json", "--no-rrd", "--logs", str(tmp_path / "logs"))
    res = microalign(site, *args, "--set", "vars.seed=3", "--sharpness-csv", cwd=tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    out = json.loads(res.stdout)
    assert out["status"] == "succeeded"
    blurred, equator, sharp = (out["steps"][k] for k in ("blurred", "equator", "sharp"))
    truth = out["truth"]["cameras"]["L"]

    # 50 um off (the bench starts there), then autofocused on the equator
    assert abs(equator["best_um"] - truth["focus_equator_um"]) < 1.0
    assert sharp["tenengrad"] > 5 * blurred["tenengrad"]
    assert sharp["normalized_variance"] > blurred["normalized_variance"]
    assert abs(sharp["mean_grey"] - blurred["mean_grey"]) < 0.1 * blurred["mean_grey"]
    assert blurred["box_px"] == sharp["box_px"] == BOX_PX
    assert out["outputs"]["gain"] == pytest.approx(sharp["tenengrad"] / blurred["tenengrad"])

    # the light: opened at 40 %, set to 75 % by the second step, read back as its DAC step
    assert blurred["light_pct"] == pytest.approx(40, abs=100 / 255)
    assert sharp["light_pct"] == pytest.approx(75, abs=100 / 255) and sharp["light_pct"] != 75

    # what the step logged reached the run record
    events = [json.loads(line) for line in (Path(out["run_dir"]) / "events.jsonl").read_text().splitlines()]
    logged = {(e["step"], e["kind"]) for e in events if e["event"] == "value"}
    assert {("blurred", "Image"), ("blurred", "Line2D"), ("sharp", "Scalar"), ("sharp", "Text")} <= logged
    lines = [e["value"] for e in events if e["event"] == "value" and e["kind"] == "Line2D"]
    assert lines[0]["label"] == "blurred.box" and lines[0]["camera"] == "cam_L"
    scalars = {e["value"]["name"] for e in events if e["event"] == "value" and e["kind"] == "Scalar"}
    assert {"blurred.tenengrad", "sharp.normalized_variance", "ring.intensity_pct"} <= scalars

    # the plugin's own option of `run` reached its observer
    rows = (Path(out["run_dir"]) / "sharpness.csv").read_text().splitlines()
    assert [r.split(",")[:2] for r in rows[1:]] == [
        ["blurred", repr(blurred["tenengrad"])],
        ["sharp", repr(sharp["tenengrad"])],
    ]
    helped = microalign(site, "run", "--help", cwd=tmp_path)
    assert "the example plugin:\n  --sharpness-csv" in helped.stdout, helped.stderr


def test_bad_recipes_are_refused_and_failures_are_reported(
    example: tuple[Path, Path], tmp_path: Path
) -> None:
    _, site = example
    head = (
        "name: bad\ndevices:\n  bench: {use: sim.bench}\n  cam_L: {use: sim.camera, with: {camera: L}}\n"
        "  ring: {use: example.ring_light}\nsteps:\n"
    )
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        head + "  - {id: a, use: example.sharpness, with: {camera: cam_L, boxpx: [0, 0, 9, 9]}}\n"
        "  - {id: b, use: example.sharpness, with: {camera: cam_L, light: cam_L}}\n"
        "  - {id: c, use: example.sharpness, with: {camera: ring}}\n"
    )
    res = microalign(site, "validate", str(bad), cwd=tmp_path)
    assert res.returncode == 2, res.stdout + res.stderr
    assert "unknown key 'boxpx' (did you mean 'box_px'?)" in res.stderr
    assert "step 'b': device 'cam_L' (sim.camera) is not a Light" in res.stderr
    assert "step 'c': device 'ring' (example.ring_light) is not a Camera" in res.stderr

    failing = tmp_path / "failing.yaml"
    failing.write_text(
        head + "  - {id: a, use: example.sharpness, with: {camera: cam_L, box_px: [0, 900, 100, 960], "
        "min_tenengrad: 1.0e+6}}\n"
    )
    args = ("run", str(failing), "--dry-run", "--json", "--no-rrd", "--logs", str(tmp_path / "logs"))
    res = microalign(site, *args, cwd=tmp_path)
    assert res.returncode == 1, res.stdout + res.stderr
    error = json.loads(res.stdout)["error"]
    assert error["kind"] == "MeasurementError"
    assert "is below min_tenengrad" in error["message"] and "internal error" not in error["message"]


@pytest.mark.slow
def test_the_examples_own_tests_pass(example: tuple[Path, Path]) -> None:
    copy, site = example
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider"],
        capture_output=True,
        text=True,
        cwd=copy,
        timeout=300,
        env={**os.environ, "PYTHONPATH": str(site), "PYTHONDONTWRITEBYTECODE": "1"},
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "5 passed" in proc.stdout


def blocks(text: str, lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```", text, flags=re.S | re.M)


def test_the_guides_snippets_are_the_examples_code() -> None:
    guide = GUIDE.read_text()
    sources = {
        "python": [p for p in EXAMPLE.rglob("*.py") if "build" not in p.parts],
        "toml": [EXAMPLE / "pyproject.toml"],
        "yaml": sorted((EXAMPLE / "recipes").glob("*.yaml")),
    }
    texts = {lang: {p: p.read_text() for p in paths} for lang, paths in sources.items()}
    found = {lang: blocks(guide, lang) for lang in sources}
    assert len(found["python"]) >= 6 and found["toml"] and found["yaml"]
    for lang, snippets in found.items():
        for snippet in snippets:
            where = [p.relative_to(EXAMPLE) for p, t in texts[lang].items() if snippet in t]
            assert where, f"this {lang} block of docs/plugins.md is not in the example plugin:\n{snippet}"
    # no other fenced code that could drift unchecked
    fences = re.findall(r"^```(\w*)$", guide, flags=re.M)
    assert set(fences[::2]) <= {"python", "toml", "yaml", "sh"}
