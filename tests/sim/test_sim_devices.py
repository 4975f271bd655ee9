"""The sim.* devices: protocols, registration, limits, the clock, determinism, truth."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from pydantic import BaseModel, ValidationError
from simhelpers import QUIET, Rig, build_rig

from microalign.devices.sim import plugins as sim_plugins
from microalign.devices.sim.params import BenchParams
from microalign.devices.sim.plugins import (
    SimBench,
    SimCamera,
    SimFocusStage,
    SimManipulator,
    SimPlatform,
)
from microalign.engine._core.clock import FakeClock
from microalign.engine._core.context import DeviceContext
from microalign.engine._core.errors import DeviceFault, LimitError
from microalign.engine._core.registry import Registry, device_refs
from microalign.engine.protocols import Camera, FocusStage, GroundTruth, Manipulator, Platform

KINDS = [
    (SimCamera, Camera),
    (SimFocusStage, FocusStage),
    (SimManipulator, Manipulator),
    (SimPlatform, Platform),
]


@pytest.mark.parametrize(("cls", "proto"), KINDS)
def test_devices_satisfy_their_protocols_and_hold_no_truth(cls: type, proto: type, rig: Rig) -> None:
    assert cls.device_type.provides(proto)
    assert cls.device_type.simulated
    assert not cls.device_type.provides(GroundTruth)
    dev = next(d for d in rig.devices.values() if type(d) is cls)
    assert isinstance(dev, proto)
    assert not isinstance(dev, GroundTruth)
    assert not hasattr(dev, "truth")
    # nothing public leads to an object that knows the truth
    seen: list[object] = [dev]
    for _ in range(3):
        seen = [
            getattr(o, a)
            for o in seen
            for a in dir(o)
            if not a.startswith("_") and not callable(getattr(o, a))
        ]
        assert not any(isinstance(o, GroundTruth) for o in seen)
    assert [name for name, _ in device_refs(cls.device_type.params)] == ["bench"]


def test_bench_is_the_ground_truth_and_registers_all_types() -> None:
    assert SimBench.device_type.provides(GroundTruth)
    registry = Registry()
    sim_plugins.microalign_register_devices(registry.register_device)
    assert sorted(registry.devices) == [
        "sim.bench",
        "sim.camera",
        "sim.focus_stage",
        "sim.manipulator",
        "sim.platform",
    ]


def test_truth_is_json_with_unit_vectors(rig: Rig) -> None:
    truth = json.loads(json.dumps(rig.truth()))
    for key in ("hole_vector_initial", "hole_vector_final", "tube_vector"):
        assert math.isclose(np.linalg.norm(truth[key]), 1.0, abs_tol=1e-12)
    assert truth["hole_tube_angle_deg"] == pytest.approx(7.555, abs=0.001)  # docs/method.md
    for cam in truth["cameras"].values():
        for key in (
            "sphere_centre_px",
            "hole_centre_px",
            "tube_tip_px",
            "focus_equator_um",
            "focus_hole_um",
            "focus_tube_tip_um",
            "rotation",
            "scale_um_per_px",
        ):
            assert key in cam
    assert truth["depth_of_field_um"] == pytest.approx(3.5, abs=0.05)


def test_default_calibration_is_the_polar_factor_of_the_corrected_paper_matrices(rig: Rig) -> None:
    printed = {
        "L": [[-0.999, 0.012, -0.054], [-0.051, -0.514, 0.856], [-0.019, 0.858, 0.514]],
        "R": [[0.031, 0.482, -0.876], [-0.999, 0.010, -0.033], [0.012, 0.876, 0.482]],
    }
    scales = {"L": [0.310, 0.313], "R": [0.310, 0.311]}
    for name, cam in rig.truth()["cameras"].items():
        r = np.asarray(cam["rotation"])
        assert np.allclose(r.T @ r, np.eye(3), atol=1e-12) and np.linalg.det(r) > 0
        u, _, vt = np.linalg.svd(np.asarray(printed[name]))
        assert np.allclose(r, u @ vt, atol=1e-12)
        assert cam["scale_um_per_px"] == scales[name]


def test_moves_outside_limits_are_refused_before_moving(rig: Rig) -> None:
    before = json.dumps(rig.truth())
    bad = [
        (rig.focus["L"].move_to, 6000.0),
        (rig.focus["R"].move_to, float("nan")),
        (rig.manipulator.move_to, (0.0, 0.0, 13000.0)),
        (rig.manipulator.move_by, (-30000.0, 0.0, 0.0)),
        (rig.platform.rotate_to, (0.0, 31.0)),
        (rig.platform.rotate_to, (-45.0, 0.0)),
    ]
    for move, target in bad:
        with pytest.raises(LimitError, match="nothing was moved") as err:
            move(target)
        assert err.value.device in rig.devices
    assert json.dumps(rig.truth()) == before


def test_limits_are_reported(rig: Rig) -> None:
    assert rig.focus["L"].limits_um() == (-5000.0, 5000.0)
    assert rig.manipulator.limits_um() == ((-12700.0, 12700.0),) * 3
    assert rig.platform.limits_deg() == ((-30.0, 30.0), (-30.0, 30.0))
    assert rig.platform.stacking() == "Rx.Ry"
    assert rig.cams["L"].image_size_px() == (1280, 960)


def test_manipulator_rounds_to_its_resolution(rig: Rig) -> None:
    rig.manipulator.move_to((1.013, -2.0, 300.0))
    x, y, z = rig.manipulator.position_um()
    assert x == pytest.approx(1.0, abs=1e-12) and (y, z) == (pytest.approx(-2.0), pytest.approx(300.0))
    rig.manipulator.move_by((0.05, 0.0, 0.0))
    assert rig.manipulator.position_um()[0] == pytest.approx(1.04, abs=1e-12)


def test_moves_take_time_on_the_injected_clock() -> None:
    rig = build_rig(
        focus={"speed_um_per_s": 100.0},
        manipulator={"speed_um_per_s": 50.0},
        platform={"speed_deg_per_s": 2.0},
        camera={"frame_time_s": 0.01},
    )
    t0 = rig.clock.monotonic()
    rig.focus["L"].move_to(rig.focus["L"].position_um() + 25.0)
    assert rig.clock.monotonic() - t0 == pytest.approx(0.25)
    x, y, z = rig.manipulator.position_um()
    rig.manipulator.move_to((x + 30.0, y + 40.0, z))
    assert rig.clock.monotonic() - t0 == pytest.approx(1.25)
    rig.platform.rotate_to((3.0, -1.0))
    assert rig.clock.monotonic() - t0 == pytest.approx(2.75)
    frame = rig.cams["L"].grab()
    assert rig.clock.monotonic() - t0 == pytest.approx(2.76)
    assert frame.timestamp_s == rig.clock.wall()
    assert frame.meta["sequence"] == 0 and rig.cams["L"].grab().meta["sequence"] == 1


def test_bad_commands_and_closed_devices_are_device_faults(rig: Rig) -> None:
    with pytest.raises(DeviceFault, match="expected 3 numbers"):
        rig.manipulator.move_to((1.0, 2.0))  # type: ignore[arg-type]
    rig.cams["L"].close()
    with pytest.raises(DeviceFault, match="closed"):
        rig.cams["L"].grab()
    rig.cams["L"].stop()  # never raises
    ctx = DeviceContext("cam_X", rig.devices, rig.clock, Path("."))
    with pytest.raises(DeviceFault, match="no camera 'X'"):
        SimCamera(SimCamera.device_type.params(camera="X"), ctx)


def test_truth_stays_readable_after_close(rig: Rig) -> None:
    for dev in rig.devices.values():
        dev.stop()
        dev.close()
    assert rig.truth()["hole_vector_final"]


def _frames(rig: Rig, n: int = 3) -> list[bytes]:
    out = []
    for k in range(n):
        rig.focus["L"].move_to(150.0 + k)
        out.append(rig.cams["L"].grab().image.tobytes())
        out.append(rig.cams["R"].grab().image.tobytes())
    return out


def test_same_seed_and_state_give_identical_frames() -> None:
    a, b = _frames(build_rig({"seed": 5})), _frames(build_rig({"seed": 5}))
    assert a == b
    assert _frames(build_rig({"seed": 6}))[0] != a[0]
    rig = build_rig({"seed": 5})
    assert rig.cams["L"].grab().image.tobytes() != rig.cams["L"].grab().image.tobytes()
    quiet = build_rig(QUIET)
    assert quiet.cams["L"].grab().image.tobytes() == quiet.cams["L"].grab().image.tobytes()


def test_vectors_are_normalised_and_zero_vectors_refused() -> None:
    p = BenchParams.model_validate({"hole": {"vector": [0, 0, 2]}, "tube": {"vector": [1, 1, 0]}})
    assert p.hole.vector == (0.0, 0.0, 1.0)
    assert p.tube.vector == pytest.approx((math.sqrt(0.5), math.sqrt(0.5), 0.0))
    assert np.linalg.norm(BenchParams().hole.vector) == pytest.approx(1.0, abs=1e-15)
    with pytest.raises(ValidationError, match="zero vector"):
        BenchParams.model_validate({"tube": {"vector": [0, 0, 0]}})


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"sphere": {"radius": 3}}, "Extra inputs"),
        (
            {
                "cameras": {
                    "R": {
                        "rotation": [[0.031, 0.0482, -0.876], [-0.999, 0.010, -0.033], [0.012, 0.876, 0.482]]
                    }
                }
            },
            "column o has norm 0.877",
        ),
        ({"cameras": {"R": {"rotation": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]}}}, "determinant"),
        ({"cameras": {"top": {}}}, "give rotation and scale_um_per_px"),
        ({"platform": {"initial_deg": [40, 0]}}, "outside its limits"),
        ({"platform": {"limits_x_deg": [10, -10]}}, "low < high"),
        ({"cameras": {"L": {"focus_initial_um": 9000}}}, "outside the focus limits"),
        ({"optics": {"numerical_aperture": float("inf")}}, "finite"),
    ],
)
def test_bad_bench_params_are_refused_with_a_clear_message(data: dict, message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        BenchParams.model_validate(data)


def _fields(model: type[BaseModel]) -> list[tuple[str, str | None]]:
    out = []
    for name, info in model.model_fields.items():
        out.append((f"{model.__name__}.{name}", info.description))
        ann = info.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            out += _fields(ann)
    return out


@pytest.mark.parametrize("cls", [SimBench, SimCamera, SimFocusStage, SimManipulator, SimPlatform])
def test_every_parameter_has_a_description_and_a_schema(cls: type) -> None:
    from microalign.devices.sim.params import CameraParams

    params = cls.device_type.params
    fields = _fields(params) + (_fields(CameraParams) if cls is SimBench else [])
    assert all(desc for _, desc in fields), [n for n, d in fields if not d]
    json.dumps(params.model_json_schema())


def test_a_recipe_can_name_just_the_camera() -> None:
    devices: dict[str, object] = {}
    clock = FakeClock()
    devices["bench"] = SimBench(BenchParams(), DeviceContext("bench", devices, clock, Path(".")))
    params = SimCamera.device_type.params.model_validate({"camera": "R"})
    cam = SimCamera(params, DeviceContext("cam", devices, clock, Path(".")))
    assert cam.grab().image.shape == (960, 1280)


def test_loading_the_plugin_imports_no_opencv() -> None:
    """Validating a recipe loads the plugin; OpenCV loads only when a bench is built."""
    import subprocess
    import sys

    code = (
        "import sys, microalign.devices.sim.plugins as p; print('cv2' in sys.modules, 'rerun' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.split()
    assert out == ["False", "False"]


def test_a_cameras_true_calibration_is_accepted_as_a_recipe_gives_it() -> None:
    """Recipes are validated strictly from YAML/JSON data, where tuples arrive as lists."""
    from microalign.devices.sim.params import BenchParams
    from microalign.engine._recipe.located import validate_strict

    rows = [[-1.0, 0.0, 0.0], [0.0, -0.5, 0.8660254], [0.0, 0.8660254, 0.5]]
    params = validate_strict(
        BenchParams, {"cameras": {"L": {"scale_um_per_px": [0.312, 0.311], "rotation": rows}}}
    )
    assert params.cameras["L"].scale_um_per_px == (0.312, 0.311)
    assert set(params.cameras) == {"L", "R"} and params.cameras["R"].scale_um_per_px is None
