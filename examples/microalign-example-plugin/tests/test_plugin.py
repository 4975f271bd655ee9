"""The example plugin's own tests: its device alone, its measures alone, and both in a run of
the shipped recipe on the simulated bench, in-process.

    pip install -e '.[test]' && pytest        # from examples/microalign-example-plugin
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from microalign.engine import (
    DeviceContext,
    DeviceFault,
    FakeClock,
    LimitError,
    MeasurementError,
    Plugins,
    load_plugins,
)
from microalign.engine.testing import run_recipe

from microalign_example.light import Light, LightParams, RingLight
from microalign_example.sharpness import normalized_variance, tenengrad

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "sharpness.yaml"


@pytest.fixture
def plugins(monkeypatch: pytest.MonkeyPatch) -> Plugins:
    """The built-ins and this plugin, by module name: the code of this checkout, installed or not
    (with autoload on, an installed copy would be registered a second time, and refused)."""
    monkeypatch.setenv("MICROALIGN_DISABLE_PLUGIN_AUTOLOAD", "1")
    return load_plugins(["microalign_example.plugin"])


def test_the_recipe_is_sharper_in_focus(plugins: Plugins, tmp_path: Path) -> None:
    result = run_recipe(
        RECIPE,
        ["vars.seed=2"],
        plugins=plugins,
        logs_dir=tmp_path / "logs",  # the run's clock is a FakeClock: the light's settle_s costs no time
    )
    assert result.status == "succeeded", result.summary["error"]
    out = result.summary["outputs"]
    assert out["sharp_tenengrad"] > 5 * out["blurred_tenengrad"]
    assert abs(out["focus_um"] - result.summary["truth"]["cameras"]["L"]["focus_equator_um"]) < 1
    assert out["light_pct"] == pytest.approx(75, abs=100 / 255)


def test_sharpness_csv_tables_each_sharpness_step(plugins: Plugins, tmp_path: Path) -> None:
    """``run --sharpness-csv`` is ``options={"example": {"sharpness_csv": True}}`` from Python."""
    asked = {"example": {"sharpness_csv": True}}
    result = run_recipe(RECIPE, plugins=plugins, logs_dir=tmp_path / "logs", options=asked)
    assert result.status == "succeeded", result.summary["error"]
    header, *rows = (result.run_dir / "sharpness.csv").read_text().splitlines()
    assert header == "step,tenengrad,normalized_variance,mean_grey,light_pct"
    steps = result.summary["steps"]
    assert [row.split(",")[0] for row in rows] == ["blurred", "sharp"]
    for row in rows:
        name, *cells = row.split(",")
        assert [float(c) for c in cells] == [steps[name][c] for c in header.split(",")[1:]]
    plain = run_recipe(RECIPE, plugins=plugins, logs_dir=tmp_path / "logs")
    assert not (plain.run_dir / "sharpness.csv").exists()


def test_the_ring_light_reads_back_its_dac_step() -> None:
    light = RingLight(
        LightParams(levels=5, max_intensity_pct=80), DeviceContext("ring", {}, FakeClock(), Path())
    )
    assert isinstance(light, Light)  # what ctx.device("ring", Light) checks
    light.open()
    light.set_intensity_pct(60)
    assert light.intensity_pct() == 50.0  # 5 levels: 0, 25, 50, 75, 100 %
    with pytest.raises(LimitError, match=r"device 'ring': set_intensity_pct\(90\): outside 0\.\.80"):
        light.set_intensity_pct(90)
    assert light.intensity_pct() == 50.0  # nothing changed
    light.stop()
    light.stop()  # never raises, however often
    assert light.intensity_pct() == 0.0
    light.close()
    with pytest.raises(DeviceFault, match="not open"):
        light.intensity_pct()


def test_the_measures_prefer_a_sharp_edge() -> None:
    u = np.arange(64, dtype=np.float64)
    sharp = np.tile(np.where(u < 32, 50.0, 200.0), (16, 1))
    blurred = np.tile(50 + 150 / (1 + np.exp(-(u - 32) / 4)), (16, 1))
    assert tenengrad(sharp) > 4 * tenengrad(blurred)
    assert normalized_variance(sharp) > normalized_variance(blurred)
    with pytest.raises(MeasurementError, match="black"):
        normalized_variance(np.zeros((8, 8)))


def test_the_command_reports_the_dac_step_and_refuses_a_bad_level_count(
    capsys: pytest.CaptureFixture[str],
) -> None:
    import argparse

    from microalign.engine import UsageError

    from microalign_example.command import COMMAND

    parser = argparse.ArgumentParser(prog="microalign ring-light")
    COMMAND.add_arguments(parser)
    assert COMMAND.run(parser.parse_args(["60", "--levels", "5"])) == 0
    assert capsys.readouterr().out == "60 % asked, 50.000 % given (5 steps)\n"
    with pytest.raises(UsageError, match="--levels 1: a DAC has 2 to 65536 steps"):
        COMMAND.run(parser.parse_args(["60", "--levels", "1"]))
