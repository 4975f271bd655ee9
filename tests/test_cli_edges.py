"""Rough edges of the command line a newcomer hit: ``replay`` takes a run id as ``show`` does,
``plugins`` never cuts a description and lists the fields of nested parameter types, and the
``select`` step's ``detector`` description names every detector."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import urllib.parse
import urllib.request
from pathlib import Path
from typing import get_args

import pytest
from support import ROOT, cli_env, run_cli

from microalign.engine._core.manager import load_plugins
from microalign.engine._recipe.reference import describe_plugins, format_plugins, markdown_reference

MOVE = (
    "Move a manipulator to a position, by a displacement, or along a direction; the target is "
    "checked against the manipulator's limits before anything moves."
)

# ------------------------------------------------------------------ replay RUN: a run id too


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A logs folder with a bench_tour run recorded (run.rrd) and one without recording or frames."""
    logs = tmp_path_factory.mktemp("logs")
    for extra in ((), ("--no-rrd", "--no-frames")):
        out = run_cli("run", "recipes/bench_tour.yaml", "--dry-run", "--logs", str(logs), "--json", *extra)
        assert out.returncode == 0, out.stderr
    return logs


def runs_in(logs: Path) -> tuple[Path, Path]:
    """``(recorded, bare)``: the run with run.rrd and the one without."""
    (recorded,) = [p for p in logs.iterdir() if (p / "run.rrd").is_file()]
    (bare,) = [p for p in logs.iterdir() if (p / "summary.json").is_file() and p != recorded]
    return recorded, bare


def run_id(run_dir: Path) -> str:
    return str(json.loads((run_dir / "summary.json").read_text())["run_id"])


def test_replay_web_serves_the_run_a_prefix_of_its_id_names(logs: Path, rerun_home: Path) -> None:
    recorded, _ = runs_in(logs)
    prefix = run_id(recorded)[:4]
    assert run_cli("show", prefix, "--logs", str(logs)).returncode == 0  # show takes it: so must replay
    with subprocess.Popen(
        [sys.executable, "-m", "microalign.engine", "replay", prefix, "--web", "--logs", str(logs)],
        cwd=ROOT,
        env=cli_env(HOME=str(rerun_home)),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    ) as proc:
        try:
            assert proc.stdout is not None and proc.stderr is not None
            url = proc.stdout.readline().strip()
            assert url.startswith("http://127.0.0.1:"), f"replay printed {url!r}"
            data_url = urllib.parse.parse_qs(urllib.parse.urlsplit(url).query)["url"][0]
            assert data_url.startswith("http://127.0.0.1:")
            with urllib.request.urlopen(data_url, timeout=30) as served:  # noqa: S310 (checked above)
                assert served.read() == (recorded / "run.rrd").read_bytes()
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    assert proc.returncode == 0


def test_replay_finds_the_run_under_logs_or_microalign_logs(logs: Path) -> None:
    _, bare = runs_in(logs)
    no_rrd = f"error: {bare}: no recording (run.rrd) in the run's folder (run with --no-rrd?)\n"
    by_option = run_cli("replay", run_id(bare), "--logs", str(logs))
    assert (by_option.returncode, by_option.stderr) == (1, no_rrd)
    by_env = run_cli("replay", run_id(bare)[:5], "--web", MICROALIGN_LOGS=str(logs))
    assert (by_env.returncode, by_env.stderr) == (1, no_rrd)
    again = run_cli("replay", run_id(bare)[:5], "--reexecute", "--logs", str(logs))  # the same lookup
    assert again.returncode == 1
    assert again.stderr.startswith(f"error: {bare}: the run kept no frames")


def test_replay_refuses_an_unknown_or_ambiguous_id_naming_it_and_the_logs(tmp_path: Path, logs: Path) -> None:
    recorded, bare = runs_in(logs)
    taken = {run_id(recorded)[0], run_id(bare)[0]}
    first = next(c for c in "0123456789abcdef" if c not in taken)
    here = tmp_path / "logs"
    for stamp, rid in (("20200101-000000", f"{first}00001"), ("20200101-000001", f"{first}00002")):
        folder = here / f"{stamp}-fake-{rid}"
        folder.mkdir(parents=True)
        (folder / "events.jsonl").write_text("")
    ambiguous = run_cli("replay", first, "--web", "--logs", str(here))
    assert ambiguous.returncode == 2
    assert ambiguous.stderr == (
        f"error: run {first!r} is ambiguous: 2 runs under {here} match (20200101-000001-fake-{first}00002, "
        f"20200101-000000-fake-{first}00001); give more of the id\n"
    )
    unknown = run_cli("replay", "zzzz", "--logs", str(here))
    assert unknown.returncode == 2
    assert unknown.stderr == (
        f"error: no run 'zzzz' under {here}: not a path, nor the start of a run id or folder name there "
        "(`microalign runs` lists them)\n"
    )
    nowhere = run_cli("replay", "abc", "--logs", str(tmp_path / "nowhere"))
    assert nowhere.returncode == 2 and f"there are no run records at {tmp_path / 'nowhere'}" in nowhere.stderr
    for res in (ambiguous, unknown, nowhere):
        assert "Traceback" not in res.stderr and res.stdout == ""


