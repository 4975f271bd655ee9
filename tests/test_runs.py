"""Listing run records and showing one: real records made by the CLI, and folders left broken by
a killed process or a corrupt file."""

from __future__ import annotations

import json
import re
import textwrap
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import pytest
import yaml
from support import run_cli

from microalign.engine._cli.console import format_value
from microalign.engine._core.errors import MicroalignError
from microalign.engine._record.listing import (
    MAX_COLUMNS,
    RunEntry,
    find_runs,
    format_output,
    format_runs,
    resolve_run,
    run_folder,
    runs_json,
    runs_table,
    select_runs,
)
from microalign.engine._record.show import show_json, show_run

TOY = """
    name: toy_fails
    devices:
      stage: {use: toy.stage}
    steps:
      - id: before
        use: toy.move
        with: {stage: stage, position_um: 1}
      - id: loop
        repeat:
          max: 2
          until: ${count.sum > 5}
          steps:
            - id: count
              use: toy.add
              with: {a: 1}
      - id: skipped
        use: toy.add
        with: {a: 1}
        when: false
      - id: boom
        use: toy.fail
        with: {how: measurement}
    outputs:
      pos: ${before.position_um}
"""
BOOM = "step 'boom' (toy.fail): the circle fit is degenerate: 2 points"
TORN = "events.jsonl ends in a torn line (the process died while writing it)"


def event(t_s: float, name: str, **fields: object) -> str:
    return json.dumps({"t_s": t_s, "event": name, **fields}, separators=(",", ":")) + "\n"


KILLED_EVENTS = (
    event(
        0.0, "run_created", run_id="abcde1", recipe="toy_killed", dry_run=True, emulated=False, file="k.yaml"
    )
    + event(0.25, "run_started")
    + event(0.5, "step_started", step="a", use="toy.add", seq=0, iteration=[])
    + event(0.75, "step_finished", step="a", seq=0, status="ok", duration_s=0.25, outputs={"sum": 1.0})
    + event(1.25, "step_started", step="b", use="toy.add", seq=1, iteration=[])
    + '{"t_s":1.5,"event":"step_fini'
)
KILLED = "20200101-120000-toy_killed-abcde1"
CORRUPT = "20200101-110000-toy_corrupt-abcde2"


@dataclass(frozen=True)
class Runs:
    logs: Path
    summaries: dict[str, dict]
    """By name: failed (real), emulated, align (dry run)."""

    def dir(self, name: str) -> Path:
        return Path(self.summaries[name]["run_dir"])


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Runs:
    """Three real runs made by the CLI at once (align_tube_to_hole takes seconds), then a killed
    run, a corrupt summary and a folder that is no run."""
    tmp = tmp_path_factory.mktemp("runs")
    logs = tmp / "logs"
    recipe = tmp / "toy_fails.yaml"
    recipe.write_text(textwrap.dedent(TOY))
    commands = {
        "failed": ("run", str(recipe)),
        "emulated": ("run", str(recipe), "--emulate", "--set", "steps.boom.when=false"),
        "align": ("run", "recipes/align_tube_to_hole.yaml", "--dry-run"),
    }
    with ThreadPoolExecutor(len(commands)) as pool:
        done = {k: pool.submit(run_cli, *c, "--json", "--logs", str(logs)) for k, c in commands.items()}
    outs = {k: f.result() for k, f in done.items()}
    assert [outs[k].returncode for k in commands] == [1, 0, 0], {k: o.stderr for k, o in outs.items()}
    summaries = {
        k: json.loads((Path(o.json()["run_dir"]) / "summary.json").read_text()) for k, o in outs.items()
    }
    (logs / KILLED).mkdir()
    (logs / KILLED / "events.jsonl").write_text(KILLED_EVENTS)
    (logs / CORRUPT).mkdir()
    (logs / CORRUPT / "events.jsonl").write_text(
        event(0.0, "run_created", run_id="abcde2", recipe="toy_corrupt", dry_run=False, emulated=False)
        + event(0.5, "run_finished", status="succeeded", error=None)
    )
    (logs / CORRUPT / "summary.json").write_text('{"run_id": "abcde2", "status": "succ')
    (logs / "notes").mkdir()
    (logs / "notes" / "todo.txt").write_text("not a run\n")
    (logs / "stray.txt").write_text("not a run either\n")
    return Runs(logs, summaries)


