"""``microalign prune``: which run records go (--keep, --before, both, the filters), what a dry run
lists, and what is never touched: a live run, a symbolic link, what is not a run record."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime
from pathlib import Path

import pytest
from support import ROOT, cli_env, eventually, run_cli

from microalign.engine._core.ctl import ControlServer, _at
from microalign.engine._record.prune import RECENT_S

TOY = """
    name: toy_prune
    vars:
      fail: false
    devices:
      stage: {use: toy.stage}
    steps:
      - id: m
        use: toy.move
        with: {stage: stage, position_um: 12.5}
      - id: boom
        use: toy.fail
        when: ${vars.fail}
    outputs:
      position_um: ${m.position_um}
"""
SLEEPY = """
    name: toy_sleeps
    steps:
      - id: nap
        use: toy.fail
        with: {how: sleep, seconds: 60}
"""


@pytest.fixture(scope="module")
def template(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Real records made by the CLI at once: hello (succeeded), toy (succeeded), failed (toy)."""
    tmp = tmp_path_factory.mktemp("template")
    recipe = tmp / "toy_prune.yaml"
    recipe.write_text(textwrap.dedent(TOY))
    commands = {
        "hello": ("run", "docs/examples/hello.yaml"),
        "toy": ("run", str(recipe)),
        "failed": ("run", str(recipe), "--set", "vars.fail=true"),
    }
    logs = tmp / "logs"
    with ThreadPoolExecutor(len(commands)) as pool:
        done = {
            k: pool.submit(run_cli, *c, "--no-rrd", "--json", "--logs", str(logs))
            for k, c in commands.items()
        }
    outs = {k: f.result() for k, f in done.items()}
    assert [outs[k].returncode for k in commands] == [0, 0, 1], {k: o.stderr for k, o in outs.items()}
    return {k: Path(o.json()["run_dir"]) for k, o in outs.items()}


def place(logs: Path, source: Path, stamp: str, run_id: str) -> Path:
    """A copy of the record ``source`` as if its run had started at ``stamp`` (local time), with
    the files' times of then."""
    wall = datetime.strptime(stamp, "%Y%m%d-%H%M%S").timestamp()
    summary = json.loads((source / "summary.json").read_text())
    slug = summary["recipe"]
    run_dir = logs / f"{stamp}-{slug}-{run_id}"
    shutil.copytree(source, run_dir, symlinks=True)
    summary.update(started_wall=wall, run_id=run_id, run_dir=str(run_dir))
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    age(run_dir, wall)
    return run_dir


def age(run_dir: Path, wall: float) -> None:
    for p in [run_dir, *run_dir.rglob("*")]:
        os.utime(p, (wall, wall), follow_symlinks=False)


RECORDS = {  # newest first: E D C B K A
    "E": ("20260501-100000", "toy", "aaaaa5"),
    "D": ("20260401-100000", "hello", "aaaaa4"),
    "C": ("20260301-100000", "failed", "aaaaa3"),
    "B": ("20260201-100000", "toy", "aaaaa2"),
    "A": ("20260101-100000", "hello", "aaaaa1"),
}
KILLED = "20260115-100000-toy_prune-aaaaa6"
"""A killed run: events.jsonl without its last lines, no summary."""
OTHERS = (
    "bench.json",
    "README.md",
    "stray.txt",
    "mine/events.jsonl",
    "20260102-100000-notes-bbbbbb/notes.txt",
)
"""Not run records: files, a user's folder (a copy of a record, not named like one), a folder
named like a run folder holding neither events.jsonl nor summary.json."""


@pytest.fixture
def logs(tmp_path: Path, template: dict[str, Path]) -> Path:
    logs = tmp_path / "logs"
    logs.mkdir()
    for stamp, kind, run_id in RECORDS.values():
        place(logs, template[kind], stamp, run_id)
    killed = logs / KILLED
    killed.mkdir()
    events = (template["failed"] / "events.jsonl").read_text().splitlines(keepends=True)
    (killed / "events.jsonl").write_text("".join(events[:-2]))
    age(killed, datetime(2026, 1, 15, 10).timestamp())
    for name in OTHERS:
        (logs / name).parent.mkdir(exist_ok=True)
        (logs / name).write_text("keep me\n")
    return logs


def name(logs: Path, key: str) -> str:
    """The folder name of record ``key`` (whether or not it is still there)."""
    if key == "K":
        return KILLED
    stamp, kind, run_id = RECORDS[key]
    return f"{stamp}-{'hello' if kind == 'hello' else 'toy_prune'}-{run_id}"


def names(logs: Path, keys: str) -> list[str]:
    return [name(logs, k) for k in keys]


