"""The one reader of a run record (``engine/_record/reader.py``), and repair reading the recipe as
the runner does.

The tolerant readers never raise for a bad file and count what they could not read; the strict
ones name the file and line at fault. ``repair`` rebuilds a killed run's outputs from its
``recipe.resolved.yaml``: read by YAML 1.1 (``yaml.safe_load``), ``on`` is true, ``yes`` is true
and ``0o17`` a string, so the rebuilt outputs were not those the run itself would have given.
"""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import pytest
import yaml

from microalign.engine._record.layout import (
    EVENTS,
    FRAMES_DIR,
    FRAMES_INDEX,
    RESOLVED_RECIPE,
    SUMMARY,
    frames_index,
)
from microalign.engine._record.reader import (
    TORN,
    glance_events,
    load_summary,
    read_events,
    read_events_strict,
    read_frames_index,
    read_summary,
    read_summary_strict,
)
from microalign.engine._record.repair import repair_run
from microalign.engine.testing import run_recipe

CREATED = {"t_s": 0.0, "event": "run_created", "run_id": "abc123", "recipe": "toy"}
VALUE = {"t_s": 0.1, "event": "value", "name": "sum", "value": 5}
FINISHED = {"t_s": 0.2, "event": "run_finished", "status": "succeeded"}


def lines(*objs: object) -> bytes:
    return b"".join(json.dumps(o, separators=(",", ":")).encode() + b"\n" for o in objs)


def write_events(run_dir: Path, data: bytes) -> Path:
    run_dir.mkdir(exist_ok=True)
    path = run_dir / EVENTS
    path.write_bytes(data)
    return path


# ------------------------------------------------------------------ events.jsonl
def test_the_tolerant_reader_counts_the_lines_that_are_not_events_and_a_torn_last_one(
    tmp_path: Path,
) -> None:
    data = lines(CREATED, VALUE) + b"not json\n" + b"[1, 2]\n" + lines(FINISHED) + b'{"t_s":0.3,"ev'
    write_events(tmp_path, data)
    events, problems = read_events(tmp_path)
    assert events == [CREATED, FINISHED]  # the value event left out unread, as asked by default
    assert problems == [f"{EVENTS}: 2 line(s) are not events", TORN]
    with_values, _ = read_events(tmp_path, values=True)
    assert with_values == [CREATED, VALUE, FINISHED]


def test_the_tolerant_reader_of_a_whole_record_finds_no_problem(tmp_path: Path) -> None:
    write_events(tmp_path, lines(CREATED, FINISHED))
    assert read_events(tmp_path) == ([CREATED, FINISHED], [])


def test_the_tolerant_reader_says_when_there_are_no_events(tmp_path: Path) -> None:
    assert read_events(tmp_path) == ([], [f"no {EVENTS}"])


def test_a_glance_at_the_events_finds_the_first_and_last_whole_ones(tmp_path: Path) -> None:
    write_events(tmp_path, lines(CREATED, VALUE, FINISHED) + b'{"t_s":0.3,"ev')
    assert glance_events(tmp_path) == (CREATED, FINISHED, TORN)
    write_events(tmp_path, b"not json\n" + lines(FINISHED))
    assert glance_events(tmp_path) == (None, FINISHED, f"{EVENTS}: the first line is not an event")


def test_the_strict_reader_names_the_file_and_line_that_is_not_an_event(tmp_path: Path) -> None:
    path = write_events(tmp_path, lines(CREATED) + b'{"no": "event"}\n' + lines(FINISHED))
    with pytest.raises(ValueError, match=rf"^{path}:2: not an event: "):
        read_events_strict(tmp_path)


def test_the_strict_reader_refuses_a_torn_last_line_naming_it(tmp_path: Path) -> None:
    path = write_events(tmp_path, lines(CREATED, FINISHED) + b'{"t_s":0.3,"ev')
    with pytest.raises(ValueError, match=rf"^{path}:3: a torn line \(the process died while writing it\)$"):
        read_events_strict(tmp_path)