def local(wall: float) -> datetime:
    return datetime.fromtimestamp(wall).astimezone()


# ------------------------------------------------------------------ find_runs
@pytest.mark.slow
def test_entries_hold_what_the_summaries_say(runs: Runs) -> None:
    by_dir = {e.run_dir: e for e in find_runs(runs.logs)}
    for name, s in runs.summaries.items():
        e = by_dir[runs.dir(name)]
        outputs = s["outputs"]
        assert (e.run_id, e.recipe, e.status) == (s["run_id"], s["recipe"], s["status"]), name
        assert (e.dry_run, e.emulated, e.duration_s) == (s["dry_run"], s["emulated"], s["duration_s"]), name
        assert e.started == local(s["started_wall"]), name
        assert e.outputs == outputs and list(e.outputs) == list(outputs), name  # declared order
        assert e.problem is None, name
    align = by_dir[runs.dir("align")]
    assert align.recipe == "align_tube_to_hole" and align.status == "succeeded" and align.dry_run
    angle = align.outputs["final_angle_deg"]
    assert isinstance(angle, float) and 0 <= angle < 0.1
    assert align.error is None
    failed = by_dir[runs.dir("failed")]
    assert (failed.status, failed.dry_run, failed.error, dict(failed.outputs)) == (
        "failed",
        False,
        BOOM,
        {"pos": 1.0},
    )
    assert by_dir[runs.dir("emulated")].emulated


def test_newest_first_and_only_run_folders(runs: Runs) -> None:
    entries = find_runs(runs.logs)
    real = sorted(runs.summaries.values(), key=lambda s: s["started_wall"], reverse=True)
    assert [e.run_dir.name for e in entries] == [Path(s["run_dir"]).name for s in real] + [KILLED, CORRUPT]


def test_a_killed_run_with_a_torn_last_line_is_listed_incomplete(runs: Runs) -> None:
    e = next(e for e in find_runs(runs.logs) if e.run_dir.name == KILLED)
    assert (e.run_id, e.recipe, e.status, e.dry_run, e.emulated) == (
        "abcde1",
        "toy_killed",
        "incomplete",
        True,
        False,
    )
    assert e.started == datetime(2020, 1, 1, 12, 0, 0).astimezone()
    assert (e.duration_s, e.outputs, e.error) == (1.25, {}, None)  # up to the last whole event
    assert e.problem == TORN


def test_a_corrupt_summary_is_listed_unreadable(runs: Runs) -> None:
    e = next(e for e in find_runs(runs.logs) if e.run_dir.name == CORRUPT)
    assert (e.run_id, e.recipe, e.status, e.duration_s) == ("abcde2", "toy_corrupt", "unreadable", 0.5)
    assert e.problem == (
        "summary.json is not valid JSON: Unterminated string starting at: line 1 column 32 (char 31)"
    )


@dataclass(frozen=True)
class Broken:
    id: str
    files: dict[str, str | bytes]
    status: str
    recipe: str
    duration_s: float | None = None
    problem: str | None = None
    error: str | None = None
    extra: dict[str, object] = field(default_factory=dict)


CREATED = event(0.0, "run_created", run_id="0f0f0f", recipe="from_event", dry_run=True, emulated=True)
BIG = CREATED + "".join(event(0.001 * i, "warning", message="x" * 100) for i in range(1, 1000))
BROKEN = [
    Broken("killed between events", {"events.jsonl": CREATED + event(2.0, "run_started")}, "incomplete", "from_event", 2.0),
    Broken("killed in the first line", {"events.jsonl": '{"t_s":0.0,"event":"run_cr'}, "incomplete", "slug", None, TORN),
    Broken("killed at once", {"events.jsonl": ""}, "incomplete", "slug"),
    Broken("long events, torn", {"events.jsonl": BIG + '{"t_s":9'}, "incomplete", "from_event", 0.999, TORN),
    Broken(
        "a failed step, then killed",
        {"events.jsonl": CREATED + event(1.0, "step_finished", step="s", status="failed", error="line one\nline two")},
        "incomplete",
        "from_event",
        1.0,
        error="line one",
    ),
    Broken("events not UTF-8", {"events.jsonl": b"\xff\xfe\n"}, "incomplete", "slug", None, "events.jsonl: the first line is not an event"),
    Broken("empty summary", {"events.jsonl": CREATED, "summary.json": ""}, "unreadable", "from_event", 0.0, "summary.json is empty"),
    Broken("summary not an object", {"summary.json": "[1, 2]"}, "unreadable", "slug", None, "summary.json holds no run status"),
    Broken("summary without events", {"summary.json": '{"status": "aborted", "outputs": {"final_angle_deg": "nan"}}'}, "aborted", "slug", extra={"outputs": {"final_angle_deg": "nan"}}),
]  # fmt: skip


