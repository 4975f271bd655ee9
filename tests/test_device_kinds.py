"""The table of device kinds (``engine/_core/kinds.py``) against the Protocols and the simulated
devices: each kind reads, limits and moves a device of its kind; the matching order makes a
manipulator a manipulator although it has a focus stage's methods too; a recipe's device type
has the kind its devices have; and a step gets, for each moving kind, a proxy that tells the
run every move in the record's form."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel

from microalign.devices.sim.plugins import SimBench, SimCamera, SimFocusStage, SimManipulator, SimPlatform
from microalign.engine._core.clock import FakeClock
from microalign.engine._core.context import DeviceContext, StepContext, StepLogger
from microalign.engine._core.errors import LimitError
from microalign.engine._core.events import StepInfo
from microalign.engine._core.kinds import (
    CAMERA,
    FOCUS_STAGE,
    KINDS,
    MANIPULATOR,
    MOVING,
    MovingKind,
    kind_of,
    moving_kind_of,
    moving_kind_of_type,
)
from microalign.engine._core.registry import DeviceType
from microalign.engine.protocols import Camera, FocusStage, Frame, GroundTruth

NAMES = {"camera": "cam_L", "focus_stage": "focus_L", "manipulator": "manip", "platform": "platform"}
"""The simulated device of each kind, by its name in :func:`sim`."""


@pytest.fixture
def sim(tmp_path: Path) -> dict[str, object]:
    """A simulated bench and one device of each kind, built and opened as the engine does."""
    devices: dict[str, object] = {}
    clock = FakeClock()
    for name, cls, params in (
        ("bench", SimBench, {}),
        ("cam_L", SimCamera, {"camera": "L"}),
        ("focus_L", SimFocusStage, {"camera": "L"}),
        ("manip", SimManipulator, {}),
        ("platform", SimPlatform, {}),
    ):
        dev = cls(cls.device_type.params(**params), DeviceContext(name, devices, clock, tmp_path))
        dev.open()
        devices[name] = dev
    return devices


def by_name(kind: MovingKind) -> str:
    return kind.name


def test_the_record_names_every_kind_once() -> None:
    assert [k.name for k in KINDS] == ["camera", "manipulator", "platform", "focus_stage"]
    assert len({k.protocol for k in KINDS}) == len(KINDS)


def test_a_manipulator_is_a_manipulator_though_it_has_a_focus_stages_methods(sim: dict[str, object]) -> None:
    manipulator = sim["manip"]
    assert isinstance(manipulator, FocusStage)  # the Protocols overlap: only the order tells them apart
    assert kind_of(manipulator) is MANIPULATOR
    assert moving_kind_of(manipulator) is MANIPULATOR


def test_each_simulated_device_has_its_kind_and_the_ground_truth_none(sim: dict[str, object]) -> None:
    for name, device in NAMES.items():
        kind = kind_of(sim[device])
        assert kind is not None and kind.name == name, device
    assert moving_kind_of(sim["cam_L"]) is None
    assert kind_of(sim["bench"]) is None and moving_kind_of(sim["bench"]) is None


@pytest.mark.parametrize("kind", MOVING, ids=by_name)
def test_each_kind_reads_limits_and_moves_a_device_of_its_kind(
    sim: dict[str, object], kind: MovingKind
) -> None:
    dev = sim[NAMES[kind.name]]
    here = kind.position(dev)
    assert len(here) == len(kind.axes)
    assert all(isinstance(v, float) for v in here)
    ranges = kind.ranges(kind.limits(dev))
    assert len(ranges) == len(kind.axes)
    assert all(low < high for low, high in ranges)
    assert kind.outside(here, ranges) is None
    # inside the limits, away from here, and a different fraction of the range on each axis
    target = tuple(
        round(low + (high - low) * (i + 1) / (len(ranges) + 2), 1) for i, (low, high) in enumerate(ranges)
    )
    recorded = json.loads(json.dumps(kind.recorded(target)))  # as the record holds it
    assert isinstance(recorded, float if len(kind.axes) == 1 else list)
    kind.move_to(dev, kind.from_record(recorded))
    assert kind.position(dev) == pytest.approx(target, abs=0.05)


@pytest.mark.parametrize("kind", MOVING, ids=by_name)
def test_each_kind_names_the_axis_its_device_refuses_to_move_past(
    sim: dict[str, object], kind: MovingKind
) -> None:
    dev = sim[NAMES[kind.name]]
    here = kind.position(dev)
    ranges = kind.ranges(kind.limits(dev))
    for i, axis in enumerate(kind.axes):
        low, high = ranges[i]
        beyond = tuple(high + 1 if j == i else v for j, v in enumerate(here))
        assert kind.outside(beyond, ranges) == (axis, high + 1, low, high)
        with pytest.raises(LimitError):  # the device itself agrees: nothing moves
            kind.move_to(dev, beyond)
        assert kind.position(dev) == here


def test_a_device_type_has_the_kind_its_devices_have(registry: Any, sim: dict[str, object]) -> None:
    for use, device in (("sim.bench", "bench"), *((f"sim.{k}", d) for k, d in NAMES.items())):
        assert moving_kind_of_type(registry.devices[use]) is moving_kind_of(sim[device]), use


class FocusingCamera:
    """A camera with a motorised focus: a Camera and a FocusStage at once."""

    def __init__(self) -> None:
        self.at = 12.5

    def open(self) -> None: ...
    def stop(self) -> None: ...
    def close(self) -> None: ...

    def image_size_px(self) -> tuple[int, int]:
        return (4, 3)

    def grab(self) -> Frame:
        raise NotImplementedError

    def move_to(self, position_um: float) -> None:
        self.at = position_um

    def position_um(self) -> float:
        return self.at

    def limits_um(self) -> tuple[float, float]:
        return (0.0, 100.0)


def test_a_camera_that_focuses_is_a_camera_to_the_record_and_a_focus_stage_to_its_motion() -> None:
    dev = FocusingCamera()
    assert isinstance(dev, Camera) and isinstance(dev, FocusStage)
    assert kind_of(dev) is CAMERA
    assert moving_kind_of(dev) is FOCUS_STAGE
    assert moving_kind_of_type(DeviceType("fake.focusing", FocusingCamera, BaseModel, "")) is FOCUS_STAGE
    assert FOCUS_STAGE.position(dev) == (12.5,)
    ranges = FOCUS_STAGE.ranges(FOCUS_STAGE.limits(dev))
    assert FOCUS_STAGE.outside((120.0,), ranges) == ("position", 120.0, 0.0, 100.0)


class FocusingWorld(FocusingCamera):
    """A simulated world that focuses too: it knows the truth."""

    def truth(self) -> dict[str, Any]:
        return {}


def test_the_ground_truth_has_no_kind_whatever_else_it_has() -> None:
    dev = FocusingWorld()
    assert isinstance(dev, GroundTruth) and isinstance(dev, FocusStage)
    assert kind_of(dev) is None and moving_kind_of(dev) is None
    assert moving_kind_of_type(DeviceType("fake.world", FocusingWorld, BaseModel, "")) is None


@pytest.mark.parametrize("kind", MOVING, ids=by_name)
def test_a_step_moving_a_device_of_each_kind_tells_the_run_the_target_as_recorded(
    sim: dict[str, object], kind: MovingKind, tmp_path: Path
) -> None:
    told: list[tuple[str, str, Any]] = []
    ctx = StepContext(
        StepInfo("move", "toy.move", 0),
        sim,
        FakeClock(),
        StepLogger(lambda v: None),
        tmp_path,
        on_move=lambda device, command, target: told.append((device, command, target)),
    )
    name = NAMES[kind.name]
    dev = ctx.device(name, kind.protocol)
    assert dev is not sim[name]  # a proxy...
    assert moving_kind_of(dev) is kind  # ...of the same kind, reading the same position
    assert kind.position(dev) == kind.position(sim[name])
    target = tuple(round((low + high) / 2 + 1, 1) for low, high in kind.ranges(kind.limits(dev)))
    kind.move_to(dev, target)
    assert [(device, what) for device, _, what in told] == [(name, kind.recorded(target))]
