"""A full disk: every device still gets stop() and close(), the run says why it stopped, and the
record ends whole (or says what it lacks, and ``repair`` restores it with the run's true status).

The faults are real: the run's logs folder is a small tmpfs (mounted in a private user and mount
namespace by ``unshare``, so no privilege is needed), filled by the run itself at several points:
before its first frame, during its focus search, and later in it, with the Rerun recording on
(whose writer shares the disk) and off. Writes that fail at once come from ``/dev/full``, which
answers every write with ENOSPC.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
from support import ROOT

from microalign.engine._core.errors import MicroalignError, RecordUnwritable
from microalign.engine._record.repair import repair_run
from microalign.engine._record.writer import RESERVE_NAME, RunRecord

MICROALIGN = Path(sys.executable).parent / "microalign"
FULL = r"No space left on device \(the disk is full: free some space\)"

RECIPE = """
name: fill_the_disk
devices:
  bench: {{use: sim.bench}}
  cam: {{use: sim.camera, with: {{camera: L}}}}
  focus: {{use: sim.focus_stage, with: {{camera: L}}}}
  probe_a: {{use: toy.stage, with: {{journal: {log}}}}}
  probe_b: {{use: toy.stage, with: {{journal: {log}}}}}
  probe_c: {{use: toy.stage, with: {{journal: {log}}}}}
steps:
  - {{id: sharp, use: focus, with: {{camera: cam, stage: focus, range_um: 30, max_frames: 8}}}}
  - id: survey
    repeat:
      max: 6
      until: "${{false}}"
      steps:
        - {{id: shot, use: grab, with: {{camera: cam}}}}
outputs:
  best_um: ${{sharp.best_um}}
