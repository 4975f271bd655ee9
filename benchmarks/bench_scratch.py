"""Scratch folders for the benchmarks, removed when the process ends (normally or by an exception).

A family's 200 alignments keep about 11 GB of frames; left behind by every ``make bench``, they
filled the disk of a shared machine in a few runs.
"""

from __future__ import annotations

import atexit
import shutil
import tempfile
from pathlib import Path


def scratch(prefix: str) -> Path:
    """A new temporary folder, removed with everything in it at exit."""
    path = Path(tempfile.mkdtemp(prefix=prefix))
    atexit.register(shutil.rmtree, path, True)
    return path
