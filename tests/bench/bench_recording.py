"""Benchmark of the recording side of the pipeline, per storage format.

Untimed set-up: simulate one preset (default ``paper-run2``: 118 s, 2945 frame sets, 388 MB)
as mcap, sqlite3 and rosbag1. Timed, each in a fresh process, as ``visiodometry smooth``
uses a recording: ``open_recording``; the index pass (``summary()`` and ``frame_plan()``);
and a camera worker's re-open with ``camera_topics`` and one camera's ``set_frames`` with
the plan. Each is timed on the direct storage path (``visiodometry.datasets.storage``) and on the
``rosbags`` path (``visiodometry.datasets.recording._DIRECT = False``, the peer), ``--repeat``
times;
the table gives the range. Ends with exactly one line::

    recording: mcap_index_s=<f> sqlite3_index_s=<f> bag1_index_s=<f> mcap_frame_ms=<f>
    sqlite3_frame_ms=<f> bag1_frame_ms=<f> index_speedup=<f>

(one line): the direct path's best index time and worker time per frame (re-open included,
over the frames of one camera) per format, and the smallest ratio, over the formats, of the
rosbags path's index time to the direct path's (best of each). Both paths decode images
without ``rosbags``' deserialiser, and sqlite3 frames are streamed by ``rosbags`` on both,
so frame times are compared in the table only.

Run from the repository root: ``python tests/bench/bench_recording.py [--keep DIR]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

FORMATS = {"mcap": "run", "sqlite3": "run_sqlite3", "bag1": "run.bag"}

_STEP = r"""
import json, pickle, sys, time
import visiodometry.datasets.recording as R
from visiodometry.datasets import open_recording
path, what, direct, state = sys.argv[1], sys.argv[2], sys.argv[3] == "1", sys.argv[4]
R._DIRECT = direct
out = {}
if what == "index":
    t = time.perf_counter(); rec = open_recording(path); out["open"] = time.perf_counter() - t
    t = time.perf_counter(); rec.summary(); plan = rec.frame_plan(); _ = rec.wheels
    out["index"] = time.perf_counter() - t
    with open(state, "wb") as f:
        pickle.dump((rec.camera_topics, plan), f)
else:
    with open(state, "rb") as f:
        topics, plan = pickle.load(f)
    t = time.perf_counter()
    with open_recording(path, camera_topics=topics) as rec:
        n = sum(1 for _ in rec.set_frames(plan.cameras[0], plan=plan))
    out["worker"] = time.perf_counter() - t
    out["frame_ms"] = out["worker"] / n * 1e3
print(json.dumps(out))
"""


def step(path: Path, what: str, direct: bool, state: Path) -> dict[str, float]:
    env = dict(os.environ)
    cmd = [sys.executable, "-c", _STEP, str(path), what, "1" if direct else "0", str(state)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if out.returncode:
        sys.exit(f"bench_recording: {path} {what} failed:\n{out.stderr}")
    result: dict[str, float] = json.loads(out.stdout)
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--keep", metavar="DIR", help="work in DIR and keep it")
    parser.add_argument("--preset", default="paper-run2")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_recording."))
    work.mkdir(parents=True, exist_ok=True)
    print(f"work folder: {work}")
    env = dict(os.environ)
    t0 = time.perf_counter()
    for fmt, name in FORMATS.items():
        target = work / f"{args.preset}-{name}"
        if not target.exists():
            cmd = [sys.executable, "-m", "visiodometry", "simulate", str(target)]
            cmd += ["--preset", args.preset, "--format", fmt, "-q"]
            subprocess.run(cmd, env=env, check=True, capture_output=True)
    print(f"set-up (simulation, untimed): {time.perf_counter() - t0:.1f} s")

    best: dict[tuple[str, str, str], float] = {}
    print()
    heads = ("open s", "index s", "worker s", "ms/frame")
    print(f"{'format':<8} {'path':<8} " + " ".join(h.rjust(13) for h in heads))
    for fmt, name in FORMATS.items():
        path = work / f"{args.preset}-{name}"
        for direct in (True, False):
            way = "direct" if direct else "rosbags"
            runs: dict[str, list[float]] = {}
            for _ in range(args.repeat):
                state = work / f"plan-{fmt}-{way}.pickle"
                for what in ("index", "worker"):
                    for k, v in step(path, what, direct, state).items():
                        runs.setdefault(k, []).append(v)
            cells = []
            for key in ("open", "index", "worker", "frame_ms"):
                lo, hi = min(runs[key]), max(runs[key])
                best[(fmt, way, key)] = lo
                digits = 4 if key == "frame_ms" else 3
                cells.append(f"{lo:.{digits}f}-{hi:.{digits}f}".rjust(13))
            print(f"{fmt:<8} {way:<8} " + " ".join(cells))
    index_speedup = min(
        best[(f, "rosbags", "index")] / best[(f, "direct", "index")] for f in FORMATS
    )
    print(
        "recording: "
        + " ".join(f"{f}_index_s={best[(f, 'direct', 'index')]:.3f}" for f in FORMATS)
        + " "
        + " ".join(f"{f}_frame_ms={best[(f, 'direct', 'frame_ms')]:.4f}" for f in FORMATS)
        + f" index_speedup={index_speedup:.2f}"
    )
    if not args.keep:
        import shutil

        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    import _report  # tests/bench/_report.py: the figures go to docs/pages/benchmarks.md

    sys.exit(_report.run(main, "recording"))
