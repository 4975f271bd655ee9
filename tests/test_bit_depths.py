"""Cameras of 10, 12 and 16 bits: frames are measured against the camera's own full scale.

A 12-bit camera delivers uint16 frames whose white is 4095: read as 16-bit data, every contrast
is 16 times too small and the detectors, whose thresholds are fractions of full scale, see
nothing (the sphere's silhouette: "only 0 of 705 rays crossed a clear edge").
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from support import run_cli

from microalign.plugins.steps.select import full_scale


@pytest.mark.parametrize("bits", [10, 12, 14])
def test_a_deep_frame_is_scaled_by_its_cameras_bit_depth(bits: int) -> None:
    white = 2**bits - 1
    frame = np.array([[0, white // 2, white]], dtype=np.uint16)
    scaled = full_scale(frame, bits)
    assert scaled.dtype == np.float32
    assert scaled[0, 0] == 0.0 and scaled[0, 2] == pytest.approx(1.0)
    assert scaled[0, 1] == pytest.approx(0.5, abs=1e-3)


@pytest.mark.parametrize(
    ("frame", "bits"),
    [
        (np.zeros((2, 2), np.uint8), 8),
        (np.zeros((2, 2), np.uint16), 16),
        (np.zeros((2, 2), np.uint16), None),
        (np.zeros((2, 2), np.uint16), True),
        (np.zeros((2, 2), np.uint16), "12"),
        (np.zeros((2, 2), np.float32), 12),
    ],
    ids=["8-bit", "16-bit", "unknown", "bool", "text", "float"],
)
def test_other_frames_are_left_to_their_type(frame: np.ndarray, bits: object) -> None:
    assert full_scale(frame, bits) is frame


@pytest.mark.parametrize("bits", [10, 12])
def test_the_hole_is_measured_with_a_deep_sensor(tmp_path, bits: int) -> None:
    out = run_cli(
        "run",
        "measure_hole",
        "--dry-run",
        "--json",
        "--no-rrd",
        "--logs",
        str(tmp_path),
        "--set",
        f"devices.bench.with.sensor.bit_depth={bits}",
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    result = out.json()
    truth = np.asarray(result["truth"]["hole_vector_initial"], float)
    measured = np.asarray(result["outputs"]["hole_vector"], float)
    error = np.degrees(np.arctan2(np.linalg.norm(np.cross(truth, measured)), truth @ measured))
    assert error < 0.02
    frames = (Path(result["run_dir"]) / "frames" / "frames.jsonl").read_text().splitlines()
    assert frames and all(json.loads(line)["meta"]["bit_depth"] == bits for line in frames)
