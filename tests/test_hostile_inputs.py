"""Hostile inputs, second round: numbers that overflow at run time, and frame sets whose files
are special, huge or of another size than their neighbours. Each gave an internal error, a hang
or a silently wrong result before; each is now an error that names the file (and line) at fault.
The recipe-file cases (alias bombs of long strings, deep expressions, huge timeouts, special
files as recipes) are in the broken-recipe corpus (tests/test_broken_recipes.py)."""

from __future__ import annotations

import json
import os
import textwrap
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from support import run_cli
from test_frames_replay import FOCUS_ON_SET, make_set

from microalign.devices.files import MAX_FRAME_PIXELS, FrameSetError, read_frame_set
from microalign.engine._core.errors import RecipeError
from microalign.engine._recipe import expr
from microalign.plugins.calibration import load_calibration

BIG = "1" + "0" * 200  # 201 digits: a number the recipe loader accepts


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("${vars.i % 2}", "cannot compute inf % 2: math domain error"),
        ("${vars.big * vars.big}", "cannot compute an integer of 201 digits * an integer of 201 digits"),
        (
            "${vars.big * vars.big * 7 / 7}",
            "cannot compute an integer of 201 digits * an integer of 201 digits",
        ),
        ("${vars.big * 1.0e200}", "the result is too large"),
    ],
)
def test_a_number_that_overflows_at_run_time_is_a_located_failure(
    tmp_path: Path, text: str, message: str
) -> None:
    recipe = tmp_path / "numbers.yaml"
    recipe.write_text(
        textwrap.dedent(
            f"""\
            name: numbers
            vars: {{i: .inf, big: {BIG}}}
            steps:
              - {{id: first, use: message, with: {{text: start}}}}
              - id: computed
                use: message
                with: {{text: "value {text}"}}
            """
        )
    )
    out = run_cli("run", str(recipe), "--dry-run", "--logs", str(tmp_path / "logs"), "--json")
    assert out.returncode == 1 and "Traceback" not in out.stderr and "internal error" not in out.stderr
    error = json.loads(out.stdout)["error"]["message"]
    assert error.startswith(f"{recipe}:7:19: cannot compute ") and message in error, error
    run_dir = Path(json.loads(out.stdout)["run_dir"])
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["error"]["message"] == error and summary["steps"] == {"first": {"text": "start"}}


def test_an_expression_that_could_overflow_the_stack_is_refused_with_its_offset() -> None:
    for src, message in [
        ("(" * 41 + "1" + ")" * 41, "expression nested deeper than 40 levels"),
        ("-" * 41 + "1", "expression nested deeper than 40 levels"),
        ("not " * 41 + "true", "expression nested deeper than 40 levels"),
        (" + ".join(["1"] * 202), "expression of more than 200 operators; split it"),
    ]:
        with pytest.raises(expr.ExprError, match=message):
            expr.parse(src)
    # at the bounds, fine
    assert expr.evaluate(expr.parse("(" * 40 + "1" + ")" * 40), lambda r: None) == 1
    assert expr.evaluate(expr.parse(" + ".join(["1"] * 201)), lambda r: None) == 201


def _run_on_set(tmp_path: Path):  # type: ignore[no-untyped-def]
    (tmp_path / "focus.yaml").write_text(FOCUS_ON_SET)
    out = run_cli("run", str(tmp_path / "focus.yaml"), "--logs", str(tmp_path / "logs"), "--json", timeout=60)
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr
    return json.loads(out.stdout)["error"]["message"]


def test_a_frame_of_another_size_among_the_sets_is_refused(tmp_path: Path) -> None:
    """One 160 x 120 frame among 320 x 240 ones moved the focus peak; now it names its file."""
    make_set(tmp_path / "captured", [float(z) for z in range(-40, 41, 4)], focus_um=6.0)
    small = np.full((120, 160), 200, np.uint8)
    cv2.imwrite(str(tmp_path / "captured" / "f011.png"), small)  # the frame at 4 um
    message = _run_on_set(tmp_path)
    assert (
        "f011.png (frames.jsonl line 12) is 160 x 120 px (uint8), but camera 'microscope''s other frames "
        "are 320 x 240 px (uint8)" in message
    )


def test_a_size_in_devices_json_that_no_frame_has_is_refused(tmp_path: Path) -> None:
    make_set(tmp_path / "captured", [float(z) for z in range(-40, 41, 4)], focus_um=6.0)
    header = {
        "format": "microalign.frames/1",
        "devices": {"microscope": {"kind": "camera", "size_px": [640, 480]}},
    }
    (tmp_path / "captured" / "devices.json").write_text(json.dumps(header))
    message = _run_on_set(tmp_path)
    assert "is 320 x 240 px, but devices.json gives camera 'microscope' size_px [640, 480]" in message


