"""Who may read a run record and who may write it: the owner only (unless ``--share``), and one
process at a time (the run, or one resume of it), so that neither another user nor a second
``repair`` or ``run --resume`` can rewrite a live run."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import pytest
from support import run_cli

from microalign.engine._core.errors import MicroalignError
from microalign.engine._record.repair import repair_run
from microalign.engine._record.writer import RecordBusy, RunRecord, new_run_dir, record_busy
from microalign.engine._run.resume import resumable


@pytest.mark.parametrize(("shared", "mode"), [(False, 0o700), (True, 0o755)])
def test_a_run_folder_is_the_owners_whatever_the_umask(tmp_path: Path, shared: bool, mode: int) -> None:
    """Under umask 000 a folder followed it to 0777: another user could put a socket of their own
    where ``ctl`` looks for the run's."""
    old = os.umask(0)
    try:
        _, path = new_run_dir(tmp_path / "logs", "r", shared=shared)
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == mode


@pytest.mark.slow
def test_run_share_makes_the_record_readable_by_others(tmp_path: Path) -> None:
    recipe = tmp_path / "r.yaml"
    recipe.write_text("name: r\nsteps:\n  - {id: hi, use: message, with: {text: hi}}\n")
    for extra, mode in (((), 0o700), (("--share",), 0o755)):
        out = run_cli("run", str(recipe), "--dry-run", "--json", "--logs", str(tmp_path / "logs"), *extra)
        assert out.returncode == 0, out.stderr
        assert stat.S_IMODE(Path(json.loads(out.stdout)["run_dir"]).stat().st_mode) == mode


def test_a_record_has_one_writer_at_a_time(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    live = RunRecord(run_dir)  # the run, still going
    live.event("run_created", run_id="abc")
    assert record_busy(run_dir)
    with pytest.raises(RecordBusy, match=r"the run record is in use by another process"):
        RunRecord(run_dir)  # a second resume of it
    with pytest.raises(
        MicroalignError, match=r"the run is live .*: repair is for a run whose process is gone"
    ):
        repair_run(run_dir)
    with pytest.raises(MicroalignError, match=r"the run is live .*: it cannot be resumed while it runs"):
        resumable(run_dir)
    assert not (run_dir / "summary.json").exists()  # nothing rewritten
    live.close()  # the process ends (a killed one's lock goes with it too)
    assert not record_busy(run_dir)
    assert repair_run(run_dir).status == "killed"
