"""Shift estimation: accuracy on textures with exact ground truth, and speed (issue 2 §4).

Run from the repository root: ``python tests/bench/bench_shifts.py [--pairs N] [--quiet]``.

Pairs are rendered from the texture photographs scikit-image ships (grass, gravel, brick)
and a plain low-texture carpet (gravel low-pass filtered to 2.5 grey levels of standard
deviation), with shifts up to 20 px, rotations up to 1 degree, motion blur up to 5 px,
0.5-1.5 grey levels of noise and a 3% lighting change
(``visiodometry.datasets.simulator.pairs``). Our tracker (its default aligned windows, and
fixed windows), cv2.phaseCorrelate, skimage's phase_cross_correlation and the paper's
integer method run on the same pairs. The last line is the summary the issue asks for.
"""

from __future__ import annotations

import argparse
import sys
import time

from visiodometry.app import shift_bench

TEXTURED = ("grass", "gravel", "brick")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=50, help="pairs per texture and condition")
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args()

    t0 = time.perf_counter()
    textures = (*TEXTURED, "carpet")
    res = shift_bench.evaluate(textures, args.pairs, seed=args.seed, quiet=args.quiet)
    print(shift_bench.table(res, textures))
    conds = tuple(shift_bench.CONDITIONS)
    textured = res.select("ours", TEXTURED, conds)
    carpet = res.select("ours", ("carpet",), conds)
    everything = res.select("ours", textures, conds)
    print()
    for m in shift_bench.METHODS:
        e = res.select(m, textures, conds)
        if len(e) and (e == e).any():
            print(
                f"{m:<12} textured rms {shift_bench.rms(res.select(m, TEXTURED, conds)):.4f} px"
                f"  carpet rms {shift_bench.rms(res.select(m, ('carpet',), conds)):.4f} px"
                f"  outliers {shift_bench.outlier_pct(e):.2f}%"
            )
    mean_nees, inside, n = shift_bench.covariance_calibration(res)
    print(
        f"covariance calibration (ours, {n} estimates): mean normalised squared error "
        f"{mean_nees:.2f} (2 if honest), {100 * inside:.1f}% inside the 95% bound"
    )
    n_invalid = sum(not v for v in res.valid)
    print(f"flagged invalid (ours): {n_invalid} of {len(res.valid)}")
    fps, fps_fixed, cv2_pps = shift_bench.speed("gravel")
    print(
        f"speed, single thread: ours {fps:.0f} frames/s (aligned windows, the default; "
        f"{fps_fixed:.0f} frames/s with fixed windows, {fps_fixed / cv2_pps:.2f}x cv2), "
        f"cv2 {cv2_pps:.0f} pairs/s"
    )
    print(f"wall time {time.perf_counter() - t0:.1f} s")
    print(
        f"shifts: textured_rms_px={shift_bench.rms(textured):.4f} "
        f"carpet_rms_px={shift_bench.rms(carpet):.4f} "
        f"outliers_pct={shift_bench.outlier_pct(everything):.2f} "
        f"frames_per_s={fps:.1f} speed_vs_cv2={fps / cv2_pps:.3f}"
    )
    return 0


if __name__ == "__main__":
    import _report  # tests/bench/_report.py: the figures go to docs/pages/benchmarks.md

    sys.exit(_report.run(main, "shifts"))