def _png_header(width: int, height: int) -> bytes:
    """A PNG that claims ``width x height`` 8-bit grey pixels (its data: one compressed row)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return len(data).to_bytes(4, "big") + kind + data + zlib.crc32(kind + data).to_bytes(4, "big")

    ihdr = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([8, 0, 0, 0, 0])
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\0" * 64))
        + chunk(b"IEND", b"")
    )


def test_a_decompression_bomb_is_refused_before_it_is_decoded(tmp_path: Path) -> None:
    make_set(tmp_path / "captured", [float(z) for z in range(-40, 41, 4)], focus_um=6.0)
    (tmp_path / "captured" / "f000.png").write_bytes(_png_header(20000, 20000))
    message = _run_on_set(tmp_path)
    assert (
        f"f000.png (frames.jsonl line 1) is a PNG of 20000 x 20000 pixels, over the {MAX_FRAME_PIXELS:,} pixel "
        "limit (a decompression bomb?)"
    ) in message


def test_a_fifo_for_a_frame_is_refused_not_waited_on(tmp_path: Path) -> None:
    """A FIFO in place of a PNG hung the run for ever."""
    make_set(tmp_path / "captured", [float(z) for z in range(-40, 41, 4)], focus_um=6.0)
    (tmp_path / "captured" / "f000.png").unlink()
    os.mkfifo(tmp_path / "captured" / "f000.png")
    message = _run_on_set(tmp_path)
    assert "f000.png (frames.jsonl line 1) is a FIFO (named pipe), not a regular file" in message


@pytest.mark.parametrize("name", ["frames.jsonl", "devices.json"])
def test_a_special_file_as_the_sets_index_is_refused(tmp_path: Path, name: str) -> None:
    make_set(tmp_path, [0.0, 1.0], focus_um=0.0)
    (tmp_path / name).unlink(missing_ok=True)
    os.mkfifo(tmp_path / name)
    with pytest.raises(
        FrameSetError, match=rf"{tmp_path / name}: is a FIFO \(named pipe\), not a regular file"
    ):
        read_frame_set(tmp_path)


@pytest.mark.parametrize(
    ("devices", "message"),
    [
        ({"stage": {"limits": "abc"}}, r"device 'stage': 'limits' must be \[low, high\] with low < high"),
        ({"stage": {"limits": [[[1]]]}}, r"device 'stage': 'limits' must be \[low, high\]"),
        ({"stage": {"limits": [10, -10]}}, r"device 'stage': 'limits' must be \[low, high\] with low < high"),
        ({"cam": {"size_px": "big"}}, r"device 'cam': 'size_px' must be \[width, height\] in whole pixels"),
        (
            {"cam": {"size_px": [-5, 3.5]}},
            r"device 'cam': 'size_px' must be \[width, height\] in whole pixels",
        ),
        ({"platform": {"stacking": "Rz"}}, r"device 'platform': 'stacking' must be \"Rx.Ry\" or \"Ry.Rx\""),
        ({"stage": 5}, r"device 'stage': a device is described by an object, not 5"),
    ],
)
def test_a_device_description_the_set_cannot_use_is_named(
    tmp_path: Path, devices: object, message: str
) -> None:
    """Bad limits and sizes gave internal errors (nothing on stdout under --json), or were used."""
    make_set(tmp_path, [0.0, 1.0], focus_um=0.0)
    (tmp_path / "devices.json").write_text(json.dumps({"format": "microalign.frames/1", "devices": devices}))
    with pytest.raises(FrameSetError, match=rf"^{tmp_path / 'devices.json'}: {message}"):
        read_frame_set(tmp_path)


def test_terminal_codes_in_a_recipe_reach_the_terminal_as_text(tmp_path: Path) -> None:
    """ANSI escapes (clear the screen, colour) and a right-to-left override in a recipe's name, a
    message and an output were printed raw: a recipe could rewrite what the operator sees."""
    recipe = tmp_path / "codes.yaml"
    recipe.write_text(
        'name: "demo\\e[31mred\\u202etxt"\n'
        "steps:\n"
        '  - {id: hi, use: message, with: {text: "say \\e[2J\\u202ehi"}}\n'
        '  - {id: bad, use: wait, with: {duration_s: "${vars.nope}"}, description: "\\e[5m"}\n'
    )
    out = run_cli("run", str(recipe), "--dry-run", "--logs", str(tmp_path / "logs"))
    shown = out.stdout + out.stderr
    assert "\x1b" not in shown and "\u202e" not in shown, shown
    assert "no variable 'nope' in vars" in shown  # the error itself, as text
    recipe.write_text(
        'name: "demo\\e[31mred\\u202etxt"\n'
        "steps:\n"
        '  - {id: hi, use: message, with: {text: "say \\e[2J\\u202ehi"}}\n'
        "outputs:\n"
        '  said: "${hi.text}"\n'
    )
    out = run_cli("run", str(recipe), "--dry-run", "--logs", str(tmp_path / "logs"))
    assert out.returncode == 0, out.stderr
    shown = out.stdout + out.stderr
    assert "\x1b" not in shown and "\u202e" not in shown, shown
    assert "running demo\\x1b[31mred\\u202etxt (dry run)" in shown
    assert "said  say \\x1b[2J\\u202ehi" in out.stdout


def test_digits_in_an_expression_are_ascii_ones() -> None:
    """``int()`` takes Arabic-Indic and other digits: ``${١٢ + 1}`` was 13."""
    with pytest.raises(expr.ExprError, match="unexpected character '١'"):
        expr.parse("١٢ + 1")
    with pytest.raises(expr.ExprError, match="unexpected character"):
        expr.parse("vars.x\u2003+ 1")  # an em space is not a space of the language


def test_a_record_with_a_deeply_nested_or_huge_number_line_is_read_not_crashed_on(tmp_path: Path) -> None:
    """``show`` and ``repair`` crashed on such a line (RecursionError; ValueError: 4300 digits)."""
    recipe = tmp_path / "r.yaml"
    recipe.write_text("name: r\nsteps:\n  - {id: hi, use: message, with: {text: hi}}\n")
    out = run_cli("run", str(recipe), "--dry-run", "--json", "--logs", str(tmp_path / "logs"))
    run_dir = Path(json.loads(out.stdout)["run_dir"])
    lines = (run_dir / "events.jsonl").read_text().splitlines()
    lines[2:2] = [
        '{"t_s":0,"event":"note","x":' + "[" * 5000 + "]" * 5000 + "}",
        '{"t_s":0,"x":' + "9" * 5000 + "}",
    ]
    (run_dir / "events.jsonl").write_text("\n".join(lines) + "\n")
    shown = run_cli("show", str(run_dir))
    assert shown.returncode == 0 and "events.jsonl: 2 line(s) are not events" in shown.stdout + shown.stderr
    (run_dir / "summary.json").unlink()
    repaired = run_cli("repair", str(run_dir))
    assert repaired.returncode == 1 and "Traceback" not in repaired.stderr
    assert (
        f"{run_dir}/events.jsonl:3: not JSON: this is not a run's own file, not repairing" in repaired.stderr
    )


def test_json_answers_even_when_no_run_folder_can_be_made(tmp_path: Path) -> None:
    recipe = tmp_path / "r.yaml"
    recipe.write_text("name: r\nsteps:\n  - {id: hi, use: message, with: {text: hi}}\n")
    (tmp_path / "file").write_text("")
    out = run_cli("run", str(recipe), "--dry-run", "--json", "--logs", str(tmp_path / "file" / "logs"))
    assert out.returncode == 1
    answer = json.loads(out.stdout)
    assert answer["status"] == "error" and answer["run_dir"] is None
    assert (
        answer["error"]["message"]
        == f"cannot create a run folder under {tmp_path / 'file' / 'logs'}: Not a directory"
    )


PRIVATE_TEXT = "hunter2"
"""What a file given as a calibration by mistake holds, which no message may show."""


@pytest.mark.parametrize(
    ("text", "what"),
    [
        (f"token {PRIVATE_TEXT}\nsecond line\n", "it is not a mapping of keys"),
        (f"- {PRIVATE_TEXT}\n- b\n", "it is not a mapping of keys"),
        (f"root:x:0:0:{PRIVATE_TEXT}:/root:/bin/bash\n", "it is not a mapping of keys"),
        (
            f"api_token: {PRIVATE_TEXT}\nuser:{PRIVATE_TEXT}:20228:0::\n",
            "it holds no `format:` or `cameras:`",
        ),
        ("", "it is empty"),
    ],
)
def test_a_file_that_is_no_calibration_file_is_refused_without_quoting_it(
    tmp_path: Path, text: str, what: str
) -> None:
    """A text file, a password file or a key given as the calibration had its first line (or
    every line, as unknown keys) printed in the error."""
    path = tmp_path / "secret.yaml"
    path.write_text(text)
    with pytest.raises(RecipeError) as caught:
        load_calibration(path)
    assert str(caught.value) == (
        f"{path}:1:1: not a calibration file ({what}); one holds `format: microalign.calibration/1`, "
        "`made:` and `cameras:`"
    )


def test_an_unreadable_calibration_is_named_not_quoted(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "secret.yaml"
    path.write_text(f"token {PRIVATE_TEXT}\n")
    path.chmod(0)
    real_open = os.open

    def refusing(file: object, flags: int, *args: object, **kwargs: object) -> int:
        if os.path.realpath(file) == str(path):  # root reads a file of mode 0: refuse it as for a user
            raise PermissionError(13, "Permission denied", str(file))
        return real_open(file, flags, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(os, "open", refusing)
    with pytest.raises(RecipeError) as caught:
        load_calibration(path)
    assert str(caught.value) == f"{path}:1:1: cannot read: Permission denied"


def test_validate_names_a_calibration_that_is_no_calibration_file_without_quoting_it(tmp_path: Path) -> None:
    (tmp_path / "secret.yaml").write_text(f"token {PRIVATE_TEXT}\n")
    recipe = tmp_path / "r.yaml"
    recipe.write_text(
        "name: r\ncalibration: ./secret.yaml\nsteps:\n  - {id: hi, use: message, with: {text: hi}}\n"
    )
    out = run_cli("validate", str(recipe))
    assert out.returncode == 2 and PRIVATE_TEXT not in out.stdout + out.stderr
    assert (
        f"{tmp_path / 'secret.yaml'}:1:1: not a calibration file (it is not a mapping of keys)" in out.stderr
    )