def tree(root: Path) -> dict[str, int]:
    """Every path under ``root`` with its size, following no link."""
    return {
        str(p.relative_to(root)): p.lstat().st_size
        for p in root.rglob("*")
        if not p.is_dir() or p.is_symlink()
    }


def prune(logs: Path, *args: str) -> dict:
    out = run_cli("prune", "--logs", str(logs), "--json", *args)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def gone(report: dict, key: str = "deleted") -> list[str]:
    return [r["name"] for r in report[key]]


def record_bytes(run_dir: Path) -> int:
    return sum(p.lstat().st_size for p in run_dir.rglob("*") if not p.is_dir() or p.is_symlink())


# ------------------------------------------------------------------ the rules
@pytest.mark.parametrize(
    ("args", "deleted"),
    [
        (("--keep", "2"), "CBKA"),
        (("--keep", "0"), "EDCBKA"),
        (("--keep", "9"), ""),
        (("--before", "2026-03-01"), "BKA"),  # midnight, local time: C started at 10:00 that day
        (("--before", "2026-03-01T12:00"), "CBKA"),
        (("--before", "2026-03-01 10:00:00"), "BKA"),  # C started then: not before
        (("--keep", "2", "--before", "2026-02-15"), "BKA"),  # C is beyond the newest 2 but too recent
        (("--keep", "5", "--before", "2026-03-01T12:00"), "A"),  # C, B and K are among the newest 5
        (("--keep", "1", "--recipe", "TOY"), "CBK"),  # the newest 1 of toy_prune's: E
        (("--keep", "0", "--status", "fail"), "C"),
        (("--keep", "0", "--status", "incomplete"), "K"),
        (("--before", "2026-04-01", "--recipe", "hello"), "A"),
    ],
)
def test_what_goes(logs: Path, args: tuple[str, ...], deleted: str) -> None:
    before = tree(logs)
    plan = prune(logs, "--dry-run", *args)
    assert tree(logs) == before  # a dry run deletes nothing
    assert gone(plan, "delete") == names(logs, deleted) and plan["deleted"] == []
    for r in plan["delete"]:
        assert r["bytes"] == record_bytes(logs / r["name"]) > 0
    assert plan["bytes"] == sum(r["bytes"] for r in plan["delete"])
    done = prune(logs, *args)
    assert gone(done) == gone(plan, "delete")  # what the dry run listed, exactly
    assert done["failed"] == [] and done["freed_bytes"] == plan["bytes"]
    left = {k: v for k, v in before.items() if k.split("/")[0] not in gone(done)}
    assert tree(logs) == left
    if "--recipe" not in args and "--status" not in args:  # every other record is kept, with why
        assert sorted(r["name"] for r in done["kept"]) == sorted(set(names(logs, "EDCBKA")) - set(gone(done)))
        assert done["records"] == 6


def test_the_reasons_for_keeping(logs: Path) -> None:
    report = prune(logs, "--dry-run", "--keep", "2", "--before", "2026-02-15")
    kept = {r["name"]: (r["why"], r["reason"]) for r in report["kept"]}
    assert kept == {
        name(logs, "E"): ("newest", "among the newest 2"),
        name(logs, "D"): ("newest", "among the newest 2"),
        name(logs, "C"): ("recent", "started 2026-03-01 10:00:00, not before 2026-02-15 00:00:00"),
    }
    assert report["before"] == datetime(2026, 2, 15).astimezone().isoformat()


def test_the_dry_run_and_the_prune_say_what_they_do(logs: Path) -> None:
    sizes = {k: record_bytes(logs / name(logs, k)) for k in "CBKA"}
    dry = run_cli("prune", "--logs", str(logs), "--keep", "2", "--dry-run")
    assert dry.returncode == 0, dry.stderr
    lines = dry.stdout.splitlines()
    assert lines[0] == f"would delete 4 of 6 run records under {logs} (--keep 2):"
    rows = [line.split() for line in lines[1:5]]
    assert [r[0] for r in rows] == names(logs, "CBKA")
    assert [r[1] for r in rows] == ["failed", "succeeded", "incomplete", "succeeded"]
    assert all(re.fullmatch(r"\d+(\.\d)? (B|kB|MB)", " ".join(r[2:])) for r in rows)
    assert re.fullmatch(r"  total \d+(\.\d)? (B|kB|MB) in 4 records", lines[5])
    assert lines[6:] == ["kept 2 by the rules: the newest 2"]
    assert all((logs / n).is_dir() for n in names(logs, "EDCBKA"))
    done = run_cli("prune", "--logs", str(logs), "--keep", "2")
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert re.fullmatch(
        rf"deleted 4 of 6 run records under {re.escape(str(logs))} \(--keep 2\), \d+(\.\d)? (B|kB|MB) freed:",
        lines[0],
    )
    assert [line.split()[0] for line in lines[1:5]] == names(logs, "CBKA")
    assert lines[5:] == ["kept 2 by the rules: the newest 2"]
    assert sorted(p.name for p in logs.iterdir()) == sorted(
        [*names(logs, "ED"), "bench.json", "README.md", "stray.txt", "mine", "20260102-100000-notes-bbbbbb"]
    )
    assert sum(sizes.values()) > 0
    again = run_cli("prune", "--logs", str(logs), "--keep", "2")
    assert (
        again.stdout
        == f"nothing to delete: 2 run records under {logs} (--keep 2)\nkept 2 by the rules: the newest 2\n"
    )


