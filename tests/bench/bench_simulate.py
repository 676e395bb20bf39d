"""Simulator speed: ``paper-run2`` (2945 frames per camera, 117.8 s) to an mcap rosbag2.

Run from the repository root: ``python tests/bench/bench_simulate.py [--quick]``.

The timed run goes in a fresh process (its peak resident memory is the one reported). A
table first compares, on a shorter run of the same preset, the output formats and image
encodings against the mcap/raw default (wall-time ratios measured here, now), and splits a
frame's cost into its stages. The last line is the one the issue asks for::

    simulate: frames=<n> seconds=<f> realtime_factor=<f> peak_rss_mb=<f>

with ``frames`` the frames per camera, ``seconds`` the wall time of the simulation,
``realtime_factor`` the simulated duration over that, ``peak_rss_mb`` the simulating
process's peak resident set size.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_CHILD = """
import json, sys, time
from visiodometry.datasets.simulator.run import simulate
from visiodometry.datasets.simulator.presets import preset
cfg = preset({preset!r}, **json.loads({overrides!r}))
res = simulate({out!r}, cfg, format={fmt!r}, image_format={image!r}, quiet=True)
print(json.dumps({{"frames": res.frames_per_camera, "wall_s": res.wall_s,
                  "duration_s": res.duration_s, "size_bytes": res.size_bytes}}))
"""


def run_child(
    out: Path, preset: str, fmt: str, image: str = "raw", **overrides: object
) -> dict[str, float]:
    """Simulate in a fresh process; returns its result and peak RSS."""
    code = _CHILD.format(
        preset=preset,
        overrides=json.dumps(overrides),
        out=str(out),
        fmt=fmt,
        image=image,
    )
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        sys.stderr.write(proc.stderr)
        raise SystemExit(f"simulation of {preset} failed")
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    res["peak_rss_mb"] = max(rss, before) / 1024.0
    return res


def stages(n: int = 150) -> dict[str, float]:
    """Milliseconds per frame of each stage (one camera, single thread, one process)."""
    import cv2
    import numpy as np

    from visiodometry.core import se2
    from visiodometry.core.rig import default_rig
    from visiodometry.datasets import messages as msgs
    from visiodometry.datasets.simulator.camera import (
        CameraRenderer,
        Sensor,
        SensorModel,
        image_motion_px,
    )
    from visiodometry.datasets.simulator.ground import GroundTexture

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    rig = default_rig()
    cam = rig.cameras[0]
    ground = GroundTexture("carpet", seed=1)
    ground.region(0, 0, 8, 8)
    renderer = CameraRenderer(cam, ground)
    sensor = Sensor(SensorModel(), 256, 256, seed=1, index=0)
    store = msgs.typestore(False)
    step = np.array([0.0025, 0.0, 0.0008])  # paper-run1 speeds
    poses = se2.accumulate(np.zeros(3), np.repeat(step[None], n, axis=0))
    t = {"tiles": 0.0, "render": 0.0, "expose": 0.0, "serialise": 0.0}
    made = ground.tiles_made
    for k in range(40):  # warm up: turned sources, first window
        renderer.ideal(se2.compose(poses[k], rig.T_robot_vis))
    for k in range(n):
        T = se2.compose(poses[k], rig.T_robot_vis)
        b = image_motion_px(cam, se2.compose(T, -0.05 * step), T, se2.compose(T, 0.05 * step))
        t0 = time.perf_counter()
        ideal = renderer.ideal(T, motion_px=b)
        t1 = time.perf_counter()
        img = sensor.expose(ideal, t_s=0.04 * k, frame=k)
        t2 = time.perf_counter()
        store.serialize_cdr(msgs.image_msg(store, 1000 + k, "cam", img), msgs.IMAGE)
        t3 = time.perf_counter()
        t["render"] += t1 - t0
        t["expose"] += t2 - t1
        t["serialise"] += t3 - t2
    # time to make the tiles this stretch needed, measured on its own (sources warm)
    n_tiles = ground.tiles_made - made
    t0 = time.perf_counter()
    for i in range(n_tiles):
        ground.tile_at(i + 1000, 3)
    t["tiles"] = time.perf_counter() - t0
    t["render"] -= t["tiles"]
    cv2.setNumThreads(threads)
    out = {k: 1e3 * v / n for k, v in t.items()}
    out["tiles made per frame"] = n_tiles / n
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="time paper-run2's first 600 frames")
    parser.add_argument("--keep", type=Path, help="keep the timed recording here")
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_simulate_"))
    try:
        print("stage costs, one camera frame, single thread (ms; tiles made per frame):")
        for name, ms in stages().items():
            print(f"  {name:<21} {ms:6.3f}")
        short = 300
        print(
            f"\nformats and encodings, paper-run2's first {short} frames per camera "
            "(fresh processes):"
        )
        print(
            f"  {'format':<8} {'images':<6} {'wall s':>7} {'x realtime':>10} "
            f"{'vs mcap/raw':>11} {'MB':>7}"
        )
        base = None
        for fmt, image in (
            ("mcap", "raw"),
            ("sqlite3", "raw"),
            ("bag1", "raw"),
            ("mcap", "png"),
            ("folder", "png"),
        ):
            out = tmp / (f"short_{fmt}_{image}" + (".bag" if fmt == "bag1" else ""))
            r = run_child(out, "paper-run2", fmt, image, n_frames=short)
            base = base or r["wall_s"]
            print(
                f"  {fmt:<8} {image:<6} {r['wall_s']:7.2f} {r['duration_s'] / r['wall_s']:10.1f} "
                f"{r['wall_s'] / base:11.2f} {r['size_bytes'] / 1e6:7.1f}"
            )
            shutil.rmtree(out, ignore_errors=True) if out.is_dir() else out.unlink(missing_ok=True)
        overrides = {"n_frames": 600} if args.quick else {}
        out = args.keep or tmp / "paper-run2"
        r = run_child(out, "paper-run2", "mcap", **overrides)
        print(
            f"\npaper-run2 to mcap: {r['frames']} frames per camera, "
            f"{r['duration_s']:.1f} s simulated in {r['wall_s']:.2f} s, "
            f"{r['size_bytes'] / 1e6:.1f} MB"
        )
        print(
            f"simulate: frames={int(r['frames'])} seconds={r['wall_s']:.3f} "
            f"realtime_factor={r['duration_s'] / r['wall_s']:.3f} "
            f"peak_rss_mb={r['peak_rss_mb']:.1f}"
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    import _report  # tests/bench/_report.py: the figures go to docs/pages/benchmarks.md

    sys.exit(_report.run(main, "simulate"))
