"""End-to-end benchmark of ``visiodometry smooth`` on the paper's two runs, and of its
memory over the length of a recording.

Untimed set-up: simulate tape images and a calibration drive and calibrate the rig from
them (``visiodometry calibrate tape`` then ``calibrate joint``, as a user would), and
simulate ``paper-run1`` and ``paper-run2`` as mcap rosbag2 recordings, and a short and a
long drive of the ``random`` preset (``--short-s``, ``--long-s``: 60 s and 600 s of robot
time by default; the long one is 2 GB and takes two minutes to simulate). Timed:
``visiodometry smooth`` on each, end to end in a fresh process (start-up, reading,
tracking, fusion, writing the outputs). Prints a table and ends with exactly one line::

    pipeline: run1_vis_heading_pct=<f> run2_vis_heading_pct=<f> run1_fused_heading_pct=<f>
    run2_fused_heading_pct=<f> realtime_factor=<f> peak_rss_mb=<f> rss_growth_mb_per_hour=<f>

(one line). ``realtime_factor`` is paper-run2's duration over the wall time of its
``smooth``, the best of ``--repeats`` runs (each in a fresh process; other load on the
machine only ever slows a run down, so the fastest is the least disturbed; all are
printed); ``peak_rss_mb`` the largest resident set of any process of the two ``smooth``
runs (each run's own, from ``wait4``). ``rss_growth_mb_per_hour`` is how much that peak
grows with the length of the recording: ``(peak_long - peak_short) / (duration_long -
duration_short) * 3600 s``, from the ``smooth`` runs of the short and the long random drive
(the same kind of drive, the same rig; durations as their ``summary.json`` states them).
Targets: both visiodometry heading errors <= 0.25 %, realtime_factor >= 30, peak_rss_mb
<= 1000 (issue 6); rss_growth_mb_per_hour <= 20 (issue 12, section 5).

Run from the repository root: ``python tests/bench/bench_pipeline.py [--keep DIR]``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def cli(*args: str, quiet: bool = True) -> tuple[float, float]:
    """Run ``visiodometry`` in a fresh process; wall seconds and the peak resident set (MB)
    of that process and its workers."""
    env = dict(os.environ)
    # as on a user's machine, modules are compiled once (by the untimed set-up runs)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    cmd = [sys.executable, "-m", "visiodometry", *args]
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        t = time.perf_counter()
        proc = subprocess.Popen(cmd, env=env, stdout=out, stderr=err, text=True)
        # wait4: this child's own resource use (its peak RSS covers its waited-for workers)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        if proc.returncode != 0:
            sys.exit(f"bench_pipeline: {' '.join(args[:2])} failed:\n{err.read()}")
        if not quiet:
            print(out.read().rstrip())
    return wall, usage.ru_maxrss / 1024.0


_SIMULATE = """
import sys
from visiodometry.datasets.simulator.presets import preset
from visiodometry.datasets.simulator.run import simulate
simulate({out!r}, preset("random", seed={seed}, duration_s={duration}), format="mcap", quiet=True)
"""


def simulate_random(out: Path, duration_s: float, seed: int) -> None:
    """A ``random`` drive of about ``duration_s`` seconds (the command line's ``simulate``
    has no duration option), in a fresh process."""
    code = _SIMULATE.format(out=str(out), seed=seed, duration=float(duration_s))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        sys.exit(f"bench_pipeline: simulating {out.name} failed:\n{proc.stderr}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--keep", metavar="DIR", help="work in DIR and keep it")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--repeats", type=int, default=3, help="timed runs of smooth on paper-run2 (best kept)"
    )
    parser.add_argument(
        "--short-s", type=float, default=60.0, help="robot time of the short random drive"
    )
    parser.add_argument(
        "--long-s", type=float, default=600.0, help="robot time of the long random drive"
    )
    args = parser.parse_args()
    if not 0 < args.short_s < args.long_s:
        parser.error("--short-s and --long-s: expected 0 < short < long")
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_pipeline."))
    work.mkdir(parents=True, exist_ok=True)
    seed = str(args.seed)
    print(f"work folder: {work}")
    t0 = time.perf_counter()
    for preset in ("tape", "calibration", "paper-run1", "paper-run2"):
        target = work / preset
        if not target.exists():
            cli("simulate", str(target), "--preset", preset, "--seed", seed, "-q")
    drives = {"short": args.short_s, "long": args.long_s}
    for duration in drives.values():
        target = work / f"random-{duration:g}s"
        if not target.exists():
            simulate_random(target, duration, args.seed)
    cli("calibrate", "tape", str(work / "tape"), "-o", str(work / "camera.yaml"))
    cli(
        "calibrate",
        "joint",
        str(work / "calibration"),
        "--rig",
        str(work / "camera.yaml"),
        "-o",
        str(work / "rig.yaml"),
        "-q",
    )
    print(f"set-up (simulation and calibration, untimed): {time.perf_counter() - t0:.1f} s")

    results = {}
    run2_walls: list[float] = []
    peak = 0.0
    for run in ("paper-run1", "paper-run2"):
        out = work / f"{run}.smooth"
        walls = run2_walls if run == "paper-run2" else []
        for _ in range(max(1, args.repeats) if run == "paper-run2" else 1):
            shutil.rmtree(out, ignore_errors=True)
            wall, rss = cli(
                "smooth", str(work / run), "--rig", str(work / "rig.yaml"), "-o", str(out), "-q"
            )
            peak = max(peak, rss)
            walls.append(wall)
        metrics = json.loads((out / "metrics.json").read_text())["methods"]
        summary = json.loads((out / "summary.json").read_text())
        results[run] = (metrics, summary["duration_s"], min(walls))
    print()
    print(f"{'run':<11} {'method':<8} {'heading %':>10} {'end mm':>8} {'ATE mm':>8}")
    for run, (metrics, _, _) in results.items():
        for m in ("vis", "wheels", "fused"):
            d = metrics[m]
            print(
                f"{run:<11} {m:<8} {d['heading_error_pct']:>10.4f} "
                f"{d['end_translation_m'] * 1e3:>8.2f} {d['ate_rmse_m_align_none'] * 1e3:>8.2f}"
            )
    for run, (_, duration, wall) in results.items():
        print(
            f"{run}: {duration:.1f} s recording, smooth took {wall:.2f} s "
            f"({duration / wall:.1f}x realtime)"
        )
    d2 = results["paper-run2"][1]
    print(
        "paper-run2 runs: "
        + ", ".join(f"{w:.2f} s ({d2 / w:.1f}x)" for w in run2_walls)
        + "; the best is kept"
    )

    # memory over the length of a recording: the same kind of drive, short and long
    growth: dict[str, tuple[float, float]] = {}  # drive -> (duration_s, peak_mb)
    for name, duration in drives.items():
        rec = work / f"random-{duration:g}s"
        out = work / f"{rec.name}.smooth"
        shutil.rmtree(out, ignore_errors=True)
        _, rss = cli("smooth", str(rec), "--rig", str(work / "rig.yaml"), "-o", str(out), "-q")
        summary = json.loads((out / "summary.json").read_text())
        growth[name] = (float(summary["duration_s"]), rss)
        print(
            f"random drive, {name}: {summary['duration_s']:.1f} s recording, "
            f"{summary['steps']} steps, peak resident set {rss:.1f} MB"
        )
    (d_short, p_short), (d_long, p_long) = growth["short"], growth["long"]
    growth_mb_h = (p_long - p_short) / (d_long - d_short) * 3600.0
    print(
        f"peak resident set growth: {p_long - p_short:+.1f} MB over "
        f"{d_long - d_short:.1f} s more recording = {growth_mb_h:.1f} MB per hour"
    )
    m1, m2 = results["paper-run1"][0], results["paper-run2"][0]
    duration2, wall2 = results["paper-run2"][1], results["paper-run2"][2]
    print(
        f"pipeline: run1_vis_heading_pct={m1['vis']['heading_error_pct']:.4f} "
        f"run2_vis_heading_pct={m2['vis']['heading_error_pct']:.4f} "
        f"run1_fused_heading_pct={m1['fused']['heading_error_pct']:.4f} "
        f"run2_fused_heading_pct={m2['fused']['heading_error_pct']:.4f} "
        f"realtime_factor={duration2 / wall2:.2f} peak_rss_mb={peak:.1f} "
        f"rss_growth_mb_per_hour={growth_mb_h:.1f}"
    )
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    import _report  # tests/bench/_report.py: the figures go to docs/pages/benchmarks.md

    sys.exit(_report.run(main, "pipeline"))