def test_what_is_no_run_record_is_left_alone(logs: Path) -> None:
    others = {k: v for k, v in tree(logs).items() if not k.startswith(tuple(names(logs, "EDCBKA")))}
    assert set(others) >= set(OTHERS)
    report = prune(logs, "--keep", "0")
    assert len(report["deleted"]) == 6 and report["records"] == 6  # mine/ is neither deleted nor counted
    assert tree(logs) == others
    listed = json.loads(run_cli("runs", "--logs", str(logs), "--json").stdout)
    assert [r["run_dir"] for r in listed] == [str(logs / "mine")]  # runs lists it; prune never touches it


# ------------------------------------------------------------------ what is never deleted
@pytest.fixture
def running(logs: Path) -> Iterator[Path]:
    """A real run, live: sleeping in its one step, its control socket up."""
    recipe = logs.parent / "sleepy.yaml"
    recipe.write_text(textwrap.dedent(SLEEPY))
    before = set(logs.iterdir())
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "microalign.engine",
            "run",
            str(recipe),
            "--no-rrd",
            "--logs",
            str(logs),
        ],
        cwd=ROOT,
        env=cli_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        [run_dir] = eventually(
            lambda: set(logs.iterdir()) - before,
            what=f"the run to start (its folder under {logs})",
            alive=proc,
        )
        eventually(
            (run_dir / "control.sock").exists, what=f"{run_dir / 'control.sock'} to appear", alive=proc
        )
        age(run_dir, datetime(2026, 6, 1).timestamp())  # old, if files' times told: they do not
        yield run_dir
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err  # aborted: it was live to the end


def test_a_live_run_is_never_deleted(logs: Path, running: Path, template: dict[str, Path]) -> None:
    paused = place(logs, template["toy"], "20260110-100000", "ccccc1")  # a resumed run: old summary
    server = ControlServer(paused, lambda request: {"ok": True, "state": "paused"})
    stale = place(logs, template["hello"], "20260111-100000", "ccccc2")  # its process was killed
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as dead:
        _at(stale / "control.sock", dead.bind)  # bound, never listening: connections are refused
    server.start()
    try:
        listed = {
            r["run_dir"]: r["status"]
            for r in json.loads(run_cli("runs", "--logs", str(logs), "--json").stdout)
        }
        assert (listed[str(running)], listed[str(paused)], listed[str(stale)]) == (
            "running",
            "paused",
            "succeeded",
        )
        dry = prune(logs, "--keep", "0", "--dry-run")
        report = prune(logs, "--keep", "0")
        assert gone(report) == gone(dry, "delete") == [*names(logs, "EDCBK"), stale.name, *names(logs, "A")]
        kept = {r["name"]: (r["why"], r["reason"]) for r in report["kept"]}
        assert kept == {
            running.name: ("live", "running: its control socket answers"),
            paused.name: ("live", "paused: its control socket answers"),
        }
        assert running.is_dir() and paused.is_dir() and not stale.exists()
        text = run_cli("prune", "--logs", str(logs), "--keep", "0").stdout.splitlines()
        assert text[0] == f"nothing to delete: 2 run records under {logs} (--keep 0)"
        assert text[1] == "kept, though the rules would delete them:"
        assert sorted(line.split(None, 1) for line in text[2:]) == sorted(
            [
                [running.name, "running: its control socket answers"],
                [paused.name, "paused: its control socket answers"],
            ]
        )
    finally:
        server.close()


def test_a_killed_run_written_to_just_now_may_be_starting(logs: Path) -> None:
    killed = logs / KILLED
    os.utime(killed / "events.jsonl")  # now
    report = prune(logs, "--keep", "0", "--status", "incomplete")
    assert report["deleted"] == []
    [kept] = report["kept"]
    assert (kept["name"], kept["why"]) == (KILLED, "starting")
    assert re.fullmatch(
        rf"unfinished, and written to \d+ s ago: the run may be starting \(kept for {RECENT_S:.0f} s\)",
        kept["reason"],
    )
    age(killed, time.time() - RECENT_S - 1)
    assert gone(prune(logs, "--keep", "0", "--status", "incomplete")) == [KILLED]