def test_the_strict_reader_reads_a_whole_record(tmp_path: Path) -> None:
    write_events(tmp_path, lines(CREATED, VALUE, FINISHED))
    assert read_events_strict(tmp_path) == [CREATED, VALUE, FINISHED]
    assert read_events_strict(tmp_path, values=False) == [CREATED, FINISHED]


# ------------------------------------------------------------------ summary.json
def test_a_missing_summary_is_no_problem_to_the_tolerant_reader_and_named_by_the_strict_one(
    tmp_path: Path,
) -> None:
    assert read_summary(tmp_path) == (None, None)
    with pytest.raises(ValueError, match=rf"^{tmp_path / SUMMARY}: missing "):
        read_summary_strict(tmp_path)
    with pytest.raises(FileNotFoundError):
        load_summary(tmp_path)


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("", f"{SUMMARY} is empty"),
        ("[1]", f"{SUMMARY} holds no run status"),
        ('{"status": ', f"{SUMMARY} is not valid JSON: Expecting value: line 1 column 12 (char 11)"),
    ],
)
def test_a_summary_that_is_not_a_runs_is_named_by_both_readers(
    tmp_path: Path, text: str, problem: str
) -> None:
    (tmp_path / SUMMARY).write_text(text)
    assert read_summary(tmp_path) == (None, problem)
    with pytest.raises(ValueError, match=rf"^{tmp_path / SUMMARY}: "):
        read_summary_strict(tmp_path)


def test_a_summary_that_is_not_utf8_is_named(tmp_path: Path) -> None:
    (tmp_path / SUMMARY).write_bytes(b'{"status": "\xff"}')
    assert read_summary(tmp_path) == (None, f"{SUMMARY} is not UTF-8 text")


# ------------------------------------------------------------------ frames/frames.jsonl
def test_the_frames_index_counts_a_torn_last_line(tmp_path: Path) -> None:
    (tmp_path / FRAMES_DIR).mkdir()
    frame = {"camera": "cam", "file": "cam/000000.png", "state": {}}
    frames_index(tmp_path).write_bytes(lines(frame, frame) + b'{"camera":"ca')
    assert frames_index(tmp_path) == tmp_path / FRAMES_DIR / FRAMES_INDEX
    assert read_frames_index(tmp_path) == ([frame, frame], 1)


def test_no_frames_index_is_no_frames(tmp_path: Path) -> None:
    assert read_frames_index(tmp_path) == ([], 0)


# ------------------------------------------------------------------ repair reads YAML 1.2
RECIPE = """
    name: yaml12
    vars:
      mode: on
      gain: 0o17
      rate: 1e3
    outputs:
      mode: ${vars.mode}
      gain: ${vars.gain}
      rate: ${vars.rate}
      answer: yes
      sum: ${s.sum}
    steps:
      - {id: s, use: toy.add, with: {a: 2, b: 3}}
"""


def test_repair_rebuilds_the_outputs_the_run_gave_reading_its_recipe_as_yaml_1_2(
    tmp_path: Path, plugins
) -> None:
    recipe = tmp_path / "yaml12.yaml"
    recipe.write_text(textwrap.dedent(RECIPE))
    result = run_recipe(recipe, plugins=plugins, logs_dir=tmp_path / "logs")
    assert result.status == "succeeded", result.summary["error"]
    run_dir = result.run_dir
    given = json.loads((run_dir / SUMMARY).read_text())["outputs"]
    assert given == {"mode": "on", "gain": 15, "rate": 1000.0, "answer": "yes", "sum": 5.0}
    # YAML 1.1 reads the same recipe otherwise: the case this guards against
    old = yaml.safe_load((run_dir / RESOLVED_RECIPE).read_text())
    assert old["vars"] == {"mode": True, "gain": "0o17", "rate": "1e3"} and old["outputs"]["answer"] is True
    # killed just before its end: no summary, no run_finished
    (run_dir / SUMMARY).unlink()
    events = (run_dir / EVENTS).read_bytes().splitlines(keepends=True)
    assert json.loads(events[-1])["event"] == "run_finished"
    (run_dir / EVENTS).write_bytes(b"".join(events[:-1]))
    repair_run(run_dir)
    repaired = read_summary_strict(run_dir)
    assert repaired["status"] == "killed"
    assert repaired["outputs"] == given
