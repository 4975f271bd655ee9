"""Running recipes on the toy plugin: order, when, repeat, failures, timeouts, signals, records."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from support import cli_env, ctrl_c_twice, eventually
from toy_plugin import journal_lines

from microalign.engine import FakeClock
from microalign.engine._core.observers import Observers
from microalign.engine._recipe.load import load_recipe
from microalign.engine._run.runner import Runner
from microalign.engine.testing import NO_RECORDING


def write(tmp_path: Path, text: str, name: str = "r.yaml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def run(tmp_path: Path, plugins, text: str, *sets: str, dry_run: bool = True, clock: FakeClock | None = None):
    """Run ``text`` in-process on a FakeClock (a step's wait and its timeout cost no time)."""
    path = write(tmp_path, text)
    compiled = load_recipe(path, plugins.registry, sets)
    runner = Runner(
        compiled,
        Observers(plugins.pm),
        dry_run=dry_run,
        logs_dir=tmp_path / "logs",
        clock=clock or FakeClock(),
        options=NO_RECORDING,
        recipe_dir=tmp_path,
    )
    return runner.run()


def events(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]


LOOP = """
    name: loop
    vars: {start: 1.0, step: 2.0}
    devices:
      stage: {use: toy.stage, with: {journal: JOURNAL}}
    steps:
      - id: first
        use: toy.add
        with: {a: "${vars.start}"}
      - id: climb
        repeat:
          max: 10
          until: ${mv.position_um >= 6}
          steps:
            - id: nxt
              use: toy.add
              with: {a: "${vars.step}", b: "${first.sum}"}
              when: ${vars.step > 0}
            - id: mv
              use: toy.move
              with: {stage: stage, position_um: "${nxt.sum * climb_count.sum}"}
            - id: climb_count
              use: toy.add
              with: {a: 1}
      - id: done
        use: toy.add
        with: {a: "${climb.iterations}", b: "${mv.position_um}"}
    outputs:
      iterations: ${climb.iterations}
      converged: ${climb.converged}
      position_um: ${mv.position_um}
"""


def test_forward_reference_inside_a_loop_is_refused(tmp_path, plugins) -> None:
    path = write(tmp_path, LOOP.replace("JOURNAL", str(tmp_path / "j")))
    with pytest.raises(Exception, match=r"r\.yaml:21:58: step 'climb_count' runs later"):
        load_recipe(path, plugins.registry)


def test_closed_loop_runs_until_its_condition(tmp_path, plugins) -> None:
    text = LOOP.replace("JOURNAL", str(tmp_path / "j")).replace(
        "${nxt.sum * climb_count.sum}", "${nxt.sum * vars.step}"
    )
    # iteration k moves to (step + start) * step = 6 at once: converges after one iteration
    result = run(tmp_path, plugins, text)
    assert result.status == "succeeded"
    assert result.summary["outputs"] == {"iterations": 1, "converged": True, "position_um": 6.0}
    result = run(tmp_path, plugins, text, "vars.step=-1")  # when: false, nxt skipped: no value
    assert result.status == "failed"
    assert result.summary["error"]["message"].startswith(str(tmp_path / "r.yaml") + ":21:46:")
    assert "${nxt.sum} has no value: step 'nxt' skipped" in result.summary["error"]["message"]


def test_max_iterations_reported_and_devices_stopped(tmp_path, plugins) -> None:
    journal = tmp_path / "j"
    text = LOOP.replace("JOURNAL", str(journal)).replace("${nxt.sum * climb_count.sum}", "${nxt.sum}")
    result = run(tmp_path, plugins, text, "vars.step=1", "steps.climb.repeat.max=3")
    assert result.status == "succeeded"
    assert result.summary["outputs"] == {"iterations": 3, "converged": False, "position_um": 2.0}
    warnings = [e for e in events(result.run_dir) if e["event"] == "warning"]
    assert "reached max=3 without its 'until' holding" in warnings[0]["message"]
    assert journal_lines(journal) == ["stage open", *["stage move 2.0"] * 3, "stage stop", "stage close"]


@pytest.mark.parametrize(
    ("how", "status", "message"),
    [
        ("measurement", "failed", "step 'boom' (toy.fail): the circle fit is degenerate: 2 points"),
        (
            "crash",
            "failed",
            "step 'boom' (toy.fail): internal error in plugin 'toy_plugin': ZeroDivisionError: division by zero",
        ),
        ("wrong_outputs", "failed", "step 'boom' (toy.fail): plugin error"),
    ],
)
def test_a_failing_step_fails_the_run_and_keeps_the_record(tmp_path, plugins, how, status, message) -> None:
    journal = tmp_path / "j"
    text = f"""
        name: fails
        devices:
          stage: {{use: toy.stage, with: {{journal: {journal}}}}}
        steps:
          - id: before
            use: toy.move
            with: {{stage: stage, position_um: 1}}
          - id: boom
            use: toy.fail
            with: {{how: {how}}}
          - id: after
            use: toy.add
            with: {{a: 1}}
        outputs:
          pos: ${{before.position_um}}
    """
    result = run(tmp_path, plugins, text)
    s = result.summary
    assert result.status == s["status"] == status
    if how == "wrong_outputs":
        assert "returned AddOutputs, not its Outputs model FailOutputs" in s["error"]["message"]
    else:
        assert s["error"]["message"] == message
    assert s["outputs"] == {"pos": 1.0} and "after" not in s["steps"]
    assert journal_lines(journal) == ["stage open", "stage move 1.0", "stage stop", "stage close"]
    ev = events(result.run_dir)
    assert ev[-1] == {**ev[-1], "event": "run_finished", "status": status}
    failed = next(e for e in ev if e["event"] == "step_finished" and e["step"] == "boom")
    assert failed["status"] == "failed" and "Traceback" in failed["traceback"]
    assert json.loads((result.run_dir / "summary.json").read_text())["status"] == status
    assert "steps:" in (result.run_dir / "recipe.resolved.yaml").read_text()


def test_timeout(tmp_path, plugins) -> None:
    text = """
        name: slow
        steps:
          - id: nap
            use: toy.fail
            with: {how: sleep, seconds: 5}
            timeout_s: 0.2
    """
    clock = FakeClock()
    result = run(tmp_path, plugins, text, clock=clock)
    assert 0.2 < clock.monotonic() < 0.2 + 0.02  # stopped at the first safe point past the deadline
    assert result.status == "failed"
    assert result.summary["error"]["message"] == "step 'nap' ran over its timeout_s=0.2"
    assert [e["status"] for e in events(result.run_dir) if e["event"] == "step_finished"] == ["timeout"]


def test_dry_run_needs_fakes_for_real_devices(tmp_path, plugins) -> None:
    text = """
        name: hw
        devices:
          motor: {use: toy.hardware, with: {port: /dev/ttyNONE}}
        steps:
          - {id: a, use: toy.add, with: {a: 1}}
    """
    result = run(tmp_path, plugins, text)
    assert result.status == "failed"
    assert result.summary["error"]["message"] == (
        "cannot dry-run: device(s) 'motor' have no 'fake:' and are not simulated"
    )
    result = run(tmp_path, plugins, text, dry_run=False)
    assert result.summary["error"]["message"] == (
        "device 'motor': open: OSError: no hardware at /dev/ttyNONE"
    )
    faked = text.replace("/dev/ttyNONE}}", "/dev/ttyNONE}, fake: {use: toy.stage}}")
    assert run(tmp_path, plugins, faked).status == "succeeded"


def test_devices_open_after_the_devices_they_name(tmp_path, plugins) -> None:
    journal = tmp_path / "j"
    text = f"""
        name: order
        devices:
          cam: {{use: toy.camera, with: {{stage: base}}}}
          base: {{use: toy.stage, with: {{journal: {journal}}}}}
        steps:
          - {{id: a, use: toy.move, with: {{stage: base, position_um: 3}}}}
    """
    assert run(tmp_path, plugins, text).status == "succeeded"
    assert journal_lines(journal)[0] == "base open"


def test_sigint_aborts_with_devices_stopped_and_record_closed(tmp_path) -> None:
    journal = tmp_path / "j"
    path = write(
        tmp_path,
        f"""
        name: interrupted
        devices:
          stage: {{use: toy.stage, with: {{journal: {journal}}}}}
        steps:
          - {{id: mv, use: toy.move, with: {{stage: stage, position_um: 2}}}}
          - {{id: nap, use: toy.fail, with: {{how: sleep, seconds: 60}}}}
    """,
    )
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "microalign.engine",
            "run",
            str(path),
            "--dry-run",
            "--json",
            "--no-rrd",
            "--logs",
            str(tmp_path / "logs"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=cli_env(),
    )

    # past the move (the toy stage's move is instant: a journal line) and into the long step
    # after it: its step_started event is the sign (the journal's "stage move 2.0" comes first)
    def in_nap() -> Path | None:
        for record in (tmp_path / "logs").glob("*/events.jsonl"):
            lines = record.read_text().splitlines()
            if any('"event":"step_started"' in line and '"step":"nap"' in line for line in lines):
                return record.parent
        return None

    run_dir = eventually(
        in_nap, timeout_s=30, what="the run to start its step 'nap' after the move", alive=proc
    )
    assert "stage move 2.0" in journal_lines(journal)
    ctrl_c_twice(proc, run_dir)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert "Traceback" not in out + err
    result = json.loads(out)
    assert result["status"] == "aborted"
    assert journal_lines(journal)[-2:] == ["stage stop", "stage close"]
    run_dir = Path(result["run_dir"])
    last = json.loads((run_dir / "events.jsonl").read_text().splitlines()[-1])
    assert last["event"] == "run_finished" and last["status"] == "aborted"


def test_observer_failure_is_contained(tmp_path, plugins) -> None:
    class Broken:
        from microalign.engine.hookspecs import hookimpl

        @hookimpl
        def microalign_step_finished(self, step):
            raise RuntimeError("observer bug")

    seen: list[str] = []
    plugins.pm.register(Broken(), name="broken-observer")
    try:
        path = write(
            tmp_path,
            "name: o\nsteps:\n  - {id: a, use: toy.add, with: {a: 1}}\n  - {id: b, use: toy.add, with: {a: 2}}\n",
        )
        compiled = load_recipe(path, plugins.registry)
        obs = Observers(plugins.pm, on_error=seen.append)
        result = Runner(compiled, obs, dry_run=True, logs_dir=tmp_path / "logs", options=NO_RECORDING).run()
    finally:
        plugins.pm.unregister(name="broken-observer")
    assert result.status == "succeeded"
    assert seen == [
        "observer 'broken-observer' failed in microalign_step_finished (RuntimeError: observer bug); "
        "it is detached for the rest of the run"
    ]


def test_steps_cannot_reach_the_ground_truth(tmp_path) -> None:
    from microalign.devices.sim.plugins import SimBench
    from microalign.engine._core.clock import FakeClock
    from microalign.engine._core.context import DeviceContext, StepContext, StepLogger
    from microalign.engine._core.errors import MicroalignError
    from microalign.engine._core.events import StepInfo
    from microalign.engine.protocols import GroundTruth

    devices: dict[str, object] = {}
    bench = SimBench(SimBench.device_type.params(), DeviceContext("bench", devices, FakeClock(), tmp_path))
    devices["bench"] = bench
    assert isinstance(bench, GroundTruth)
    ctx = StepContext(
        StepInfo("peek", "toy.add", 0), devices, FakeClock(), StepLogger(lambda v: None), tmp_path
    )
    with pytest.raises(MicroalignError, match="device 'bench' holds the simulation's ground truth"):
        ctx.device("bench", object)


def test_outputs_that_are_lists_or_maps_of_references_are_filled_in(tmp_path: Path, plugins) -> None:
    text = """
    name: nested outputs
    vars: {a: 2.0}
    steps:
      - {id: s, use: toy.add, with: {a: "${vars.a}", b: 1}}
      - {id: t, use: toy.add, with: {a: "${s.sum}", b: 1}}
    outputs:
      sums: ["${s.sum}", "${t.sum}", 7]
      both: {first: "${s.sum}", label: "${t.sum} um", deeper: [{n: "${t.sum * 2}"}]}
      one: ${t.sum}
    """
    result = run(tmp_path, plugins, text)
    assert result.status == "succeeded"
    expected = {
        "sums": [3.0, 4.0, 7],
        "both": {"first": 3.0, "label": "4 um", "deeper": [{"n": 8.0}]},
        "one": 4.0,
    }
    assert result.summary["outputs"] == expected
    assert json.loads((result.run_dir / "summary.json").read_text())["outputs"] == expected
