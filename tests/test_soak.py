"""Soak, short (``make bench`` runs the long one, benchmarks/bench_soak.py): 14 consecutive
closed-loop dry runs of the alignment recipe in this process, recorded as a user's run is (run
record, ``run.rrd`` and ``frames/`` on), leave no thread, file descriptor, socket or memory
behind. Runs 1-6 are warm-up (imports, OpenCV's and Rerun's process-wide thread pools, the
simulator's bounded caches, and code paths a later seed takes first: the trimmed RSS rose 10 MB
over runs 4-7 and then stayed within 1 MB for five runs, as it does over make bench's 200);
runs 7-14 are compared.

Memory: RSS is sampled after ``gc.collect()`` and glibc's ``malloc_trim(0)``. Untrimmed, the RSS
after a run wanders by up to 20 MB either way with no leak (glibc keeps some freed frame
buffers), which a tight bound would trip on; trimmed, it grew 2 MB over 120 runs (measured). The leaks worth catching are far above ``RSS_BOUND_MB`` over the 8 compared runs: with the
recorder's Rerun clean-up off, the trimmed RSS grew 30 MB in 4 runs (and 4 OS threads a run:
the recorder opens two streams a run, the blueprint's and the run's); a run's frames kept alive
are ~58 frames of 1.2 MB, ~70 MB a run. Without ``malloc_trim`` (not glibc) the bound is the
looser ``RSS_BOUND_UNTRIMMED_MB``, and the thread count still catches a stream left behind.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import sys
import threading
import time
from pathlib import Path

import pytest
from support import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_soak import MB, SEED0, Sample, run_once, sample

pytestmark = pytest.mark.slow

RUNS = 14
WARMUP = 6
RSS_BOUND_MB = 10.0
RSS_BOUND_UNTRIMMED_MB = 40.0
FD_SLACK = 2
SETTLE_S = 15.0  # thread pools (tokio's blocking pool) let idle threads go after about 10 s


def _trim() -> bool:
    """Collect garbage and hand glibc's free heap back to the OS; False if not glibc."""
    gc.collect()
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        trim = libc.malloc_trim
    except (OSError, AttributeError, TypeError):
        return False
    trim(0)
    return True


def _settled(base: Sample) -> Sample:
    """The process once no more OS threads than in ``base`` run (or after SETTLE_S)."""
    deadline = time.monotonic() + SETTLE_S
    now = sample()
    while now.threads > base.threads and time.monotonic() < deadline:
        time.sleep(0.5)
        now = sample()
    return now


@pytest.mark.slow
def test_consecutive_recorded_runs_leak_nothing(tmp_path: Path) -> None:
    from microalign.engine._core.manager import load_plugins

    plugins = load_plugins()
    names_before = {t.name for t in threading.enumerate()}
    after: list[Sample] = []
    trimmed = True
    for k in range(RUNS):
        why, _ = run_once(SEED0 + k, tmp_path, plugins)
        assert why is None, f"run {k + 1} of {RUNS} (seed {SEED0 + k}): {why}"
        trimmed = _trim() and trimmed
        after.append(sample())
    assert not list(tmp_path.iterdir()), "run folders were not deleted"

    warm = after[WARMUP - 1]
    last = _settled(warm)
    left = {t.name for t in threading.enumerate()} - names_before
    assert not left, f"Python threads still running after the last run: {sorted(left)}"
    assert last.threads <= warm.threads, (
        f"{last.threads} OS threads after run {RUNS}, {warm.threads} after run {WARMUP}: "
        "a Rerun stream or a frames writer left behind?"
    )
    assert last.fds <= warm.fds + FD_SLACK, (
        f"open files: {warm.fds} after run {WARMUP}, {last.fds} at the end"
    )
    assert last.sockets <= warm.sockets, (
        f"sockets: {warm.sockets} after run {WARMUP}, {last.sockets} at the end"
    )

    bound = RSS_BOUND_MB if trimmed else RSS_BOUND_UNTRIMMED_MB
    rss = [s.rss / MB for s in after]
    growth = max(rss[WARMUP + 1 :]) - rss[WARMUP]  # the peak over runs 8-14 against run 7
    assert growth < bound, (
        f"RSS grew {growth:.1f} MB from run {WARMUP + 1} to the peak of runs {WARMUP + 2}-{RUNS} "
        f"(bound {bound} MB{'' if trimmed else ', untrimmed'}); after each run: "
        + ", ".join(f"{r:.1f}" for r in rss)
    )
