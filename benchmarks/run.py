"""`make bench`: speed and accuracy figures, printed and written to logs/bench.json.

Timings compared with each other are measured side by side in this one process (interleaved
rounds, best of several), so machine noise affects both sides alike.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

from bench_scratch import scratch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

N_STEPS = 10_000


def _recipe(path: Path, use: str, n: int) -> Path:
    lines = [f"name: bench-{use}", "steps:"]
    lines += [f"  - {{id: s{i}, use: {use}}}" for i in range(n)]
    path.write_text("\n".join(lines) + "\n")
    return path


def engine_overhead() -> dict[str, float]:
    from bench_plugin import measure, noop

    from microalign.engine import RealClock, StepContext, StepInfo, StepLogger, load_plugins
    from microalign.engine.testing import make_runner

    plugins = load_plugins(["bench_plugin"])
    tmp = scratch("microalign-bench-")

    def engine(use: str, n: int) -> float:
        runner = make_runner(
            _recipe(tmp / f"{use}.yaml", use, n), plugins=plugins, logs_dir=tmp / "logs", clock=RealClock()
        )
        t0 = time.perf_counter()
        result = runner.run()
        elapsed = time.perf_counter() - t0
        if result.status != "succeeded":
            raise RuntimeError(f"benchmark run failed: {result.summary['error']}")
        return elapsed

    def plain(kind, n: int) -> float:
        ctx = StepContext(StepInfo("s", kind.name, 0), {}, None, StepLogger(lambda v: None), tmp)  # type: ignore[arg-type]
        params = kind.params()
        t0 = time.perf_counter()
        for _ in range(n):
            kind.run(ctx, params)
        return time.perf_counter() - t0

    rounds = 5
    e_noop, p_noop, e_meas, p_meas = [], [], [], []
    n_meas = 1_000
    for _ in range(rounds):
        e_noop.append(engine("bench.noop", N_STEPS))
        p_noop.append(plain(noop, N_STEPS))
        e_meas.append(engine("bench.measure", n_meas))
        p_meas.append(plain(measure, n_meas))
    # each round runs the engine and the plain loop back to back: the median of the per-round
    # figures is robust to the other tenants of a shared machine
    overhead_us = statistics.median((e - p) / N_STEPS * 1e6 for e, p in zip(e_noop, p_noop, strict=True))
    ratio = statistics.median(e / p for e, p in zip(e_meas, p_meas, strict=True))
    return {
        "engine_overhead_us_per_step": round(overhead_us, 2),
        "engine_ratio_vs_plain": round(ratio, 4),
        "engine_measure_step_ms": round(statistics.median(p_meas) / n_meas * 1e3, 3),
    }


def cli_help() -> dict[str, float]:
    exe = Path(sys.executable).parent / "microalign"
    times = []
    for _ in range(10):
        t0 = time.perf_counter()
        subprocess.run([str(exe), "--help"], check=True, capture_output=True)
        times.append(time.perf_counter() - t0)
    return {"cli_help_s": round(statistics.median(times), 4)}


def render() -> dict[str, float]:
    try:
        from bench_sim import bench_render
    except ImportError:
        return {}
    return bench_render()


def pipeline() -> dict[str, object]:
    from bench_pipeline import bench_autofocus, bench_dryrun, bench_families, bench_pipeline, bench_selfcal

    figures: dict[str, object] = {}
    figures.update(bench_autofocus())
    figures.update(bench_dryrun())
    figures.update(bench_pipeline())
    figures.update(bench_families())
    figures.update(bench_selfcal())
    return figures


def serial() -> dict[str, float]:
    from bench_serial import bench_emulated_run, bench_position_reads

    return {**bench_position_reads(), **bench_emulated_run()}


def control() -> dict[str, float]:
    from bench_control import bench_checkpoint, bench_cycles, bench_roundtrip

    return {**bench_checkpoint(), **bench_roundtrip(), **bench_cycles()}


def soak() -> dict[str, object]:
    from bench_soak import bench_soak

    return bench_soak()


TARGETS = {
    "pose_error_mean_deg": ("<=", 0.05),
    "pose_error_max_deg": ("<=", 0.1),
    "align_residual_true_deg": ("<=", 0.05),
    "align_iterations_max": ("<=", 3),
    "pipeline_failed_scenes": ("<=", 0),
    "frames_per_alignment_max": ("<=", 70),
    "compute_ms_per_frame": ("<=", 30.0),
    "dryrun_align_s": ("<=", 5.0),
    "calib_axis_error_deg": ("<=", 0.02),
    "calib_scale_error_pct": ("<=", 0.05),
    "selfcal_pose_error_mean_deg": ("<=", 0.05),
    "selfcal_failed_scenes": ("<=", 0),
    "autofocus_frames": ("<=", 12),
    "autofocus_error_dof": ("<=", 0.1),
    "engine_overhead_us_per_step": ("<=", 50.0),
    "engine_ratio_vs_plain": ("<=", 1.05),
    "cli_help_s": ("<=", 0.15),
    "render_ms_per_frame": ("<=", 30.0),
    "emulated_align_true_deg": ("<=", 0.05),
    "control_checkpoint_ns": ("<=", 2000.0),
    "ctl_roundtrip_ms": ("<=", 20.0),
    "control_pause_latency_ms_max": ("<=", 500.0),
    "control_outputs_changed": ("<=", 0),
    "soak_rss_growth_mb": ("<=", 20.0),
    "soak_failed_runs": ("<=", 0),
    "soak_threads_leaked": ("<=", 0),
    "soak_fds_leaked": ("<=", 0),
    "soak_sockets_leaked": ("<=", 0),
}


def _family_target(key: str) -> tuple[str, float] | None:
    """Each image family is held to the same targets: pose error mean 0.02 and max 0.05 deg,
    the true residual 0.05 deg within 3 iterations and 70 frames, no scene failed."""
    if not key.startswith("family_"):
        return None
    for suffix, target in (
        ("_pose_error_mean_deg", 0.02),
        ("_pose_error_max_deg", 0.05),
        ("_residual_true_max_deg", 0.05),
        ("_iterations_max", 3),
        ("_frames_max", 70),
        ("_failed_scenes", 0),
    ):
        if key.endswith(suffix):
            return ("<=", target)
    return None


def main() -> int:
    figures: dict[str, object] = {}
    for part in (engine_overhead, cli_help, render, pipeline, serial, control, soak):
        print(f"bench: {part.__name__} ...", file=sys.stderr, flush=True)
        figures.update(part())
    versions = {}
    for dist in ("microalign", "pydantic", "pluggy", "numpy", "opencv-python-headless", "rerun-sdk"):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = None
    figures["machine"] = {
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "packages": versions,
    }
    figures["when"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    out = ROOT / "logs" / "bench.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(figures, indent=2) + "\n")
    failed = 0
    for key, value in figures.items():
        if key in ("machine", "when"):
            continue
        target = TARGETS.get(key) or _family_target(key)
        verdict = ""
        if target is not None:
            ok = value <= target[1]  # type: ignore[operator]
            failed += not ok
            verdict = f"  (target {target[0]} {target[1]}: {'ok' if ok else 'MISSED'})"
        print(f"{key:32} {value}{verdict}")
    print(f"written to {out}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