def test_a_symbolic_link_is_refused_and_not_followed(
    logs: Path, tmp_path: Path, template: dict[str, Path]
) -> None:
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    target = place(outside, template["toy"], "20251201-100000", "ddddd1")
    (outside / "precious.txt").write_text("mine\n")
    link = logs / target.name
    link.symlink_to(target)
    inner = logs / name(logs, "A") / "precious"
    inner.symlink_to(outside / "precious.txt")  # a link inside a record: the link goes, not its target
    keep_outside = tree(outside)
    report = prune(logs, "--keep", "0")
    assert [(r["name"], r["why"]) for r in report["kept"]] == [(link.name, "link")]
    assert (
        report["kept"][0]["reason"]
        == f"a symbolic link (to {target}): prune deletes no link, nor what it points to"
    )
    assert gone(report) == names(logs, "EDCBKA")
    assert link.is_symlink() and tree(outside) == keep_outside
    text = run_cli("prune", "--logs", str(logs), "--before", "2030-01-01").stdout
    assert f"kept, though the rules would delete them:\n  {link.name}  a symbolic link (to {target})" in text


def test_a_record_that_cannot_be_deleted_is_reported_and_the_rest_go(
    logs: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from microalign.engine._cli.main import main

    stuck = logs / name(logs, "C")
    real_unlink = os.unlink

    def unlink(path: str | os.PathLike[str], *, dir_fd: int | None = None) -> None:
        where = (
            os.path.join(os.readlink(f"/proc/self/fd/{dir_fd}"), path) if dir_fd is not None else str(path)
        )
        if where == str(stuck / "summary.json"):
            raise PermissionError(13, "Permission denied", str(path))
        real_unlink(path, dir_fd=dir_fd)

    monkeypatch.setattr(os, "unlink", unlink)
    assert main(["prune", "--logs", str(logs), "--keep", "0"]) == 1
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith(f"deleted 5 of 6 run records under {logs} (--keep 0), ")
    assert [line.split()[0] for line in out[1:6]] == names(logs, "EDBKA")
    assert out[6:] == [
        "could not delete 1:",
        f"  {stuck.name}  cannot delete summary.json: Permission denied (and 1 more)",
    ]
    assert sorted(p.name for p in stuck.iterdir()) == ["summary.json"]  # the rest of it went
    assert main(["prune", "--logs", str(logs), "--keep", "0", "--json"]) == 1
    report = json.loads(capsys.readouterr().out)
    [failed] = report["failed"]
    assert (failed["name"], failed["error"]) == (
        stuck.name,
        "cannot delete summary.json: Permission denied (and 1 more)",
    )
    assert report["deleted"] == [] and failed["bytes"] == 0


# ------------------------------------------------------------------ the command line
@pytest.mark.parametrize(
    ("args", "error"),
    [
        ((), "error: prune: give --keep N, --before DATE or both (see microalign prune --help)"),
        (
            ("--before", "yesterday"),
            "error: --before 'yesterday': not an ISO date or date and time; give e.g. 2026-12-01 or "
            "2026-12-01T12:00 (local time, unless it ends in a UTC offset such as +01:00 or Z)",
        ),
        (("--before", "2026-13-01"), "error: --before '2026-13-01': not an ISO date or date and time;"),
        (("--keep", "-1"), "error: --keep -1: give a count of runs to keep, 0 or more"),
        (("--keep", "two"), "microalign prune: error: argument --keep: invalid int value: 'two'"),
        (("--keep", "1", "--status", "done"), "error: --status 'done': not a run status; one of succeeded,"),
    ],
)
def test_usage_errors_name_the_bad_value(logs: Path, args: tuple[str, ...], error: str) -> None:
    before = tree(logs)
    out = run_cli("prune", "--logs", str(logs), *args)
    assert (out.returncode, out.stdout) == (2, "")
    assert error in out.stderr and "Traceback" not in out.stderr
    assert tree(logs) == before


def test_no_logs_folder(tmp_path: Path) -> None:
    out = run_cli("prune", "--logs", str(tmp_path / "nowhere"), "--keep", "1")
    assert out.returncode == 1 and out.stderr.startswith(f"error: no run records at {tmp_path / 'nowhere'}")


def test_the_help_says_how_the_rules_combine() -> None:
    out = run_cli("prune", "--help")
    text = " ".join(out.stdout.split())
    assert "given both, a record goes only if both hold" in text
    assert "A running or paused run (its control socket answers) is never deleted" in text
    assert "--dry-run" in text and "--keep N" in text and "--before DATE" in text
