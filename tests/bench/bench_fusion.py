"""Benchmark of fusion (issue 4 §6): a 100,000-step run through the smoother and the slip
detector, streamed step by step as an application would.

Run from the repository root (the labelled run comes from the tests' generator,
``tests/fusion/synthetic.py``)::

    python tests/bench/bench_fusion.py [--steps N] [--quiet]

A labelled run is generated first (untimed). Then its encoder readings and exteroceptive
steps are streamed into :class:`visiodometry.fusion.fuse.Fuser` (fixed-lag iSAM2 with QR, slip
detection, down-weighting), readings one second ahead of the steps, steps one at a time
through ``add_step``; the CPU time of this process (``time.process_time``) is recorded for
every 10,000 steps, so that other load on a shared machine does not distort the comparison
of the first and last 10,000 (wall time is printed too). Slip intervals are
scored against the labels. Peers in the same run: the same steps through the full-graph
iSAM2 (first 10,000 only: its cost grows with the graph) and GTSAM's default Cholesky on a
straight visiodometry-grade chain (where it fails). Ends with exactly one line::

    fusion: poses=<n> poses_per_s_first10k=<f> poses_per_s_last10k=<f> peak_rss_mb=<f>
            slip_precision=<f> slip_recall=<f> slip_attribution=<f>

(one line; wrapped here)
"""

from __future__ import annotations

import argparse
import importlib.util
import resource
import sys
import time
from pathlib import Path

import numpy as np

from visiodometry.core import se2
from visiodometry.fusion.fuse import Fuser
from visiodometry.fusion.metrics import nees, slip_scores, trajectory_metrics
from visiodometry.fusion.smoother import Smoother, SmootherError

_SYNTHETIC = Path(__file__).resolve().parents[1] / "fusion" / "synthetic.py"


def _load_generator() -> object:
    """The test suite's run generator (``tests/fusion/synthetic.py``), loaded by path: the
    benchmark runs as a script (``python tests/bench/bench_fusion.py``) and imports only the
    installed package."""
    spec = importlib.util.spec_from_file_location("visiodometry_bench_synthetic", _SYNTHETIC)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # (its dataclasses look their module up there)
    spec.loader.exec_module(module)
    return module


generate_run = _load_generator().generate_run  # type: ignore[attr-defined]


def rss_mb() -> float:
    """Peak resident set size of this process so far (Linux: ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def current_rss_mb() -> float:
    """Resident set size now (Linux /proc), to show that the smoother's memory stays flat."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except (OSError, IndexError, ValueError):
        return float("nan")
    return pages * resource.getpagesize() / 2**20


