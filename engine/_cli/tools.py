"""``microalign plugins``, ``schema`` and ``new``."""

from __future__ import annotations

import argparse
import json
import sys

from microalign.engine._cli.common import (
    EXIT_OK,
    plugins_for,
)


def cmd_plugins(args: argparse.Namespace) -> int:
    import shutil

    from microalign.engine._recipe.reference import describe_plugins, format_plugins, markdown_reference

    plugins = plugins_for(args.plugin)  # a disabled or hookless plugin has been warned of on stderr
    if args.markdown:
        print(markdown_reference(plugins.registry), end="")
        return EXIT_OK
    info = describe_plugins(plugins.registry, plugins.disabled, plugins.hookless)
    if args.json:
        print(json.dumps(info, indent=2))
    else:  # wrapped to a terminal's width; piped, each description whole on its line
        width = shutil.get_terminal_size().columns - 1 if sys.stdout.isatty() else None
        print(format_plugins(info, width=width))
    return EXIT_OK


def cmd_schema(args: argparse.Namespace) -> int:
    from microalign.engine._recipe.reference import recipe_schema

    print(json.dumps(recipe_schema(plugins_for(args.plugin).registry), indent=2))
    return EXIT_OK


def cmd_new(args: argparse.Namespace) -> int:
    import re

    from microalign.engine._cli.common import UsageError
    from microalign.engine._cli.templates import recipe_template
    from microalign.engine._core.errors import MicroalignError

    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_.-]*", args.name):
        raise UsageError(
            f"{args.name!r} is not a usable recipe name: start with a letter; letters, digits, _ . - only"
        )
    path = args.dir / f"{args.name}.yaml"
    if path.exists():
        raise MicroalignError(f"{path} exists already; not overwritten (choose another name or delete it)")
    args.dir.mkdir(parents=True, exist_ok=True)
    path.write_text(recipe_template(args.name), encoding="utf-8")
    print(f"wrote {path}: try `microalign validate {path}` and `microalign run {path} --dry-run`")
    return EXIT_OK
