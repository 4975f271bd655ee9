"""``microalign.run`` and ``microalign.load`` (docs/python.md): the command line's ``run`` and
``validate`` from Python. Their results are the CLI's ``--json`` for the same recipe and seed, a
broken recipe raises the CLI's located lines, an observer sees every step live, and ``import
microalign`` costs nothing heavy. The worked example docs/examples/python_api.py runs."""

from __future__ import annotations

import ast
import json
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from support import ROOT, cli_env, run_cli

import microalign
from microalign.engine import FakeClock, MicroalignError, PluginError, RecipeError
from microalign.engine.testing import NO_RECORDING, read_events

BROKEN = ROOT / "tests" / "fixtures" / "broken"
EXAMPLE = ROOT / "docs" / "examples" / "python_api.py"
GUIDE = ROOT / "docs" / "python.md"
USER_ENV = {"MICROALIGN_PLUGINS": "", "MICROALIGN_DISABLE_PLUGIN_AUTOLOAD": "1"}
HEAVY = ("numpy", "cv2", "rerun", "scipy", "pydantic", "yaml", "pluggy")

TOY = """\
name: api demo
vars: {a: 2.0}
devices:
  stage: {use: toy.stage}
steps:
  - {id: s, use: toy.add, with: {a: "${vars.a}", b: 1}}
  - id: loop
    repeat:
      max: 3
      until: ${m.position_um > 100}
      steps:
        - {id: m, use: toy.move, with: {stage: stage, position_um: "${s.sum}"}}
outputs:
  position_um: ${m.position_um}
"""


@pytest.fixture
def toy(tmp_path: Path) -> Path:
    path = tmp_path / "toy.yaml"
    path.write_text(TOY)
    return path


def quick(**kw: Any) -> dict[str, Any]:
    """The arguments of a quick in-process run: the toy plugin, a fake clock, no recording."""
    return {"plugins": ["toy_plugin"], "clock": FakeClock(), "options": NO_RECORDING} | kw


def cli_json(recipe: Path, logs: Path, *args: str, **env: str) -> dict[str, Any]:
    res = run_cli("run", str(recipe), "--json", "--no-rrd", "--logs", str(logs), *args, **env)
    assert res.returncode in (0, 1), res.stderr
    out: dict[str, Any] = json.loads(res.stdout)
    return out


def same(value: Any) -> Any:
    return json.loads(json.dumps(value))


# ---------------------------------------------------------------------------- import weight


def _modules(code: str) -> list[str]:
    proc = subprocess.run(
        [sys.executable, "-c", f"import sys\n{code}\nimport json\nprint(json.dumps(sorted(sys.modules)))"],
        capture_output=True,
        text=True,
        check=True,
        env=cli_env(),
        cwd=ROOT,
    )
    mods: list[str] = json.loads(proc.stdout.strip().splitlines()[-1])
    return mods


def test_import_microalign_imports_nothing_heavy() -> None:
    mods = _modules("import microalign")
    assert not set(HEAVY) & set(mods)
    assert [m for m in mods if m.startswith("microalign.")] == []  # not even the engine
    # naming the functions loads the API's module, still without the engine's weight
    mods = _modules("import microalign\nmicroalign.run, microalign.load, microalign.RunResult")
    assert not set(HEAVY) & set(mods)


def test_the_command_line_does_not_load_the_api() -> None:
    mods = _modules(
        "from microalign.engine._cli.main import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass"
    )
    assert "microalign._api" not in mods
    assert not {"numpy", "pydantic", "cv2", "rerun", "scipy"} & set(mods)


def test_the_top_level_names() -> None:
    assert set(microalign.__all__) <= set(dir(microalign))
    assert microalign.RecipeError is RecipeError
    with pytest.raises(AttributeError, match=r"module 'microalign' has no attribute 'Runner'"):
        _ = microalign.Runner  # type: ignore[attr-defined]


def _private_imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    found = []
    for node in ast.walk(tree):
        names = (
            [node.module or ""]
            if isinstance(node, ast.ImportFrom)
            else [a.name for a in node.names]
            if isinstance(node, ast.Import)
            else []
        )
        found += [f"{path.name}:{node.lineno}: {n}" for n in names if n.startswith("microalign.engine._")]
    return found


