"""A plugin from outside the package, used by the engine's tests (loaded with -p toy_plugin or
MICROALIGN_PLUGINS=toy_plugin, with tests/plugins on PYTHONPATH).

Devices keep a journal file of what was done to them, so tests can check that every device was
stopped and closed however a run ended, even in another process.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

from microalign.engine import (
    DeviceContext,
    DeviceRef,
    MeasurementError,
    StepContext,
    device,
    hookimpl,
    step,
)
from microalign.engine.protocols import FocusStage, Frame


class _M(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class StageParams(_M):
    journal: str = Field("", description="File to append open/stop/close/move lines to.")
    limits_um: tuple[float, float] = Field((-100.0, 100.0), description="Travel limits (um).")


@device("toy.stage", params=StageParams, simulated=True)
class ToyStage:
    """A one-axis stage that only writes a journal."""

    def __init__(self, params: StageParams, ctx: DeviceContext) -> None:
        self.p = params
        self.name = ctx.name
        self.pos = 0.0

    def _note(self, text: str) -> None:
        if self.p.journal:
            with open(self.p.journal, "a", encoding="utf-8") as f:
                f.write(f"{self.name} {text}\n")

    def open(self) -> None:
        self._note("open")

    def stop(self) -> None:
        self._note("stop")

    def close(self) -> None:
        self._note("close")

    def move_to(self, position_um: float) -> None:
        self._note(f"move {position_um}")
        self.pos = position_um

    def position_um(self) -> float:
        return self.pos

    def limits_um(self) -> tuple[float, float]:
        return self.p.limits_um


class CameraParams(_M):
    stage: Annotated[str, DeviceRef(ToyStage)] = Field("stage", description="The stage it rides on.")
    width_px: int = Field(32, gt=0, description="Image width.")


@device("toy.camera", params=CameraParams, simulated=True)
class ToyCamera:
    """A camera whose image brightness is the stage position."""

    def __init__(self, params: CameraParams, ctx: DeviceContext) -> None:
        self.p = params
        self.stage = ctx.device(params.stage, ToyStage)

    def open(self) -> None: ...
    def stop(self) -> None: ...
    def close(self) -> None: ...

    def image_size_px(self) -> tuple[int, int]:
        return (self.p.width_px, 8)

    def grab(self) -> Frame:
        import numpy as np

        img = np.full((8, self.p.width_px), int(self.stage.pos) % 256, dtype=np.uint8)
        return Frame(img, time.time())


class RealOnlyParams(_M):
    port: str = Field(description="Serial port.")


@device("toy.hardware", params=RealOnlyParams)
class ToyHardware:
    """A device that is not simulated: dry runs need a fake for it."""

    def __init__(self, params: RealOnlyParams, ctx: DeviceContext) -> None:
        raise OSError(f"no hardware at {params.port}")

    def open(self) -> None: ...
    def stop(self) -> None: ...
    def close(self) -> None: ...


# ------------------------------------------------------------------ steps


class AddParams(_M):
    a: float = Field(description="First term.")
    b: float = Field(0.0, description="Second term.")


class AddOutputs(_M):
    sum: float = Field(description="a + b.")
    count: int = Field(description="How many times this step type ran in the process.")


_calls = {"add": 0}


@step("toy.add", params=AddParams, outputs=AddOutputs)
def add(ctx: StepContext, params: AddParams) -> AddOutputs:
    """Add two numbers."""
    _calls["add"] += 1
    ctx.log.scalar("sum", params.a + params.b)
    return AddOutputs(sum=params.a + params.b, count=_calls["add"])


class MoveParams(_M):
    stage: Annotated[str, DeviceRef(FocusStage)] = Field(description="Stage to move.")
    position_um: float = Field(description="Target position.")


class MoveOutputs(_M):
    position_um: float = Field(description="Position read back.")
    vector: tuple[float, float, float] = Field(description="A unit vector (for reference tests).")
    ok: bool = Field(description="Always true.")
    label: str = Field(description="The stage's name.")


@step("toy.move", params=MoveParams, outputs=MoveOutputs)
def move(ctx: StepContext, params: MoveParams) -> MoveOutputs:
    """Move a focus stage and read it back."""
    stage = ctx.device(params.stage, FocusStage)
    stage.move_to(params.position_um)
    ctx.log.vector("toy", (0.0, 0.0, 1.0))
    return MoveOutputs(position_um=stage.position_um(), vector=(0.0, 0.0, 1.0), ok=True, label=params.stage)


class FailParams(_M):
    how: str = Field(
        "measurement",
        pattern="^(measurement|crash|sleep|wrong_outputs)$",
        description="measurement error, crash (ZeroDivisionError), sleep (real time) or wrong outputs.",
    )
    seconds: float = Field(5.0, description="For 'sleep': how long to sleep.")


class FailOutputs(_M):
    never: bool = Field(description="Never produced.")


@step("toy.fail", params=FailParams, outputs=FailOutputs)
def fail(ctx: StepContext, params: FailParams) -> FailOutputs:
    """Fail in a chosen way."""
    if params.how == "measurement":
        raise MeasurementError("the circle fit is degenerate: 2 points")
    if params.how == "crash":
        return FailOutputs(never=bool(1 / 0))
    if params.how == "sleep":  # on the run's clock: a FakeClock'd run waits no wall time
        end = ctx.clock.monotonic() + params.seconds
        while ctx.clock.monotonic() < end:
            ctx.clock.sleep(0.01)
            ctx.check_cancelled()
        return FailOutputs(never=True)
    return AddOutputs(sum=0.0, count=0)  # type: ignore[return-value]


@hookimpl
def microalign_register_steps(register) -> None:  # type: ignore[no-untyped-def]
    register(add)
    register(move)
    register(fail)


@hookimpl
def microalign_register_devices(register) -> None:  # type: ignore[no-untyped-def]
    register(ToyStage)
    register(ToyCamera)
    register(ToyHardware)


def journal_lines(path: Path) -> list[str]:
    return path.read_text(encoding="utf-8").splitlines() if path.exists() else []