def cholesky_failure_pose(n: int = 8000) -> int | None:
    """Pose at which fixed-lag iSAM2 with Cholesky fails on a straight 12 mm-step chain."""
    cov = np.diag([3e-6, 3e-6, 1e-5]) ** 2
    rng = np.random.default_rng(0)
    sm = Smoother(mode="fixed_lag", lag_s=2.0, factorization="CHOLESKY")
    sm.start(0)
    try:
        for k in range(n):
            m = np.array([0.012, 0.0, 0.0]) + rng.normal(size=3) * np.sqrt(np.diag(cov))
            sm.add_steps(
                np.array([(k + 1) * 40_000_000]),
                ext_motion=m[None],
                ext_cov=cov[None],
                ext_valid=[True],
                wheel_motion=np.zeros((1, 3)),
                wheel_cov=np.eye(3)[None],
                wheel_valid=[False],
            )
    except SmootherError:
        return sm.n_poses
    return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    args = ap.parse_args()
    n_target = args.steps
    block = 10_000

    t0 = time.perf_counter()
    run = generate_run(duration_s=n_target / 25.0 * 1.01 + 2.0, seed=2024)
    steps = run.steps.slice(0, n_target)
    n = len(steps)
    end_ns = int(steps.stamp_ns_end[-1])
    events = tuple(e for e in run.events if e.end_ns <= end_ns)
    gen_s = time.perf_counter() - t0
    rss_after_generation = rss_mb()

    fuser = Fuser(run.wheels)
    stamps = run.encoder_stamps_ns
    lt, rt = run.left_ticks, run.right_ticks
    fed = 0
    bounds = []
    rss_marks = []
    it = range(n)
    if not args.quiet:
        from tqdm import tqdm

        it = tqdm(it, desc="fusion", unit="step", file=sys.stderr, mininterval=1.0)
    start = time.perf_counter()
    cpu_start = time.process_time()
    last = cpu_start
    for k in it:
        horizon = int(steps.stamp_ns_end[k]) + 1_000_000_000
        if fed < stamps.size and stamps[fed] <= horizon:
            upto = int(np.searchsorted(stamps, horizon + 1_000_000_000, side="right"))
            fuser.add_wheel_ticks(stamps[fed:upto], lt[fed:upto], rt[fed:upto])
            fed = upto
        fuser.add_step(
            int(steps.stamp_ns_start[k]),
            int(steps.stamp_ns_end[k]),
            steps.motion[k],
            steps.cov[k],
            bool(steps.valid[k]),
        )
        if (k + 1) % block == 0 or k + 1 == n:
            fuser.flush()
            now = time.process_time()
            bounds.append((k + 1, now - last))
            rss_marks.append(current_rss_mb())
            last = now
    total_s = time.perf_counter() - start
    total_cpu = time.process_time() - cpu_start
    res = fuser.result()

    scores = slip_scores(
        res.intervals, events, slip_free_s=run.slip_free_duration_s * n / len(run.steps)
    )
    truth = run.truth_poses[: n + 1]
    metrics = trajectory_metrics(res.trajectory.poses, truth, covariances=res.trajectory.cov)
    wheel_only = se2.accumulate(np.zeros(3), np.nan_to_num(res.wheel_motion))
    wheel_metrics = trajectory_metrics(wheel_only, truth)

    # Peers on the same machine, in the same run.
    peer_n = min(block, n)
    full = Fuser(run.wheels, mode="full")
    full.add_wheel_samples(run.samples.stamps_ns, run.samples.left_rad, run.samples.right_rad)
    t1 = time.process_time()
    for k in range(peer_n):
        full.add_step(
            int(steps.stamp_ns_start[k]),
            int(steps.stamp_ns_end[k]),
            steps.motion[k],
            steps.cov[k],
            bool(steps.valid[k]),
        )
    full.flush()
    full_rate = peer_n / (time.process_time() - t1)
    chol = cholesky_failure_pose()
    # false alarms where there is nothing to find: 30 minutes of slip-free driving
    calm = generate_run(duration_s=1800, seed=77, slip=False)
    calm_fuser = Fuser(calm.wheels)
    calm_fuser.add_wheel_samples(
        calm.samples.stamps_ns, calm.samples.left_rad, calm.samples.right_rad
    )
    calm_fuser.add_steps(calm.steps)
    calm_alarms = len(calm_fuser.result().intervals)
    # NEES where it is a fair test: the last pose of independent short runs (one long run
    # is a single, strongly correlated realisation of its random walk)
    finals = []
    for seed in range(30):
        r = generate_run(duration_s=20, seed=500 + seed, slip=False)
        f = Fuser(r.wheels)
        f.add_wheel_samples(r.samples.stamps_ns, r.samples.left_rad, r.samples.right_rad)
        f.add_steps(r.steps)
        tr = f.result().trajectory
        finals.append(float(nees(tr.poses, r.truth_poses, tr.cov)[-1]))

    first = bounds[0][0] / bounds[0][1]
    last_rate = (bounds[-1][0] - (bounds[-2][0] if len(bounds) > 1 else 0)) / bounds[-1][1]
    print(
        f"generated run: {len(run.steps)} steps, {len(events)} slip events, {gen_s:.1f} s (untimed)"
    )
    print(f"peak RSS after generating the run: {rss_after_generation:.0f} MB")
    print()
    print(f"{'steps':>8} {'poses/s (CPU)':>14} {'RSS now MB':>12}")
    prev = 0
    for (k, dt), mb in zip(bounds, rss_marks):
        print(f"{k:>8} {(k - prev) / dt:>14.0f} {mb:>12.0f}")
        prev = k
    print()
    print(
        f"streamed {n} steps in {total_s:.1f} s wall, {total_cpu:.1f} s CPU "
        f"({n / total_s:.0f} poses/s wall, {n / total_cpu:.0f} per CPU second)"
    )
    print(
        f"peer, full-graph iSAM2 (QR), first {peer_n} steps: {full_rate:.0f} poses/s (CPU), "
        f"{full_rate / first:.2f} x the fixed-lag smoother"
    )
    print(
        "peer, fixed-lag iSAM2 with Cholesky on a straight chain: "
        + (f"fails at pose {chol}" if chol else "did not fail")
    )
    print()
    print("slip detection against the labels")
    for key in (
        "n_events",
        "n_eligible",
        "n_detected",
        "precision",
        "recall",
        "attribution",
        "latency_p95_s",
        "latency_within_tolerance",
        "latency_max_s",
        "onset_error_max_s",
        "false_alarms",
        "false_alarms_per_10min",
    ):
        print(f"  {key:<24} {getattr(scores, key)}")
    print(f"  {'false alarms, 30 min slip-free':<24} {calm_alarms}")
    print("trajectory (fused | wheels only)")
    for key in (
        "ate_rmse_m_align_none",
        "rpe_rmse_m_per_m_pairs_est",
        "drift_pct",
        "heading_error_pct",
    ):
        print(f"  {key:<26} {getattr(metrics, key):.6g} | {getattr(wheel_metrics, key):.6g}")
    print(f"  {'mean NEES, this run':<24} {metrics.mean_nees:.3f} (one correlated realisation)")
    print(
        f"  {'NEES, 30 x 20 s runs':<24} {np.mean(finals):.3f} +- "
        f"{np.std(finals) / np.sqrt(len(finals)):.3f} (3 for honest covariances)"
    )
    print(
        f"  wheel factors down-weighted: {res.downweighted_steps}, replaced: {res.replaced_factors}"
    )
    print(
        f"fusion: poses={len(res.trajectory) - 1} poses_per_s_first10k={first:.1f} "
        f"poses_per_s_last10k={last_rate:.1f} peak_rss_mb={rss_mb():.1f} "
        f"slip_precision={scores.precision:.4f} slip_recall={scores.recall:.4f} "
        f"slip_attribution={scores.attribution:.4f}"
    )
    return 0


if __name__ == "__main__":
    import _report  # tests/bench/_report.py: the figures go to docs/pages/benchmarks.md

    sys.exit(_report.run(main, "fusion"))
