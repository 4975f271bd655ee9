"""``microalign recipes``: the shipped recipes and calibration files, listed, shown or copied."""

from __future__ import annotations

import argparse
import json
import shutil
import sys

from microalign.engine._cli.common import EXIT_OK, UsageError


def cmd_recipes(args: argparse.Namespace) -> int:
    from microalign.engine._recipe import shipped

    if args.action == "list":
        if args.name is not None:
            raise UsageError(
                f"recipes list takes no name (got {args.name!r}); try `recipes show {args.name}`"
            )
        recipes = shipped.shipped_recipes()
        calibrations = shipped.calibration_names()
        if args.json:
            print(
                json.dumps(
                    {
                        "recipes": [
                            {"name": r.name, "description": r.description, "path": str(r.path)}
                            for r in recipes
                        ],
                        "calibrations": [
                            {"name": n, "path": str(shipped.shipped_calibration(n))} for n in calibrations
                        ],
                    },
                    indent=2,
                )
            )
            return EXIT_OK
        width = max((len(r.name) for r in recipes), default=0)
        print("recipes (microalign run NAME; microalign recipes copy NAME DIR to start your own):")
        for r in recipes:
            print(f"  {r.name:{width}}  {r.description}")
        print("calibrations (a recipe's calibration: NAME):")
        for name in calibrations:
            print(f"  {name}")
        print(f"installed in {shipped.shipped_dir()}")
        return EXIT_OK
    if args.name is None:
        raise UsageError(f"recipes {args.action}: give a recipe's name ({', '.join(shipped.recipe_names())})")
    try:
        source = shipped.shipped_recipe(args.name)
    except shipped.NotShipped as exc:
        raise UsageError(str(exc)) from None
    if args.action == "show":
        sys.stdout.write(source.read_text(encoding="utf-8"))
        return EXIT_OK
    if not args.dir.is_dir():
        raise UsageError(f"recipes copy: {args.dir} is not a folder")
    target = args.dir / source.name
    if target.exists() and not args.force:
        raise UsageError(f"{target} exists already; not overwritten (--force overwrites it)")
    shutil.copyfile(source, target)
    print(f"wrote {target} (from the shipped {source.stem}); run it with: microalign run {target}")
    return EXIT_OK
