"""The sim devices' ``fault:`` knob: when it trips, what it refuses, what it leaves untouched,
when it clears, how often it comes back, and which knob values are refused."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from pydantic import BaseModel, ValidationError
from simhelpers import Rig, build_rig

from microalign.devices.sim.params import FaultParams, ManipulatorFaultParams, StageFaultParams
from microalign.devices.sim.plugins import (
    SimCameraParams,
    SimFocusStageParams,
    SimManipulatorParams,
    SimPlatformParams,
)
from microalign.engine._core.errors import DeviceFault, LimitError
from microalign.engine._recipe.located import validate_strict
from microalign.engine.protocols import Warnings

SMALL = {"cameras": {c: {"image_size_px": [96, 72]} for c in "LR"}}
"""Bench parameters for small frames (noise on): fast to render, still seeded per frame."""


def _truth(rig: Rig) -> str:
    return json.dumps(rig.truth())


# ---------------------------------------------------------------------- no fault
def test_without_a_fault_nothing_changes_and_every_moving_device_reports_no_flags(rig: Rig) -> None:
    for dev in (rig.focus["L"], rig.platform, rig.manipulator):
        assert isinstance(dev, Warnings)
        assert dev.warning_flags() == ()
    assert rig.cams["L"].delivering()
    for k in range(5):
        rig.focus["L"].move_to(10.0 * k)
        rig.platform.rotate_to((0.5 * k, 0.0))
        rig.manipulator.move_by((1.0, 0.0, 0.0))
        assert rig.manipulator.position_um() == tuple(rig.truth()["tube_tip_um"])
    assert [d.warning_flags() for d in (rig.focus["L"], rig.platform, rig.manipulator)] == [()] * 3


def test_knob_defaults() -> None:
    fault = StageFaultParams(after=0)
    assert (fault.lasts_s, fault.times, fault.flag) == (1.0, 1, "FS")
    assert SimFocusStageParams(camera="L").fault is None
    assert SimCameraParams(camera="L").fault is None
    assert SimPlatformParams().fault is None and SimManipulatorParams().fault is None


# ---------------------------------------------------------------------- focus stage, platform
def test_focus_stage_stalls_on_move_after_plus_one_and_moves_nothing() -> None:
    rig = build_rig(focus={"fault": {"after": 2, "lasts_s": 3.0}})
    stage = rig.focus["L"]
    stage.move_to(10.0)
    stage.move_to(20.0)
    assert stage.warning_flags() == ()
    before = _truth(rig)
    with pytest.raises(DeviceFault) as info:
        stage.move_to(30.0)
    assert type(info.value) is DeviceFault
    assert str(info.value) == "device 'focus_L': move_to(30.0): stalled: warning flag FS (simulated fault)"
    assert stage.position_um() == 20.0 and _truth(rig) == before
    assert stage.warning_flags() == ("FS",)
    rig.clock.advance(2.99)
    with pytest.raises(DeviceFault, match="stalled: warning flag FS"):  # refused while it lasts
        stage.move_to(-5.0)
    assert stage.position_um() == 20.0 and _truth(rig) == before
    assert stage.warning_flags() == ("FS",)
    assert rig.focus["R"].warning_flags() == ()  # a knob per device: R has its own count
    rig.clock.advance(0.02)
    assert stage.warning_flags() == ()
    stage.move_to(30.0)
    assert stage.position_um() == 30.0
    for k in range(10):  # times = 1: it never comes back
        stage.move_to(float(k))
    assert stage.warning_flags() == ()


def test_platform_stalls_with_its_flag_and_comes_back_times_times() -> None:
    rig = build_rig(platform={"fault": {"after": 1, "lasts_s": 0.5, "times": 2, "flag": "WS"}})
    plat = rig.platform
    trips = []
    for k in range(8):
        before = _truth(rig)
        try:
            plat.rotate_to((float(k + 1), 0.0))
        except DeviceFault as exc:
            assert "stalled: warning flag WS (simulated fault)" in str(exc)
            assert _truth(rig) == before and plat.angles_deg() == tuple(rig.truth()["platform_angles_deg"])
            assert plat.warning_flags() == ("WS",)
            trips.append(k)
            rig.clock.advance(0.5)
            assert plat.warning_flags() == ()
    # moves 1 and 3 (counting from 0) trip: after 1 successful move, then 1 more after clearing
    assert trips == [1, 3]
    assert plat.angles_deg() == (8.0, 0.0)


def test_limit_errors_do_not_count_and_do_not_trip() -> None:
    rig = build_rig(focus={"fault": {"after": 1}})
    stage = rig.focus["L"]
    with pytest.raises(LimitError):
        stage.move_to(1e6)
    stage.move_to(5.0)  # the first successful move
    with pytest.raises(DeviceFault, match="stalled"):
        stage.move_to(6.0)


def test_after_zero_trips_on_the_first_command() -> None:
    rig = build_rig(focus={"fault": {"after": 0, "times": 2}})
    stage = rig.focus["L"]
    for _ in range(2):
        with pytest.raises(DeviceFault, match="stalled"):
            stage.move_to(1.0)
        rig.clock.advance(1.0)
    stage.move_to(1.0)
    assert stage.position_um() == 1.0


# ---------------------------------------------------------------------- manipulator
def test_manipulator_knock_offsets_the_reading_not_the_tip() -> None:
    rig = build_rig(manipulator={"fault": {"after": 1, "lasts_s": 2.0, "offset_um": (5.0, -3.0, 2.0)}})
    man = rig.manipulator
    x, y, z = man.position_um()
    man.move_to((x + 10.0, y, z))  # move 1: nothing
    assert man.position_um() == pytest.approx((x + 10.0, y, z))
    man.move_to((x + 20.0, y, z))  # move 2 completes, then the knock
    assert tuple(rig.truth()["tube_tip_um"]) == pytest.approx((x + 20.0, y, z))
    assert man.position_um() == pytest.approx((x + 25.0, y - 3.0, z + 2.0))
    assert man.warning_flags() == ()
    man.move_by((1.0, 0.0, 0.0))  # moves go on while knocked, from where the tip is
    assert tuple(rig.truth()["tube_tip_um"]) == pytest.approx((x + 21.0, y, z))
    assert man.position_um() == pytest.approx((x + 26.0, y - 3.0, z + 2.0))
    rig.clock.advance(2.0)
    assert man.position_um() == pytest.approx((x + 21.0, y, z))
    for _ in range(5):  # times = 1
        man.move_by((0.0, 1.0, 0.0))
        assert man.position_um() == tuple(rig.truth()["tube_tip_um"])
    assert man.warning_flags() == ()


def test_manipulator_knocks_again_after_clearing() -> None:
    rig = build_rig(manipulator={"fault": {"after": 2, "times": 2, "offset_um": (0.0, 0.0, 7.0)}})
    man = rig.manipulator
    knocked = []
    for k in range(9):
        man.move_by((1.0, 0.0, 0.0))
        if man.position_um() != tuple(rig.truth()["tube_tip_um"]):
            knocked.append(k)
            man.move_by((1.0, 0.0, 0.0))  # a move while knocked does not count
            rig.clock.advance(1.0)
    assert knocked == [2, 5]


# ---------------------------------------------------------------------- camera
def test_camera_delivers_no_frame_and_uses_no_frame_number() -> None:
    faulted = build_rig(SMALL, camera={"fault": {"after": 2, "lasts_s": 0.25}})
    plain = build_rig(SMALL)
    cam, ref = faulted.cams["L"], plain.cams["L"]
    for _ in range(2):
        assert cam.grab().image.tobytes() == ref.grab().image.tobytes()
    assert cam.delivering()
    for _ in range(3):
        with pytest.raises(DeviceFault) as info:
            cam.grab()
        assert type(info.value) is DeviceFault
        assert str(info.value) == "device 'cam_L': grab: no frame delivered (simulated fault)"
        assert not cam.delivering()
        assert faulted.truth()["cameras"]["L"]["frames"] == 2
    faulted.cams["R"].grab()  # the other camera has its own knob and count
    faulted.clock.advance(0.25)
    assert cam.delivering()
    frame, want = cam.grab(), ref.grab()
    assert frame.meta["sequence"] == want.meta["sequence"] == 2
    assert np.array_equal(frame.image, want.image) and frame.image.dtype == want.image.dtype
    assert frame.image.tobytes() != cam.grab().image.tobytes()  # noise: frames do differ


def test_camera_fault_times() -> None:
    rig = build_rig(SMALL, camera={"fault": {"after": 0, "lasts_s": 0.1, "times": 3}})
    cam = rig.cams["L"]
    outcomes = []
    for _ in range(10):
        try:
            cam.grab()
            outcomes.append("ok")
        except DeviceFault:
            outcomes.append("fault")
            rig.clock.advance(0.1)
    assert outcomes == ["fault", "fault", "fault"] + ["ok"] * 7
    assert rig.truth()["cameras"]["L"]["frames"] == 7


# ---------------------------------------------------------------------- the knob's values
@dataclass(frozen=True)
class BadKnob:
    id: str
    model: type[BaseModel]
    data: dict[str, Any]
    message: str


BAD = [
    BadKnob("negative-after", SimCameraParams, {"camera": "L", "fault": {"after": -1}}, "after"),
    BadKnob("missing-after", SimCameraParams, {"camera": "L", "fault": {}}, "after"),
    BadKnob(
        "lasts-zero", SimFocusStageParams, {"camera": "L", "fault": {"after": 0, "lasts_s": 0}}, "lasts_s"
    ),
    BadKnob("lasts-negative", SimPlatformParams, {"fault": {"after": 0, "lasts_s": -1.0}}, "lasts_s"),
    BadKnob("lasts-inf", SimPlatformParams, {"fault": {"after": 0, "lasts_s": float("inf")}}, "lasts_s"),
    BadKnob("times-zero", SimPlatformParams, {"fault": {"after": 0, "times": 0}}, "times"),
    BadKnob(
        "flag-lowercase", SimFocusStageParams, {"camera": "L", "fault": {"after": 0, "flag": "fs"}}, "flag"
    ),
    BadKnob("flag-3-letters", SimPlatformParams, {"fault": {"after": 0, "flag": "FSS"}}, "flag"),
    BadKnob("flag-digit", SimPlatformParams, {"fault": {"after": 0, "flag": "F1"}}, "flag"),
    BadKnob("offset-missing", SimManipulatorParams, {"fault": {"after": 0}}, "offset_um"),
    BadKnob(
        "offset-short", SimManipulatorParams, {"fault": {"after": 0, "offset_um": [1.0, 2.0]}}, "offset_um"
    ),
    BadKnob(
        "offset-nan",
        SimManipulatorParams,
        {"fault": {"after": 0, "offset_um": [0.0, float("nan"), 0]}},
        "offset_um",
    ),
    BadKnob("extra-key", SimCameraParams, {"camera": "L", "fault": {"after": 0, "when": 3}}, "when"),
    BadKnob(
        "flag-on-a-camera", SimCameraParams, {"camera": "L", "fault": {"after": 0, "flag": "FS"}}, "flag"
    ),
    BadKnob(
        "offset-on-a-stage",
        SimFocusStageParams,
        {"camera": "L", "fault": {"after": 0, "offset_um": [0, 0, 1]}},
        "offset_um",
    ),
    BadKnob("not-a-mapping", SimPlatformParams, {"fault": 3}, "fault"),
]


@pytest.mark.parametrize("case", BAD, ids=[c.id for c in BAD])
def test_bad_knobs_are_refused(case: BadKnob) -> None:
    with pytest.raises(ValidationError, match=case.message):
        validate_strict(case.model, case.data)


def test_a_knob_as_a_recipe_gives_it() -> None:
    params = validate_strict(
        SimManipulatorParams, {"fault": {"after": 4, "lasts_s": 2, "times": 3, "offset_um": [1, 0, -2]}}
    )
    assert params.fault == ManipulatorFaultParams(after=4, lasts_s=2.0, times=3, offset_um=(1.0, 0.0, -2.0))
    stage = validate_strict(SimPlatformParams, {"fault": {"after": 0, "flag": "FE"}})
    assert stage.fault == StageFaultParams(after=0, flag="FE")
    assert validate_strict(SimCameraParams, {"camera": "L", "fault": {"after": 1}}).fault == FaultParams(
        after=1
    )


@pytest.mark.parametrize("model", [FaultParams, StageFaultParams, ManipulatorFaultParams])
def test_every_knob_field_has_a_description(model: type[BaseModel]) -> None:
    assert model.__doc__
    assert all(f.description for f in model.model_fields.values())
