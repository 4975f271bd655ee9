"""Soak: many consecutive closed-loop dry runs in one process, memory flat and nothing leaked.

The soak issue: ``recipes/align_tube_to_hole.yaml`` run ``runs`` times (200 by default) in this
one process with the real :class:`Runner`, ``dry_run=True``, recorded as a user's run is
(the run record, ``run.rrd`` and ``frames/`` all on), into a temporary
logs folder. Run ``k`` uses ``vars.seed=SEED0 + k`` (a new noise draw; the recipe is compiled
again for every run, as a long-lived process serving runs would). Each run's folder (about
100 MB) is deleted as soon as the run returns, so the disk does not fill.

The first ``warmup`` runs are warm-up: imports, OpenCV's and Rerun's thread pools, the
simulator's and the steps' bounded caches (``lru_cache``, per-thread scratch buffers) fill there.
Right after each run (its folder deleted, no forced garbage collection) the process is sampled
with psutil: RSS, OS threads (``num_threads``, which counts Rerun's native threads too), open
file descriptors (``num_fds``) and inet sockets (``net_connections``). With ``B`` the sample
after the last warm-up run and ``S_k`` the sample after measured run ``k``:

- ``soak_rss_growth_mb``: ``max_k RSS(S_k) - RSS_B``, in MB of 2**20 bytes: the peak of the
  after-run RSS over the measured runs (not the transient peak inside a run) minus ``RSS_B``,
  the median after-run RSS of the last three warm-up runs. The median because glibc keeps
  some of a run's freed frame buffers, so the RSS after a run wanders by up to 20 MB either way
  from run to run with no leak (measured: after ``gc.collect()`` and ``malloc_trim(0)`` it grew
  2 MB over 120 runs); one unlucky sample must not set the baseline;
- ``soak_rss_slope_mb_per_100``: least-squares slope of ``RSS(S_k)`` over ``k``, per 100 runs
  (a leak shows as a steady slope, a cache filling as a step that then stays flat);
- ``soak_threads_leaked``, ``soak_fds_leaked``, ``soak_sockets_leaked``: the count after the
  last run minus the count in ``B``;
- ``soak_failed_runs``: runs (warm-up included) that did not succeed or ended with the true
  hole-tube angle above ``ALIGNED_DEG``;
- ``soak_runs``: runs in all (warm-up included); ``soak_s_per_run``: mean wall time of a
  measured run (``Runner.run`` only: not the compile nor the deletion).

``python benchmarks/bench_soak.py --runs 20`` for a quick check.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
RECIPE = ROOT / "recipes" / "align_tube_to_hole.yaml"
ALIGNED_DEG = 0.05  # the recipe's tolerance_deg: what "aligned" means, judged on truth
SEED0 = 1000
MB = 2**20


@dataclass(frozen=True)
class Sample:
    """The process right after a run."""

    rss: int
    threads: int
    fds: int
    sockets: int
    names: frozenset[str]


def sample() -> Sample:
    import psutil

    p = psutil.Process()
    return Sample(
        p.memory_info().rss,
        p.num_threads(),
        p.num_fds(),
        len(p.net_connections(kind="inet")),
        frozenset(t.name for t in threading.enumerate()),
    )


def run_once(seed: int, logs: Path, plugins: Any, sets: tuple[str, ...] = ()) -> tuple[str | None, float]:
    """One recorded dry run of the alignment recipe, its folder deleted afterwards: ``(None,
    seconds)`` if it succeeded and aligned, else ``(why, seconds)``."""
    from microalign.engine import RealClock
    from microalign.engine.testing import make_runner

    runner = make_runner(
        RECIPE,
        [f"vars.seed={seed}", *sets],
        plugins=plugins,
        logs_dir=logs,
        clock=RealClock(),
        options={},  # microalign's recorder with its defaults: run.rrd written
    )
    t0 = time.perf_counter()
    result = runner.run()
    elapsed = time.perf_counter() - t0
    shutil.rmtree(result.run_dir, ignore_errors=True)
    summary = result.summary
    if result.status != "succeeded":
        return f"{result.status}: {summary.get('error')}", elapsed
    angle = summary.get("truth", {}).get("hole_tube_angle_deg")
    if not isinstance(angle, float) or angle > ALIGNED_DEG:
        return f"not aligned: true hole-tube angle {angle} deg", elapsed
    return None, elapsed


def _slope(ys: list[float]) -> float:
    n = len(ys)
    if n < 2:
        return 0.0
    mx, my = (n - 1) / 2, sum(ys) / n
    return sum((x - mx) * (y - my) for x, y in enumerate(ys)) / sum((x - mx) ** 2 for x in range(n))


def bench_soak(runs: int = 200, warmup: int = 5, every: int = 10) -> dict[str, Any]:
    """``runs`` consecutive recorded dry runs (the first ``warmup`` of them warm-up); the
    figures of the module docstring. Progress every ``every`` runs on stderr."""
    from microalign.engine import load_plugins

    if not 0 < warmup < runs:
        raise ValueError(f"need 0 < warmup ({warmup}) < runs ({runs})")
    plugins = load_plugins()
    logs = Path(tempfile.mkdtemp(prefix="microalign-bench-soak-"))
    failures: list[str] = []
    seconds: list[float] = []
    after: list[Sample] = []
    t_all = time.perf_counter()
    try:
        for k in range(runs):
            why, elapsed = run_once(SEED0 + k, logs, plugins)
            s = sample()
            after.append(s)
            if why is not None:
                failures.append(f"run {k} (seed {SEED0 + k}): {why}")
            if k >= warmup:
                seconds.append(elapsed)
            if why is not None or (k + 1) % every == 0 or k + 1 in (warmup, runs):
                print(
                    f"  soak run {k + 1:3}/{runs}: {why or 'ok'}, {elapsed:.2f} s, RSS {s.rss / MB:.1f} MB, "
                    f"{s.threads} threads, {s.fds} fds",
                    file=sys.stderr,
                    flush=True,
                )
    finally:
        shutil.rmtree(logs, ignore_errors=True)
    base, measured, last = after[warmup - 1], after[warmup:], after[-1]
    rss = [m.rss / MB for m in measured]
    rss_base = statistics.median(a.rss / MB for a in after[max(0, warmup - 3) : warmup])
    new_names = sorted(last.names - base.names)
    if new_names:
        print(f"  soak: Python threads left after the last run: {new_names}", file=sys.stderr)
    for f in failures:
        print(f"  soak: FAILED {f}", file=sys.stderr)
    return {
        "soak_runs": runs,
        "soak_failed_runs": len(failures),
        "soak_s_per_run": round(sum(seconds) / len(seconds), 3),
        "soak_total_s": round(time.perf_counter() - t_all, 1),
        "soak_rss_after_warmup_mb": round(rss_base, 1),
        "soak_rss_growth_mb": round(max(rss) - rss_base, 2),
        "soak_rss_slope_mb_per_100": round(_slope(rss) * 100, 2),
        "soak_threads_leaked": last.threads - base.threads,
        "soak_fds_leaked": last.fds - base.fds,
        "soak_sockets_leaked": last.sockets - base.sockets,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200, help="runs in all, warm-up included")
    parser.add_argument("--warmup", type=int, default=5, help="warm-up runs (not measured)")
    parser.add_argument("--every", type=int, default=10, help="progress every N runs")
    args = parser.parse_args(argv)
    figures = bench_soak(args.runs, args.warmup, args.every)
    for key, value in figures.items():
        print(f"{key:32} {value}")
    return 1 if figures["soak_failed_runs"] else 0


if __name__ == "__main__":
    sys.exit(main())
