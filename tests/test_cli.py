"""The command line, run as a real process: start-up weight, exit codes, JSON output, plugins."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest
from support import ROOT, cli_env, run_cli

RECIPE = """
    name: cli demo
    vars: {a: 2.0}
    devices:
      stage: {use: toy.stage}
    steps:
      - {id: s, use: toy.add, with: {a: "${vars.a}", b: 1}}
      - {id: m, use: toy.move, with: {stage: stage, position_um: "${s.sum}"}}
    outputs:
      position_um: ${m.position_um}
"""


@pytest.fixture
def recipe(tmp_path):
    path = tmp_path / "r.yaml"
    path.write_text(textwrap.dedent(RECIPE))
    return path


def modules_after(args: list[str]) -> set[str]:
    code = (
        "import sys, json\nfrom microalign.engine._cli.main import main\n"
        f"try:\n    main({args!r})\nexcept SystemExit:\n    pass\n"
        "print(json.dumps(sorted(sys.modules)), file=sys.stderr)"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=cli_env(), cwd=ROOT
    )
    return set(json.loads(proc.stderr.strip().splitlines()[-1]))


def test_help_imports_nothing_heavy() -> None:
    mods = modules_after(["--help"])
    assert not {"numpy", "pydantic", "yaml", "cv2", "rerun", "scipy"} & mods


def test_validate_opens_no_device_and_imports_no_cv2_rerun_or_scipy(recipe) -> None:
    mods = modules_after(["validate", str(recipe)])
    assert not {"cv2", "rerun", "scipy"} & mods
    res = run_cli("validate", str(recipe))
    assert (res.returncode, res.stdout.strip()) == (0, f"{recipe}: ok (2 steps, 1 devices)")


def test_run_json_prints_exactly_one_object(recipe, tmp_path) -> None:
    res = run_cli(
        "run",
        str(recipe),
        "--dry-run",
        "--json",
        "--no-rrd",
        "--set",
        "vars.a=4",
        "--logs",
        str(tmp_path / "logs"),
    )
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)  # the whole of stdout is one JSON object
    assert set(out) == {"run_dir", "status", "outputs", "steps", "error"}
    assert out["status"] == "succeeded" and out["outputs"] == {"position_um": 5.0}
    assert out["steps"]["s"] == {"sum": 5.0, "count": 1}


def test_run_human_output(recipe, tmp_path) -> None:
    res = run_cli("run", str(recipe), "--dry-run", "--no-rrd", "--logs", str(tmp_path / "logs"))
    assert res.returncode == 0
    lines = res.stderr.splitlines()
    assert lines[0].startswith("running cli demo (dry run): ")
    assert [ln.split()[:2] for ln in lines[1:3]] == [["ok", "s"], ["ok", "m"]]
    assert "position_um  3" in res.stdout and "succeeded" in res.stdout


def test_set_errors_point_at_the_option(recipe) -> None:
    res = run_cli("validate", str(recipe), "--set", "vars.a=[1", "--set", "steps.nope.with.a=1")
    assert res.returncode == 2
    assert res.stderr.splitlines() == [
        "--set vars.a=[1:1:8: invalid YAML: this '[' is never closed (expected ',' or ']', but got '<stream end>' "
        "at line 1, column 3)"
    ]
    res = run_cli("validate", str(recipe), "--set", "steps.m.with.position_um=far")
    assert res.stderr.splitlines() == [
        "--set steps.m.with.position_um=far:1:1: step 'm' (toy.move): position_um: input should be a valid number "
        "(got 'far')"
    ]


def test_exit_codes_and_no_tracebacks(recipe, tmp_path) -> None:
    missing = run_cli("run", str(tmp_path / "nope.yaml"))
    assert (missing.returncode, missing.stderr.strip()) == (2, f"{tmp_path / 'nope.yaml'}:1:1: no such file")
    bad_plugin = run_cli("-p", "misspelled_plugin", "validate", str(recipe))
    assert bad_plugin.returncode == 1
    assert bad_plugin.stderr.startswith(
        "error: plugin 'misspelled_plugin': unknown hook 'microalign_register_step'"
    )
    not_there = run_cli("-p", "no_such_module", "plugins")
    assert not_there.stderr.startswith("error: cannot import plugin module 'no_such_module'")
    for res in (missing, bad_plugin, not_there):
        assert "Traceback" not in res.stdout + res.stderr


def test_plugins_lists_third_party_types() -> None:
    res = run_cli("plugins", "--json")
    info = json.loads(res.stdout)
    steps = {s["name"]: s for s in info["steps"]}
    assert {"message", "wait", "toy.add", "toy.move"} <= set(steps)
    move = {p["name"]: p for p in steps["toy.move"]["params"]}
    assert move["stage"]["device"] == "FocusStage" and move["position_um"]["required"]
    assert steps["toy.move"]["plugin"] == "toy_plugin"
    without = run_cli("plugins", "--json", MICROALIGN_PLUGINS="")
    assert "toy.add" not in {s["name"] for s in json.loads(without.stdout)["steps"]}


def test_schema_checks_each_step_type_params() -> None:
    schema = json.loads(run_cli("schema").stdout)
    rules = {r["if"]["properties"]["use"]["const"]: r["then"] for r in schema["$defs"]["Step"]["allOf"]}
    assert "toy.move" in rules and "message" in rules
    ref = rules["toy.move"]["properties"]["with"]["$ref"].rsplit("/", 1)[-1]
    assert set(schema["$defs"][ref]["required"]) == {"stage", "position_um"}


def test_unwritable_logs_folder_is_a_clear_error(recipe, tmp_path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    res = run_cli("run", str(recipe), "--dry-run", "--no-rrd", "--logs", str(blocker / "logs"))
    assert res.returncode == 1
    assert (
        res.stderr.strip() == f"error: cannot create a run folder under {blocker / 'logs'}: Not a directory"
    )


def test_the_committed_reference_is_current() -> None:
    """docs/reference.md is `microalign plugins --markdown` with the built-in plugins only; when
    a step or device type changes, regenerate it with that command."""
    res = run_cli("plugins", "--markdown", MICROALIGN_DISABLE_PLUGIN_AUTOLOAD="1", MICROALIGN_PLUGINS="")
    assert res.returncode == 0, res.stderr
    committed = (ROOT / "docs" / "reference.md").read_text(encoding="utf-8")
    assert res.stdout == committed, (
        "docs/reference.md is stale: run "
        "`MICROALIGN_DISABLE_PLUGIN_AUTOLOAD=1 microalign plugins --markdown > docs/reference.md`"
    )
    # every registered type is in it, with every parameter's description
    for name in (
        "focus",
        "select",
        "fit",
        "measure",
        "compute_alignment",
        "rotate",
        "verify",
        "calibrate",
        "sim.bench",
    ):
        assert f"### `{name}`" in committed


def test_new_recipe_writes_a_commented_recipe_that_runs(tmp_path) -> None:
    res = run_cli("new", "recipe", "first_try", "--dir", str(tmp_path))
    assert res.returncode == 0, res.stderr
    path = tmp_path / "first_try.yaml"
    text = path.read_text()
    assert text.count("\n#") >= 5 and "name: first_try" in text
    assert run_cli("validate", str(path)).returncode == 0
    out = run_cli("run", str(path), "--dry-run", "--json", "--no-rrd", "--logs", str(tmp_path / "logs"))
    assert out.returncode == 0, out.stderr
    assert out.json()["status"] == "succeeded" and set(out.json()["outputs"]) == {"focus_um", "mean_grey"}


def test_new_recipe_refuses_to_overwrite_or_a_bad_name(tmp_path) -> None:
    (tmp_path / "taken.yaml").write_text("keep me")
    res = run_cli("new", "recipe", "taken", "--dir", str(tmp_path))
    assert res.returncode == 1 and "exists already; not overwritten" in res.stderr
    assert (tmp_path / "taken.yaml").read_text() == "keep me"
    res = run_cli("new", "recipe", "../escape", "--dir", str(tmp_path))
    assert res.returncode == 2 and "'../escape' is not a usable recipe name" in res.stderr  # a usage error


def test_a_literal_dollar_brace_in_a_step_without_references(tmp_path) -> None:
    """``$${`` writes a literal ``${`` also where the step's parameters hold no reference."""
    recipe = tmp_path / "r.yaml"
    recipe.write_text(
        'name: r\nsteps:\n  - {id: m, use: message, with: {text: "costs $${vars.n}"}}\noutputs:\n  t: ${m.text}\n'
    )
    res = run_cli("run", str(recipe), "--json", "--no-rrd", "--logs", str(tmp_path / "logs"))
    assert res.json()["outputs"]["t"] == "costs ${vars.n}"


def test_a_reader_that_leaves_early_is_not_an_error() -> None:
    """``microalign schema | head -1``: the broken pipe ends the command quietly."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "microalign.engine", "schema"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=ROOT,
        env=cli_env(),
    )
    assert proc.stdout is not None and proc.stderr is not None
    first = proc.stdout.read(1)
    proc.stdout.close()  # the reader leaves, as head does
    with proc.stderr:
        err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 0
    assert first == b"{"
    assert "internal error" not in err and "Traceback" not in err