"""

# In the namespace: mount the tmpfs, run, try repair while still full, copy the record out.
INNER = """
set -u
mount -t tmpfs -o size="$SIZE" none "$MNT" || exit 97
start=$(date +%s.%N)
"$MICROALIGN" -p toy_plugin run "$RECIPE" --dry-run --json $EXTRA --logs "$MNT/logs" > "$OUT/stdout" 2> "$OUT/stderr"
echo $? > "$OUT/rc"
echo "$start $(date +%s.%N)" > "$OUT/times"
run=$(ls -d "$MNT"/logs/*/ 2>/dev/null | head -1)
if [ -n "$run" ]; then
  "$MICROALIGN" repair "$run" > "$OUT/repair.stdout" 2> "$OUT/repair.stderr"
  echo $? > "$OUT/repair.rc"
  cp -a "$run" "$OUT/record"
fi
"""


def _namespaces_work() -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(
        ["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=64k none /mnt"],
        capture_output=True,
        check=False,
    )
    return probe.returncode == 0


@dataclass(frozen=True)
class Case:
    """One dry run on a tmpfs of ``size``, with or without the Rerun recording."""

    size: str
    rrd: bool

    @property
    def id(self) -> str:
        return self.size + ("-rrd" if self.rrd else "")


# With the recording on (the default), Rerun's file writer shares the disk and is often the first
# to find it full: at the first frame (2m: the record's 1 MiB reserve fits, and then one frame),
# in the focus search (6m), or in the survey (12m), where its writer stops returning (its flush
# times out: the hang once seen). Without it, the frames are (200k: no frame fits).
CASES = [Case("200k", False), Case("2m", True), Case("6m", True), Case("12m", True)]
RUN_TIMEOUT_S = 180


@pytest.fixture(scope="module")
def full_disk_runs(
    tmp_path_factory: pytest.TempPathFactory, rerun_env: dict[str, str]
) -> Callable[[Case], Path]:
    """The outputs of a case's dry run, made on first use (``-k 3m-rrd`` runs one)."""
    if not _namespaces_work():
        pytest.skip("unshare cannot mount a tmpfs here (no user namespaces)")
    base = tmp_path_factory.mktemp("diskfull")
    done: dict[Case, Path] = {}

    def run(case: Case) -> Path:
        if case not in done:
            done[case] = _run(base / case.id, case, rerun_env)
        return done[case]

    return run


def _run(out: Path, case: Case, rerun_env: dict[str, str]) -> Path:
    (out / "mnt").mkdir(parents=True)
    (out / "recipe.yaml").write_text(RECIPE.format(log=out / "probe.log"))
    env = rerun_env | {
        "PYTHONPATH": str(ROOT / "tests" / "plugins"),  # toy.stage: a journal of open, stop, close
        "SIZE": case.size,
        "MNT": str(out / "mnt"),
        "OUT": str(out),
        "RECIPE": str(out / "recipe.yaml"),
        "EXTRA": "" if case.rrd else "--no-rrd",
        "MICROALIGN": str(MICROALIGN),
    }
    env.pop("RUST_LOG", None)  # the recorder keeps Rerun's own logger quiet about the full disk
    try:
        subprocess.run(
            ["unshare", "-rm", "sh", "-c", INNER],
            env=env,
            stdin=subprocess.DEVNULL,
            check=True,
            timeout=RUN_TIMEOUT_S,
        )
    except subprocess.TimeoutExpired:  # say where it stood
        said = (out / "stderr").read_text() if (out / "stderr").exists() else "(no stderr)"
        pytest.fail(f"the run on a {case.id} disk did not end within {RUN_TIMEOUT_S} s; its stderr:\n{said}")
    return out


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
@pytest.mark.slow
def test_every_device_is_stopped_and_closed_on_a_full_disk(full_disk_runs, case: Case) -> None:
    notes = (full_disk_runs(case) / "probe.log").read_text().split("\n")[:-1]
    for name in ("probe_a", "probe_b", "probe_c"):
        assert [n.split()[1] for n in notes if n.split()[0] == name] == ["open", "stop", "close"], notes


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_the_run_says_the_disk_is_full_and_prints_its_result(full_disk_runs, case: Case) -> None:
    out = full_disk_runs(case)
    stderr = (out / "stderr").read_text()
    assert "Traceback" not in stderr and "internal error" not in stderr, stderr
    assert "\x1b[" not in stderr, stderr  # no coloured lines from Rerun's own logger
    assert (out / "rc").read_text().strip() == "1"
    result = json.loads((out / "stdout").read_text())  # the result, whole, under --json
    said = (result.get("error") or {}).get("message") or result.get("record_error") or ""
    assert "cannot write " in said and "No space left on device" in said, result
    assert result["status"] in ("failed", "succeeded")


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_the_record_ends_whole_with_the_runs_own_status(full_disk_runs, case: Case) -> None:
    out = full_disk_runs(case)
    record = out / "record"
    result = json.loads((out / "stdout").read_text())
    summary = json.loads((record / "summary.json").read_text())
    assert summary["status"] == result["status"]
    assert summary["error"] == result["error"]
    lines = (record / "events.jsonl").read_text().split("\n")
    assert lines[-1] == ""  # no torn line
    events = [json.loads(line) for line in lines[:-1]]
    assert events[-1]["event"] == "run_finished" and events[-1]["status"] == result["status"]
    closed = {e["device"] for e in events if e["event"] == "device_closed"}
    assert {"probe_a", "probe_b", "probe_c", "cam", "focus", "bench"} <= closed
    assert not (record / RESERVE_NAME).exists() and not (record / "summary.json.tmp").exists()
    # the frames that are indexed are on disk, whole
    index = record / "frames" / "frames.jsonl"
    for line in index.read_text().splitlines() if index.exists() else []:
        assert (record / "frames" / json.loads(line)["file"]).stat().st_size > 0
    # a record that ended is not a kill: repair, while the disk is still full, says so
    assert (out / "repair.rc").read_text().strip() == "1"
    assert f"the run ended ({result['status']}): nothing to repair" in (out / "repair.stderr").read_text()


@pytest.mark.parametrize("case", [c for c in CASES if c.rrd], ids=lambda c: c.id)
def test_the_recording_that_found_the_disk_full_is_named_and_the_process_ends(
    full_disk_runs, case: Case
) -> None:
    """Rerun's file writer stops at the first write that finds no room (its flush then fails,
    or never returns): the recording stops there, is named as unfinished, and the run ends."""
    out = full_disk_runs(case)
    rrd = Path(json.loads((out / "stdout").read_text())["run_dir"]) / "run.rrd"
    stderr = (out / "stderr").read_text()
    assert f"the recording {rrd} could not be finished (Rerun's file writer failed: " in stderr, stderr
    assert "the disk is full: free some space); the rest of the record does not depend on it" in stderr
    assert (out / "record" / "run.rrd").stat().st_size > 0  # what was written stays


def test_events_that_cannot_be_written_wait_and_are_named(tmp_path: Path) -> None:
    """``/dev/full`` refuses every write with ENOSPC: nothing raises, the failure names the file,
    and what was not written is counted."""
    (tmp_path / "events.jsonl").symlink_to("/dev/full")
    record = RunRecord(tmp_path)
    assert (tmp_path / RESERVE_NAME).stat().st_size > 0  # room kept for the end
    for i in range(5):
        record.event("step_started", step=f"s{i}")
    assert record.unwritten is not None and record.unwritten.filename == str(tmp_path / "events.jsonl")
    record.close()
    assert record.lost() == (
        f"5 event(s) not written to events.jsonl: cannot write {tmp_path / 'events.jsonl'}: "
        "No space left on device (the disk is full: free some space)"
    )
    assert not (tmp_path / RESERVE_NAME).exists()


def test_the_summary_takes_the_reserves_room(tmp_path: Path) -> None:
    """The first write of the summary fails (ENOSPC); with the reserve given up it is written."""
    record = RunRecord(tmp_path)
    (tmp_path / "summary.json.tmp").symlink_to("/dev/full")
    record.write_summary({"status": "succeeded"})
    assert json.loads((tmp_path / "summary.json").read_text()) == {"status": "succeeded"}
    assert not (tmp_path / RESERVE_NAME).exists()
    # with no reserve left, a second failure is a RecordUnwritable naming the file
    (tmp_path / "summary.json.tmp").symlink_to("/dev/full")
    with pytest.raises(
        RecordUnwritable, match=rf"^the run record's summary: cannot write .*summary\.json\.tmp: {FULL}$"
    ):
        record.write_summary({"status": "failed"})
    assert not (tmp_path / "summary.json.tmp").exists()
    assert json.loads((tmp_path / "summary.json").read_text()) == {"status": "succeeded"}
    record.close()


def test_repair_restores_the_true_status_of_a_run_whose_summary_was_not_written(tmp_path: Path, cli) -> None:
    """A run finished (succeeded) but its summary could not be written: the record holds every
    event and ``run_finished`` with ``summary_written: false``. Repair, once there is room,
    rebuilds the summary with the run's own status and outputs, not "killed"."""
    recipe = tmp_path / "r.yaml"
    recipe.write_text(
        textwrap.dedent(
            """
            name: small
            vars: {x: 2}
            steps:
              - {id: hello, use: message, with: {text: "x is ${vars.x}"}}
            outputs:
              x: ${vars.x}
            """
        )
    )
    done = cli("run", str(recipe), "--dry-run", "--logs", str(tmp_path / "logs"), "--json")
    assert done.returncode == 0, done.stderr
    run_dir = Path(json.loads(done.stdout)["run_dir"])
    kept = json.loads((run_dir / "summary.json").read_text())
    # as a full disk leaves it: no summary, the last event saying so
    (run_dir / "summary.json").unlink()
    lines = (run_dir / "events.jsonl").read_text().splitlines()
    last = json.loads(lines[-1]) | {"summary_written": False}
    (run_dir / "events.jsonl").write_text("\n".join([*lines[:-1], json.dumps(last)]) + "\n")
    report = repair_run(run_dir)
    assert report.status == "succeeded"
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "succeeded" and summary["error"] is None
    assert summary["outputs"] == kept["outputs"] == {"x": 2}
    assert summary["steps"] == kept["steps"]
    assert "record_incomplete" in summary
    events = (run_dir / "events.jsonl").read_text().splitlines()
    assert len(events) == len(lines)  # no second run_finished
    shown = cli("repair", str(run_dir), "--force")
    assert shown.returncode == 0 and "the run had finished (succeeded)" in shown.stdout, shown.stderr


def test_repair_on_a_full_disk_says_so(tmp_path: Path) -> None:
    """A killed run's record whose summary cannot be written: a clear error, nothing half-written."""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "events.jsonl").write_text('{"t_s": 0, "event": "run_created", "run_id": "abc"}\n')
    (run_dir / "repair.json").symlink_to("/dev/full")
    with pytest.raises(
        MicroalignError,
        match=rf"^{run_dir}: cannot repair: cannot write .*repair\.json: {FULL}; nothing was lost",
    ):
        repair_run(run_dir)
    assert not (run_dir / "summary.json").exists() and not (run_dir / "summary.json.tmp").exists()