def test_replay_still_takes_a_rrd_file_or_a_run_folder(logs: Path, tmp_path: Path) -> None:
    _, bare = runs_in(logs)
    folder = run_cli("replay", str(bare))
    assert folder.returncode == 1 and folder.stderr.startswith(f"error: {bare}: no recording")
    not_a_run = tmp_path / "empty"
    not_a_run.mkdir()
    refused = run_cli("replay", str(not_a_run))
    assert refused.returncode == 2
    assert refused.stderr == (
        f"error: {not_a_run} is not a run folder: it holds neither events.jsonl nor summary.json\n"
    )


# ------------------------------------------------------------------ plugins: whole descriptions


@pytest.fixture(scope="module")
def info() -> dict:
    res = run_cli("plugins", "--json")
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


def test_plugins_gives_whole_descriptions(info: dict) -> None:
    steps = {s["name"]: s for s in info["steps"]}
    assert steps["move"]["description"] == MOVE
    assert steps["confirm"]["description"].endswith("is refused before any device opens.")
    devices = {d["name"]: d for d in info["devices"]}
    assert devices["sim.focus_stage"]["description"].endswith("positive away from the camera).")
    for entry in info["steps"] + info["devices"]:  # each ends where a sentence ends
        assert entry["description"].rstrip(")").endswith((".", "?", "!")), entry["name"]
    text = run_cli("plugins").stdout
    assert f"\n    {MOVE}\n" in text  # piped: whole, on one line
    markdown = run_cli("plugins", "--markdown").stdout
    assert f"### `move`\n\n{MOVE}\n" in markdown


def test_plugins_wraps_to_a_terminal_without_cutting(info: dict) -> None:
    text = format_plugins(info, width=72)
    lines = text.splitlines()
    assert all(len(line) <= 72 for line in lines if " " in line.strip())
    start = lines.index("  move  [microalign.plugins.steps.core]") + 1
    wrapped = []
    for line in lines[start:]:
        if line.strip() == "params:":
            break
        assert line.startswith("    ")
        wrapped.append(line.strip())
    assert len(wrapped) > 1 and " ".join(wrapped) == MOVE


def test_plugins_lists_the_fields_of_nested_parameter_types(info: dict) -> None:
    steps = {s["name"]: s for s in info["steps"]}
    region = next(p for p in steps["select"]["params"] if p["name"] == "region")
    assert region["fields_path"] == "region"
    fields = {f["name"]: f for f in region["fields"]}
    assert set(fields) == {"box_px", "inside", "outside"}
    assert fields["box_px"] == {
        "name": "box_px",
        "type": "[integer, integer, integer, integer] | null",
        "required": False,
        "description": "(u0, v0, u1, v1): a half-open pixel box.",
        "default": None,
    }
    inside = {f["name"]: f for f in fields["inside"]["fields"]}
    assert inside["radius_px"]["required"] and inside["radius_px"]["type"] == "number"
    assert fields["inside"]["fields_path"] == "region.inside"
    view = next(p for p in steps["measure"]["params"] if p["name"] == "cameras")
    assert view["fields_path"] == "cameras.<name>"  # each camera of the map
    camera = next(f for f in view["fields"] if f["name"] == "camera")
    assert camera["device"] == "Camera" and camera["default"] is None
    text = run_cli("plugins").stdout
    select = text[text.index("\n  select  ") :]
    assert "\n      region: Region | null = None  Where the detector looks.\n        box_px: " in select
    assert "\n          radius_px: number  Radius, px.\n" in select
    markdown = run_cli("plugins", "--markdown").stdout
    assert (
        "| `cameras.<name>.camera` | string \\| null (device: Camera) | `None` | The camera device these "
        "points are on" in markdown
    )
    assert "| `region.inside.radius_px` | number | required | Radius, px. |" in markdown


def test_markdown_reference_matches_the_listing(info: dict) -> None:
    """The same descriptions and fields in the Markdown as in the listing, built in process."""
    plugins = load_plugins([])
    described = describe_plugins(plugins.registry)
    assert described["disabled"] == [] and described["no_hooks"] == []
    markdown = markdown_reference(plugins.registry)
    for step in described["steps"]:
        assert f"### `{step['name']}`\n\n{step['description']}\n" in markdown


# ------------------------------------------------------------------ select: every detector named


def test_the_detector_description_names_every_detector(info: dict) -> None:
    from microalign.plugins.steps.select import Detector, SelectParams

    description = SelectParams.model_fields["detector"].description or ""
    allowed = get_args(Detector)
    assert "hole_position" in allowed
    for name in allowed:
        assert name in description.replace(",", " ").replace(".", " ").split(), name
    select = next(s for s in info["steps"] if s["name"] == "select")
    detector = next(p for p in select["params"] if p["name"] == "detector")
    assert detector["description"] == description