def test_the_api_uses_the_engines_public_names_only() -> None:
    files = [*sorted((ROOT / "microalign").glob("*.py")), EXAMPLE]  # not the linked folders
    assert [hit for f in files for hit in _private_imports(f)] == []


# ---------------------------------------------------------------------------- load


def test_load_describes_the_recipe(toy: Path) -> None:
    loaded = microalign.load(toy, plugins=["toy_plugin"])
    assert (loaded.name, loaded.path) == ("api demo", toy)
    assert loaded.steps == {"s": "toy.add", "loop": "repeat", "m": "toy.move"}
    assert (loaded.devices, loaded.fakes) == ({"stage": "toy.stage"}, {"stage": "toy.stage"})
    assert loaded.outputs == ("position_um",)
    assert loaded.calibration is None


def test_load_takes_a_shipped_recipe_by_name(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # no file of that name here
    loaded = microalign.load("align_tube_to_hole")
    assert loaded.path.resolve() == ROOT / "recipes" / "align_tube_to_hole.yaml"
    assert loaded.calibration is not None and loaded.calibration.name == "paper.yaml"
    with pytest.raises(RecipeError, match=r"no shipped recipe of that name \(shipped: .*measure_hole"):
        microalign.load("no_such_recipe")


@pytest.mark.parametrize(
    "overrides",
    [{"vars.a": 40}, ["vars.a=40"], "vars.a=40", {"vars.a": 40.0}],
    ids=["mapping", "texts", "one-text", "float"],
)
def test_set_takes_a_mapping_or_texts(toy: Path, overrides: Any) -> None:
    loaded = microalign.load(toy, set=overrides, plugins=["toy_plugin"])
    assert loaded.compiled.source.data["vars"]["a"] == 40


def test_set_refuses_what_is_not_data(toy: Path) -> None:
    with pytest.raises(TypeError, match=r"set=\{'vars.a': \.\.\.\}: .* is not a number"):
        microalign.load(toy, set={"vars.a": object()}, plugins=["toy_plugin"])
    with pytest.raises(TypeError, match="is not a 'PATH=VALUE' text"):
        microalign.load(toy, set=[("vars.a", 1)], plugins=["toy_plugin"])  # type: ignore[list-item]


def _expected(path: Path) -> list[str]:
    lines = []
    for line in path.read_bytes().decode("utf-8", "replace").splitlines():
        if not line.startswith("#"):
            break
        if line.startswith("# expect: "):
            lines.append(f"{path}:{line.removeprefix('# expect: ')}")
    return lines


def _corpus_with_several_problems() -> list[Path]:
    files = sorted(BROKEN.glob("*.yaml"), key=lambda p: int(p.name.split("-", 1)[0]))
    return [p for p in files if len(_expected(p)) >= 2 and "{" not in "".join(_expected(p))][:3]


@pytest.mark.parametrize("path", _corpus_with_several_problems(), ids=lambda p: p.name)
def test_a_broken_recipe_raises_every_located_problem(path: Path, tmp_path: Path) -> None:
    with pytest.raises(RecipeError) as exc:
        microalign.load(path, plugins=["toy_plugin"])
    assert str(exc.value).splitlines() == _expected(path)
    assert [str(p) for p in exc.value.problems] == _expected(path)
    with pytest.raises(RecipeError) as again:  # a run is refused the same way, and leaves no record
        microalign.run(path, dry_run=True, logs=tmp_path / "logs", **quick())
    assert str(again.value) == str(exc.value)
    assert not (tmp_path / "logs").exists() or not any((tmp_path / "logs").iterdir())


def test_a_bad_override_is_located_as_the_cli_locates_it(toy: Path) -> None:
    with pytest.raises(RecipeError) as exc:
        microalign.load(toy, set={"steps.m.with.position_um": "far"}, plugins=["toy_plugin"])
    res = run_cli("validate", str(toy), "--set", "steps.m.with.position_um=far")
    assert str(exc.value).replace('"far"', "far") == res.stderr.strip()


# ---------------------------------------------------------------------------- run


def test_a_dry_run_gives_what_the_cli_gives(toy: Path, tmp_path: Path) -> None:
    result = microalign.run(toy, dry_run=True, set={"vars.a": 5}, logs=tmp_path / "api", **quick())
    cli = cli_json(toy, tmp_path / "cli", "--dry-run", "--set", "vars.a=5")
    assert (result.status, result.ok) == ("succeeded", True)
    assert result.outputs == {"position_um": 6.0}

    def counted_apart(steps: dict) -> dict:  # toy.add counts its calls in the process it runs in
        return {k: {f: v for f, v in o.items() if f != "count"} for k, o in steps.items()}

    assert same([result.status, result.outputs, counted_apart(result.steps), result.error]) == [
        cli["status"],
        cli["outputs"],
        counted_apart(cli["steps"]),
        cli["error"],
    ]
    assert result.run_dir.parent == tmp_path / "api"
    assert result.summary["dry_run"] is True


def test_a_sim_bench_run_gives_the_clis_outputs_and_truth(tmp_path: Path) -> None:
    recipe = ROOT / "docs" / "examples" / "snapshot.yaml"
    seed = {"devices.bench.with.seed": 4}
    result = microalign.run(recipe, dry_run=True, set=seed, logs=tmp_path / "api", **quick(plugins=()))
    cli = cli_json(recipe, tmp_path / "cli", "--dry-run", "--set", "devices.bench.with.seed=4", **USER_ENV)
    assert result.status == cli["status"] == "succeeded"
    assert same(result.outputs) == cli["outputs"]
    assert same(result.steps) == cli["steps"]
    assert result.truth is not None and same(result.truth) == cli["truth"]


def test_a_failed_run_returns_its_result(tmp_path: Path) -> None:
    recipe = tmp_path / "fails.yaml"
    recipe.write_text(
        "name: fails\nsteps:\n  - {id: s, use: toy.add, with: {a: 1}}\n  - {id: f, use: toy.fail}\n"
    )
    result = microalign.run(recipe, dry_run=True, logs=tmp_path / "logs", **quick())
    assert (result.status, result.ok) == ("failed", False)
    assert result.error is not None and "the circle fit is degenerate" in result.error["message"]
    assert result.steps["s"]["sum"] == 1.0
    assert read_events(result.run_dir)[-1]["status"] == "failed"


def test_the_defaults_are_the_command_lines(
    toy: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A real run (the toy stage is simulated: it needs no fake), records under $MICROALIGN_LOGS,
    and the Rerun recording written."""
    monkeypatch.setenv("MICROALIGN_LOGS", str(tmp_path / "logs"))
    result = microalign.run(toy, plugins=["toy_plugin"], clock=FakeClock())
    assert result.status == "succeeded", result.error
    assert result.summary["dry_run"] is False
    assert result.run_dir.parent == tmp_path / "logs"
    assert (result.run_dir / "run.rrd").is_file()


def _nowhere(tmp_path: Path) -> dict[str, str]:
    """The hardware recipe's serial ports, pointed where no device can be: a test never opens one."""
    return {
        "vars.manipulator_port": str(tmp_path / "no-port-0"),
        "vars.zaber_port": str(tmp_path / "no-port-1"),
    }


@pytest.mark.slow
def test_a_real_run_is_pre_flighted_as_the_cli_does(tmp_path: Path) -> None:
    """The shipped hardware recipe with a real focus stage's travel cut short: the dry run on the
    simulated bench moves beyond it, and the run is refused before any port is opened."""
    hardware = ROOT / "recipes" / "align_tube_to_hole.hardware.yaml"
    logs = tmp_path / "logs"
    with pytest.raises(MicroalignError) as exc:
        microalign.run(
            hardware,
            set={"devices.focus_L.with.limits_um": [-5000, 100], **_nowhere(tmp_path)},
            logs=logs,
            **quick(plugins=()),
        )
    assert re.fullmatch(
        r"pre-flight on the simulated bench: step 'hole_seen_L' \(select\): device 'focus_L': move_to\(.*\): "
        r".* um is outside the limits \[-5000, 100\] um of the real device; nothing moved\. "
        r"No device was opened \(preflight=False skips this check\)",
        str(exc.value),
    ), exc.value
    assert not logs.exists() or not any(logs.iterdir())


@pytest.mark.slow
def test_a_real_run_within_the_limits_goes_on_to_the_real_devices(tmp_path: Path) -> None:
    hardware = ROOT / "recipes" / "align_tube_to_hole.hardware.yaml"
    result = microalign.run(hardware, set=_nowhere(tmp_path), logs=tmp_path / "logs", **quick(plugins=()))
    assert (result.status, result.summary["dry_run"]) == ("failed", False)
    assert result.error is not None and result.error["kind"] == "TransportError", result.error
    assert "no-port-0: no such serial port" in result.error["message"]


class Watcher:
    """An observer, as a notebook writes one."""

    def __init__(self) -> None:
        self.seen: list[tuple[str, str, int]] = []
        self.values = 0

    @microalign.hookimpl
    def microalign_step_started(self, step: Any) -> None:
        self.seen.append(("started", step.id, step.seq))

    @microalign.hookimpl
    def microalign_step_finished(self, step: Any, result: Any) -> None:
        self.seen.append((result.status, step.id, step.seq))

    @microalign.hookimpl
    def microalign_value_logged(self) -> None:
        self.values += 1


def test_an_observer_sees_every_step_live(toy: Path, tmp_path: Path) -> None:
    watcher = Watcher()
    result = microalign.run(toy, dry_run=True, logs=tmp_path, observers=[watcher], **quick())
    finished = [(e["step"], e["seq"]) for e in read_events(result.run_dir) if e["event"] == "step_finished"]
    assert len(finished) == 4  # s, then m three times (the loop never converges at 3 um)
    assert watcher.seen == [x for step, seq in finished for x in (("started", step, seq), ("ok", step, seq))]
    assert watcher.values == sum(1 for e in read_events(result.run_dir) if e["event"] == "value")
    # registered for that run only
    again = microalign.run(toy, dry_run=True, logs=tmp_path, **quick())
    assert again.ok and len(watcher.seen) == 8


def test_an_observer_without_hooks_or_with_a_misspelled_one_is_refused(toy: Path, tmp_path: Path) -> None:
    class Nothing:
        def microalign_step_finished(self) -> None: ...  # not marked: pluggy would skip it silently

    class Misspelled:
        @microalign.hookimpl
        def microalign_step_finshed(self) -> None: ...

    with pytest.raises(PluginError, match=r"observer 0 \(Nothing\) implements no hook: mark its methods"):
        microalign.run(toy, dry_run=True, logs=tmp_path / "logs", observers=[Nothing()], **quick())
    with pytest.raises(PluginError, match="microalign_step_finshed"):
        microalign.run(toy, dry_run=True, logs=tmp_path / "logs", observers=[Misspelled()], **quick())
    assert not (tmp_path / "logs").exists()  # refused before any record


# ---------------------------------------------------------------------------- the guide


def test_the_guide_shows_the_example_whole() -> None:
    blocks = re.findall(r"```python\n(.*?)```", GUIDE.read_text(encoding="utf-8"), flags=re.S)
    shown = [b for b in blocks if b.startswith("# docs/examples/python_api.py\n")]
    assert shown == [EXAMPLE.read_text(encoding="utf-8")]


@pytest.mark.slow
def test_the_example_runs(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, str(EXAMPLE)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=cli_env(**USER_ENV, TMPDIR=str(tmp_path)),
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0] == "snapshot: steps ['shot', 'report'], devices ['bench', 'cam_L']"
    assert lines[1].startswith(f"{EXAMPLE.parent / 'snapshot.yaml'}:") or lines[1].startswith("--set ")
    assert "  shot (grab): ok in " in proc.stdout
    assert any(line.startswith("succeeded {'mean_grey': ") for line in lines)
    assert os.listdir(tmp_path)  # its records went to the scratch folder


def test_the_guide_is_linked_from_the_readme() -> None:
    assert "[docs/python.md](docs/python.md)" in (ROOT / "README.md").read_text(encoding="utf-8")


def test_the_checkouts_microalign_folder_is_the_installed_packages_shape() -> None:
    """microalign/ holds the API and links the engine, plugins, devices and recipes into it, so
    that tools reading the package from the file system (import-linter) see one tree."""
    top = ROOT / "microalign"
    for name in ("engine", "plugins", "devices", "recipes"):
        link = top / name
        assert link.is_symlink() and link.resolve() == ROOT / name, link
    import microalign.engine

    assert Path(microalign.engine.__file__).resolve() == ROOT / "engine" / "__init__.py"
