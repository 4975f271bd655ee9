"""The run record through real CLI runs with the Rerun recorder on: however the run ends,
``rerun rrd verify`` accepts run.rrd and events.jsonl ends with the final status."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from support import assert_verifies, cli_env, ctrl_c_twice, eventually, run_cli

RECIPE = """
    name: recorded
    devices:
      stage: {{use: toy.stage}}
      cam: {{use: toy.camera, with: {{stage: stage}}}}
    steps:
      - {{id: mv, use: toy.move, with: {{stage: stage, position_um: 7}}}}
      - {{id: shot, use: grab, with: {{camera: cam}}}}
      - {{id: end, use: toy.fail, with: {{how: {how}, seconds: 60}}}}
"""


def recipe(tmp_path: Path, how: str) -> Path:
    path = tmp_path / f"{how}.yaml"
    path.write_text(textwrap.dedent(RECIPE.format(how=how)))
    return path


def last_event(run_dir: Path) -> dict:
    return json.loads((run_dir / "events.jsonl").read_text().splitlines()[-1])


@pytest.mark.parametrize(("how", "status"), [("measurement", "failed"), ("crash", "failed")])
def test_failed_runs_leave_a_complete_record(tmp_path, rerun_env, how, status) -> None:
    res = run_cli(
        "run",
        str(recipe(tmp_path, how)),
        "--dry-run",
        "--json",
        "--logs",
        str(tmp_path / "logs"),
        HOME=rerun_env["HOME"],
    )
    assert res.returncode == 1 and "Traceback" not in res.stderr
    run_dir = Path(res.json()["run_dir"])
    assert res.json()["status"] == status
    assert last_event(run_dir)["status"] == status
    assert json.loads((run_dir / "summary.json").read_text())["steps"]["shot"]["width_px"] == 32
    assert_verifies(rerun_env, run_dir / "run.rrd")


def test_sigint_leaves_a_complete_record(tmp_path, rerun_env) -> None:
    logs = tmp_path / "logs"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "microalign.engine",
            "run",
            str(recipe(tmp_path, "sleep")),
            "--dry-run",
            "--json",
            "--logs",
            str(logs),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=cli_env(HOME=rerun_env["HOME"]),
    )
    in_end = eventually(
        lambda: next(
            (p.parent for p in logs.glob("*/events.jsonl") if '"step":"end"' in p.read_text()), None
        ),
        what="the run to reach its step 'end' (in its events.jsonl)",
        alive=proc,
    )
    ctrl_c_twice(proc, in_end)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    run_dir = Path(json.loads(out)["run_dir"])
    assert last_event(run_dir)["status"] == "aborted"
    assert_verifies(rerun_env, run_dir / "run.rrd")