@pytest.mark.parametrize("case", BROKEN, ids=[c.id for c in BROKEN])
def test_broken_folders_are_listed_with_their_problem(tmp_path: Path, case: Broken) -> None:
    run_dir = tmp_path / "20200202-020202-slug-0f0f0f"
    run_dir.mkdir()
    for name, content in case.files.items():
        (run_dir / name).write_bytes(content if isinstance(content, bytes) else content.encode())
    [e] = find_runs(tmp_path)
    assert (e.status, e.recipe, e.duration_s, e.problem, e.error) == (
        case.status,
        case.recipe,
        case.duration_s,
        case.problem,
        case.error,
    )
    assert e.run_id == "0f0f0f" and e.started == datetime(2020, 2, 2, 2, 2, 2).astimezone()
    [j] = runs_json([e])
    assert j == {**j, **case.extra}
    json.dumps(j, allow_nan=False)
    show_run(run_dir)  # never raises for what is inside the folder
    json.dumps(show_json(run_dir), allow_nan=False)


def test_a_missing_logs_dir_says_how_to_point_at_another(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere"
    with pytest.raises(MicroalignError) as exc:
        find_runs(missing)
    assert str(exc.value) == (
        f"no run records at {missing}: the folder does not exist "
        "(point at another with --logs DIR or $MICROALIGN_LOGS)"
    )
    (tmp_path / "file").write_text("")
    with pytest.raises(MicroalignError, match=r"file is not a folder of run records \(point at another"):
        find_runs(tmp_path / "file")
    assert find_runs(tmp_path) == []


# ------------------------------------------------------------------ select_runs
def test_select_by_recipe_status_and_limit(runs: Runs) -> None:
    entries = find_runs(runs.logs)

    def names(**kw: object) -> list[str]:
        return [e.run_dir.name for e in select_runs(entries, **kw)]

    assert names(recipe="ALIGN") == [runs.dir("align").name]
    assert names(recipe="toy") == [e.run_dir.name for e in entries if e.recipe.startswith("toy")]
    assert names(status="failed") == names(status="fail") == [runs.dir("failed").name]
    assert names(status="incomplete") == [KILLED]
    assert names(recipe="toy", status="succeeded") == [runs.dir("emulated").name]
    assert names(limit=2) == [e.run_dir.name for e in entries[:2]]
    assert names(limit=0) == [] and names() == [e.run_dir.name for e in entries]
    with pytest.raises(MicroalignError) as exc:
        select_runs(entries, status="ok")
    assert str(exc.value) == (
        "--status 'ok': not a run status; one of succeeded, failed, aborted, killed, running, paused, incomplete, unreadable"
    )
    with pytest.raises(MicroalignError, match=r"^-n -1: give a count of runs, 0 or more$"):
        select_runs(entries, limit=-1)


# ------------------------------------------------------------------ format_runs, runs_json
def test_the_table(runs: Runs) -> None:
    entries = find_runs(runs.logs)
    t = runs_table(entries)
    assert t.header[:4] == ("started", "recipe", "status", "duration") and t.header[-1] == "run"
    outputs = t.header[4:-1]
    row = {r[-1]: dict(zip(t.header, r, strict=True)) for r in t.rows}
    align = runs.summaries["align"]
    a = row[runs.dir("align").name]
    assert [a[k] for k in ("started", "recipe", "status", "duration")] == [
        local(align["started_wall"]).strftime("%Y-%m-%d %H:%M:%S"),
        "align_tube_to_hole",
        "succeeded (dry run)",
        f"{align['duration_s']:.2f} s",
    ]
    scalars = [k for k, v in align["outputs"].items() if isinstance(v, (int, float, str))]
    assert [k for k in outputs if k in scalars] == [k for k in scalars if k in outputs]  # declared order
    assert "hole_vector" not in outputs and "tube_vector" not in outputs  # vectors make no column
    assert "pos" in outputs  # the output in the most runs (both toy_fails runs)
    assert len(outputs) == min(MAX_COLUMNS, len(scalars) + 1)
    assert t.left_out == [k for k in scalars if k not in outputs]
    for name in outputs:
        assert a[name] == (format_output(align["outputs"][name]) if name in align["outputs"] else "")
    failed = row[runs.dir("failed").name]
    assert [failed[k] for k in ("recipe", "status", "pos")] == ["toy_fails", "failed", "1"]
    assert {failed[k] for k in outputs if k != "pos"} <= {""}  # not an output of toy_fails: blank
    assert row[runs.dir("emulated").name]["status"] == "succeeded (emulated)"
    killed = row[KILLED]
    assert [killed[k] for k in t.header[:4]] == [
        "2020-01-01 12:00:00",
        "toy_killed",
        "incomplete (dry run)",
        "1.25 s",
    ]
    assert {killed[k] for k in outputs} == {""}  # no summary: no outputs
    assert row[CORRUPT]["status"] == "unreadable"
    lines = format_runs(entries).splitlines()
    assert re.split(r"\s{2,}", lines[0]) == list(t.header)
    assert len({line.rindex(" ") for line in lines[:6]}) == 1  # the last column lines up
    assert lines[6:] == (["", f"{len(t.left_out)} more output column{'s' * (len(t.left_out) != 1)} left out ({', '.join(t.left_out)}): `--recipe NAME` narrows the list, `--columns a,b` picks the columns"] if t.left_out else []) + [
        "",
        "problems:",
        f"  {KILLED}: {TORN}",
        f"  {CORRUPT}: summary.json is not valid JSON: Unterminated string starting at: line 1 column 32 (char 31)",
    ]  # fmt: skip


def test_a_narrow_table_shows_run_ids_cuts_recipes_then_drops_columns(runs: Runs) -> None:
    entries = find_runs(runs.logs)[:3]
    wide = format_runs(entries).splitlines()
    narrow = format_runs(entries, width=85).splitlines()
    assert max(map(len, wide)) > 85 >= max(map(len, narrow[:4]))
    assert [line.split()[-1] for line in narrow[1:4]] == [e.run_id for e in entries]
    at70 = format_runs(entries, width=70).splitlines()[:4]
    assert max(map(len, at70)) <= 70 and "align_tube_to_hole" not in "".join(at70)  # cut as needed
    assert "align_t…" in format_runs(entries, width=40)  # and no shorter than 8
    assert format_runs(entries, width=500) == "\n".join(wide)
    kept = runs_table(entries, width=85)
    assert len(kept.header) < len(runs_table(entries).header)
    assert narrow[-1].startswith(f"{len(kept.left_out)} more output column")
    assert "pos" in kept.header  # the columns present in the fewest runs go first
    bare = runs_table(entries, width=20)
    assert bare.header == ("started", "recipe", "status", "duration", "run")  # never the fixed ones
    named = runs_table(entries, width=20, columns=["pos"])
    assert named.header[4:-1] == ("pos",) and named.left_out == []  # named columns stay


# ------------------------------------------------------------------ the output columns
OUTPUTS = """
    name: toy_outputs
    vars:
      fail: false
    devices:
      stage: {use: toy.stage}
    steps:
      - id: m
        use: toy.move
        with: {stage: stage, position_um: 1234.5678}
      - id: boom
        use: toy.fail
        when: ${vars.fail}
      - id: a
        use: toy.add
        with: {a: 0.000123456}
    outputs:
      position_um: ${m.position_um}
      vector: ${m.vector}
      ok: ${m.ok}
      label: ${m.label}
      small: ${a.sum}
      note: "a string longer than thirty-two characters: ${a.sum}"
      count: ${a.count}
"""
SCALARS = ("position_um", "ok", "label", "small", "count")
"""toy_outputs' outputs that make columns, in its declared order: not the vector, not the long note."""


@dataclass(frozen=True)
class Outs:
    logs: Path
    dirs: dict[str, Path]
    """ok and failed (toy_outputs, failed before ``a``), hello (no outputs)."""

    def entry(self, name: str) -> RunEntry:
        return next(e for e in find_runs(self.logs) if e.run_dir == self.dirs[name])


@pytest.fixture(scope="module")
def outs(tmp_path_factory: pytest.TempPathFactory) -> Outs:
    tmp = tmp_path_factory.mktemp("outs")
    recipe = tmp / "toy_outputs.yaml"
    recipe.write_text(textwrap.dedent(OUTPUTS))
    commands = {
        "ok": ("run", str(recipe)),
        "failed": ("run", str(recipe), "--set", "vars.fail=true"),
        "hello": ("run", "docs/examples/hello.yaml"),
    }
    logs = tmp / "logs"
    with ThreadPoolExecutor(len(commands)) as pool:
        done = {
            k: pool.submit(run_cli, *c, "--no-rrd", "--json", "--logs", str(logs))
            for k, c in commands.items()
        }
    outs = {k: f.result() for k, f in done.items()}
    assert [outs[k].returncode for k in commands] == [0, 1, 0], {k: o.stderr for k, o in outs.items()}
    return Outs(logs, {k: Path(o.json()["run_dir"]) for k, o in outs.items()})


def test_the_columns_are_the_declared_scalar_outputs(outs: Outs) -> None:
    ok, failed = outs.entry("ok"), outs.entry("failed")
    declared = list(yaml.safe_load((ok.run_dir / "recipe.resolved.yaml").read_text())["outputs"])
    assert declared == ["position_um", "vector", "ok", "label", "small", "note", "count"]
    assert list(ok.outputs) == declared
    t = runs_table([ok, failed])
    assert t.header[4:-1] == SCALARS and t.left_out == []
    assert [r[4:-1] for r in t.rows] == [
        ("1235", "true", "stage", "0.0001235", "1"),  # numbers to 4 significant digits
        ("1235", "true", "stage", "-", "-"),  # the failed run's outputs that have no value
    ]
    assert t.right == {3, 4, 7, 8}  # duration and the numbers
    lines = format_runs([ok, failed]).splitlines()
    assert len(lines) == 3 and len(lines[1]) == len(lines[2])  # every column filled
    for name in ("position_um", "small", "count"):  # numbers line up on the right
        end = lines[0].index(name) + len(name)
        assert {line[end - 1] for line in lines[1:]} != {" "} and all(line[end] == " " for line in lines)


def test_runs_of_several_recipes_get_the_union_of_their_columns(outs: Outs, runs: Runs) -> None:
    ok, failed, hello = (outs.entry(k) for k in ("ok", "failed", "hello"))
    t = runs_table([hello, ok, failed])
    assert t.header[4:-1] == SCALARS and t.rows[0][4:-1] == ("",) * 5  # hello has no outputs: blank
    align, toy = (
        next(e for e in find_runs(runs.logs) if e.run_dir == runs.dir(k)) for k in ("align", "failed")
    )
    align_scalars = [k for k, v in align.outputs.items() if isinstance(v, (int, float, str))]
    assert len(SCALARS) + len(align_scalars) + 1 > MAX_COLUMNS
    t = runs_table([ok, failed, align, toy])
    # toy_outputs' five are in two runs each: kept; then the first one of the rest
    assert t.header[4:-1] == (*SCALARS, align_scalars[0])
    assert t.left_out == [*align_scalars[1:], "pos"]
    row = {r[-1]: dict(zip(t.header, r, strict=True)) for r in t.rows}
    assert row[align.run_dir.name]["label"] == "" and row[ok.run_dir.name][align_scalars[0]] == ""
    assert row[align.run_dir.name][align_scalars[0]] == format_output(align.outputs[align_scalars[0]])
    text = format_runs([ok, failed, align, toy]).splitlines()
    n = len(t.left_out)
    assert text[-2:] == [
        "",
        f"{n} more output columns left out ({', '.join(t.left_out[:6])}{f' and {n - 6} more' if n > 6 else ''}): "
        "`--recipe NAME` narrows the list, `--columns a,b` picks the columns",
    ]
    picked = runs_table([ok, failed, align, toy], columns=["pos", "final_angle_deg", "count"])
    assert picked.header[4:-1] == ("pos", "final_angle_deg", "count") and picked.left_out == []
    assert [r[4:-1] for r in picked.rows] == [
        ("", "", "1"),
        ("", "", "-"),
        ("", format_output(align.outputs["final_angle_deg"]), ""),
        ("1", "", ""),
    ]


@pytest.mark.parametrize(
    ("value", "cell"),
    [
        (0.123456, "0.1235"),
        (-12345.678, "-1.235e+04"),
        (3, "3"),
        (12345678, "1.235e+07"),
        (1.0, "1"),
        ("nan", "nan"),
        (True, "true"),
        (None, "-"),
        ("1280 x 960", "1280 x 960"),
        ("x" * 40, "x" * 31 + "…"),
        ([1, 2, 3], "(3 values)"),
        ({"a": 1}, "(table)"),
    ],
)
def test_output_cells(value: object, cell: str) -> None:
    assert format_output(value) == cell


def test_the_runs_command_shows_output_columns(outs: Outs) -> None:
    out = run_cli("runs", "--logs", str(outs.logs))
    assert out.returncode == 0, out.stderr
    head, *rows = out.stdout.splitlines()
    assert head.split() == ["started", "recipe", "status", "duration", *SCALARS, "run"]
    by_run = {row.split()[-1]: row.split() for row in rows}
    assert set(by_run) == {d.name for d in outs.dirs.values()}
    hello = by_run[outs.dirs["hello"].name]
    assert hello[2:4] == ["hello", "succeeded"] and len(hello) == 7  # started (2), duration (2): no outputs
    assert by_run[outs.dirs["failed"].name][3:4] + by_run[outs.dirs["failed"].name][-6:-1] == [
        "failed",
        *("1235", "true", "stage", "-", "-"),
    ]
    picked = run_cli("runs", "--logs", str(outs.logs), "--columns", "count, label")
    assert picked.stdout.splitlines()[0].split() == [
        "started",
        "recipe",
        "status",
        "duration",
        "count",
        "label",
        "run",
    ]
    none = run_cli("runs", "--logs", str(outs.logs), "--columns", "")
    assert none.stdout.splitlines()[0].split() == ["started", "recipe", "status", "duration", "run"]
    bad = run_cli("runs", "--logs", str(outs.logs), "--columns", "count,cuont")
    assert (bad.returncode, bad.stdout) == (2, "")
    assert bad.stderr == (
        "error: --columns 'count,cuont': no listed run has an output 'cuont'; their outputs are "
        "position_um, vector, ok, label, small, note, count\n"
    )
    as_json = json.loads(run_cli("runs", "--logs", str(outs.logs), "--recipe", "toy", "--json").stdout)
    by_dir = {d["run_dir"]: d["outputs"] for d in as_json}
    assert by_dir == {
        str(outs.dirs[k]): json.loads((outs.dirs[k] / "summary.json").read_text())["outputs"]
        for k in ("failed", "ok")
    }
    assert by_dir[str(outs.dirs["ok"])]["vector"] == [0.0, 0.0, 1.0]  # every output, lists too


def test_no_runs(tmp_path: Path) -> None:
    assert format_runs(find_runs(tmp_path), logs_dir=tmp_path) == f"no runs under {tmp_path}"
    assert (
        format_runs([], logs_dir=tmp_path, recipe="tube", status="fail")
        == f"no runs under {tmp_path} with recipe matching 'tube' and status failed"
    )


def test_runs_json(runs: Runs) -> None:
    data = runs_json(find_runs(runs.logs))
    json.dumps(data, allow_nan=False)
    align = next(d for d in data if d["run_dir"] == str(runs.dir("align")))
    s = runs.summaries["align"]
    assert align == {
        "run_dir": s["run_dir"],
        "run_id": s["run_id"],
        "started": local(s["started_wall"]).isoformat(timespec="seconds"),
        "recipe": "align_tube_to_hole",
        "status": "succeeded",
        "dry_run": True,
        "emulated": False,
        "duration_s": s["duration_s"],
        "outputs": s["outputs"],
        "error": None,
        "problem": None,
    }


# ------------------------------------------------------------------ show_run, show_json
def test_show_a_failed_run(runs: Runs) -> None:
    s = runs.summaries["failed"]
    text = show_run(runs.dir("failed"))
    lines = text.splitlines()
    assert lines[:7] == [
        f"run       {s['run_id']}",
        f"recipe    toy_fails ({s['recipe_file']})",
        f"folder    {s['run_dir']}",
        "status    failed",
        f"started   {local(s['started_wall']).strftime('%Y-%m-%d %H:%M:%S')}",
        f"duration  {s['duration_s']:.2f} s",
        "mode      real",
    ]
    assert "\nresult:\n  pos  1\n" in text
    assert f"\nerror (MeasurementError):\n  {BOOM}\n" in text
    steps = text[text.index("\nsteps:") :].split("\n\n")[0].strip().splitlines()
    assert steps == [
        "steps: 5 executions (3 ok, 1 skipped, 1 failed)",
        "  before   toy.move  ok",
        "  loop     repeat    2 iterations, not converged",
        "  count    toy.add   2 ok",
        "  skipped  -         skipped",
        "  boom     toy.fail  failed",
        f"      {BOOM}",
    ]
    assert "\nwarnings:\n  repeat loop reached max=2 without its 'until' holding\n" in text
    assert re.search(r"^  summary\.json +[\d.]+ k?B$", text, re.M) and re.search(
        r"^  run\.rrd +[\d.]+ kB$", text, re.M
    )


def test_show_the_alignment(runs: Runs) -> None:
    s = runs.summaries["align"]
    text = show_run(runs.dir("align"))
    assert "\nmode      dry run\n" in text and "\nerror" not in text
    width = max(map(len, s["outputs"]))
    for key, value in s["outputs"].items():
        assert f"\n  {key:<{width}}  {format_value(value)}\n" in text
    assert re.search(r"^  closed_loop +repeat +1 iteration, converged$", text, re.M)
    assert re.search(r"^  check +verify +ok$", text, re.M)
    assert re.search(
        rf"^  hole_tube_angle_deg +{re.escape(format_value(s['truth']['hole_tube_angle_deg']))}$", text, re.M
    )
    assert "truth (simulated):" in text and "\n  (and " in text  # lists and tables stay in the file
    size = (runs.dir("align") / "run.rrd").stat().st_size
    assert re.search(rf"^  run\.rrd +{size / 1e6:.1f} MB$", text, re.M)


def test_show_a_killed_run(runs: Runs) -> None:
    text = show_run(runs.logs / KILLED)
    assert (
        "\nstatus    incomplete (no summary.json and no live process: the run was killed; `microalign repair` salvages it)\n"
        in text
    )
    assert "\nduration  1.25 s up to the last event\n" in text
    assert "\nrecipe    toy_killed (k.yaml)\n" in text and "\nmode      dry run\n" in text
    assert f"\nproblems:\n  {TORN}\n" in text
    assert "\nsteps: 2 executions (1 ok, 1 unfinished)\n  a  toy.add  ok\n  b  toy.add  unfinished\n" in text
    assert "\nresult:" not in text


def test_show_json(runs: Runs) -> None:
    data = show_json(runs.dir("failed"))
    json.dumps(data, allow_nan=False)
    s = runs.summaries["failed"]
    assert {k: data[k] for k in s} == s
    assert data["executions"] == {"ok": 3, "skipped": 1, "failed": 1}
    boom = {
        "step": "boom",
        "use": "toy.fail",
        "counts": {"failed": 1},
        "last": "failed",
        "error": BOOM,
        "loop": None,
    }
    assert data["step_counts"][-1] == boom
    assert data["step_counts"][1]["loop"] == "2 iterations, not converged"
    assert data["problems"] == [] and data["files"]["summary.json"] > 0
    killed = show_json(runs.logs / KILLED)
    assert (killed["status"], killed["recipe"], killed["recipe_file"]) == (
        "incomplete",
        "toy_killed",
        "k.yaml",
    )
    assert killed["problems"] == [TORN] and killed["executions"] == {"ok": 1, "unfinished": 1}


# ------------------------------------------------------------------ resolve_run
def test_resolve_a_run_by_path_id_or_prefix(runs: Runs) -> None:
    align = runs.dir("align")
    run_id = runs.summaries["align"]["run_id"]
    for arg in (str(align), str(align / "summary.json"), str(align / "events.jsonl"), run_id, align.name):
        assert resolve_run(arg, runs.logs) == align, arg
    assert resolve_run("abcde1", runs.logs) == runs.logs / KILLED
    assert resolve_run(run_id[:4], runs.logs) == align
    assert resolve_run("20200101-11", runs.logs) == runs.logs / CORRUPT
    assert run_folder(align / "summary.json") == align


def test_resolve_errors(runs: Runs, tmp_path: Path) -> None:
    def error(arg: str, logs: Path = runs.logs) -> str:
        with pytest.raises(MicroalignError) as exc:
            resolve_run(arg, logs)
        return str(exc.value)

    assert error("abcde") == (
        f"run 'abcde' is ambiguous: 2 runs under {runs.logs} match ({KILLED}, {CORRUPT}); give more of the id"
    )
    assert error("2020") == error("abcde").replace("'abcde'", "'2020'")
    assert error("zzz") == (
        f"no run 'zzz' under {runs.logs}: not a path, nor the start of a run id or folder name there "
        "(`microalign runs` lists them)"
    )
    assert error("zzz", tmp_path / "nowhere") == (
        f"no run 'zzz': not a path, and there are no run records at {tmp_path / 'nowhere'} to look it up in "
        "(point at another with --logs DIR or $MICROALIGN_LOGS)"
    )
    notes = runs.logs / "notes"
    assert error(str(notes)) == f"{notes} is not a run folder: it holds neither events.jsonl nor summary.json"
    assert error(str(notes / "todo.txt")) == (
        f"{notes / 'todo.txt'} is not a run folder, nor the summary.json or events.jsonl of one"
    )
    assert error(str(tmp_path / "gone")) == f"{tmp_path / 'gone'}: no such run folder"
    with pytest.raises(MicroalignError, match="is not a run folder"):
        show_run(notes)


# ------------------------------------------------------------------ the commands


def test_the_runs_and_show_commands(runs: Runs) -> None:
    table = run_cli("runs", "--logs", str(runs.logs), "--status", "succeeded")
    assert table.returncode == 0, table.stderr
    lines = table.stdout.splitlines()
    assert lines[0].split()[:4] == ["started", "recipe", "status", "duration"]
    assert not any("toy_fails" in line and "failed" in line for line in lines)
    align = run_cli("runs", "--logs", str(runs.logs), "--recipe", "align")
    head, line = align.stdout.splitlines()
    assert head.split()[4] == "initial_angle_deg" and "final_angle_deg" in head.split()
    final = runs.summaries["align"]["outputs"]["final_angle_deg"]
    assert line.startswith(local(runs.summaries["align"]["started_wall"]).strftime("%Y-%m-%d %H:%M:%S"))
    assert f"  {format_output(final)}  " in line
    listed = run_cli("runs", "--logs", str(runs.logs), "-n", "2", "--json")
    assert len(json.loads(listed.stdout)) == 2
    run_id = runs.summaries["align"]["run_id"]
    shown = run_cli("show", run_id[:4], "--logs", str(runs.logs))
    assert shown.returncode == 0, shown.stderr
    assert shown.stdout.startswith(f"run       {run_id}\nrecipe    align_tube_to_hole")
    as_json = json.loads(run_cli("show", run_id, "--logs", str(runs.logs), "--json").stdout)
    assert as_json["outputs"] == runs.summaries["align"]["outputs"]
    missing = run_cli("show", "zzzz", "--logs", str(runs.logs))
    assert missing.returncode == 1 and missing.stderr.startswith("error: ")
