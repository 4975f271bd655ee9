"""Steps used only by the benchmarks: a no-op and a ~1 ms focus measure on a 512x512 frame."""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from microalign.engine import StepContext, hookimpl, step

_FRAME = np.random.default_rng(0).integers(0, 255, (512, 512)).astype(np.float32)


class _M(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class NoParams(_M):
    pass


class NoOutputs(_M):
    pass


class MeasureOutputs(_M):
    value: float = Field(description="Tenengrad-like focus measure.")


@step("bench.noop", params=NoParams, outputs=NoOutputs)
def noop(ctx: StepContext, params: NoParams) -> NoOutputs:
    """Do nothing."""
    return NoOutputs()


def focus_measure(img: np.ndarray) -> float:
    gx = img[:, 2:] - img[:, :-2]
    gy = img[2:, :] - img[:-2, :]
    return float((gx[1:-1, :] ** 2).mean() + (gy[:, 1:-1] ** 2).mean())


@step("bench.measure", params=NoParams, outputs=MeasureOutputs)
def measure(ctx: StepContext, params: NoParams) -> MeasureOutputs:
    """A focus measure over a 512x512 frame (about 1 ms of real work)."""
    return MeasureOutputs(value=focus_measure(_FRAME))


@hookimpl
def microalign_register_steps(register) -> None:  # type: ignore[no-untyped-def]
    register(noop)
    register(measure)
