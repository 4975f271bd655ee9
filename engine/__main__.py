"""``python -m microalign.engine``: the ``microalign`` command."""

from microalign.engine._cli.main import main

if __name__ == "__main__":
    raise SystemExit(main())
