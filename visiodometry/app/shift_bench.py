"""Accuracy and speed of shift estimation on synthetic pairs with exact ground truth.

Shared by ``tests/bench/bench_shifts.py`` (the full benchmark) and ``visiodometry demo``
(a small built-in set). Methods compared on the same pairs in the same run:

- ``ours``: :class:`visiodometry.vision.shifts.ShiftTracker`, scored against the exact midpoint
  displacement of the point it reports (``point_px``, the point the motion solve uses);
- ``ours@centre``: the same shifts scored against the displacement at the image centre,
  i.e. ignoring ``point_px`` (differs under rotation only);
- ``cv2``: ``cv2.phaseCorrelate`` with its Hann window, scored at the image centre;
- ``paper``: the paper's integer-peak phase correlation (§2.1), at the image centre;
- ``skimage``: ``skimage.registration.phase_cross_correlation`` (upsample 100), when
  scikit-image is installed.

Errors are the length of the 2-D error vector in pixels; RMS is over pairs.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.datasets.simulator import pairs
from visiodometry.vision.shifts import ShiftTracker, estimate_shift, paper_integer_shift

Array = npt.NDArray[np.float64]

#: Disturbance sets: each draws shifts up to 20 px and noise of 0.5-1.5 grey levels, plus:
CONDITIONS: dict[str, dict[str, Any]] = {
    "shift": {"max_rotation_deg": 0.0, "max_blur_px": 0.0, "lighting": 0.0},
    "rotation": {"max_blur_px": 0.0, "lighting": 0.0},  # rotation up to 1 degree
    "blur": {"max_rotation_deg": 0.0, "lighting": 0.0},  # motion blur up to 5 px
    "all": {},  # rotation, blur and a 3% lighting change with a gradient
}

METHODS = ("ours", "ours@centre", "ours-fixed", "cv2", "paper", "skimage")


@dataclass
class PairResults:
    """Per-pair estimates and errors (px) of every method."""

    texture: list[str] = field(default_factory=list)
    condition: list[str] = field(default_factory=list)
    errors: dict[str, list[float]] = field(default_factory=lambda: {m: [] for m in METHODS})
    nees: list[float] = field(default_factory=list)  # ours, normalised squared error
    valid: list[bool] = field(default_factory=list)  # ours

    def select(self, method: str, textures: Sequence[str], conditions: Sequence[str]) -> Array:
        keep = [
            i
            for i, (t, c) in enumerate(zip(self.texture, self.condition))
            if t in textures and c in conditions
        ]
        return np.array([self.errors[method][i] for i in keep], dtype=float)


def _have_skimage() -> bool:
    try:
        import skimage.registration  # noqa: F401
    except ImportError:
        return False
    return True


def evaluate(
    textures: Sequence[str],
    n_per_condition: int,
    *,
    seed: int = 2026,
    conditions: Sequence[str] = tuple(CONDITIONS),
    with_skimage: bool = True,
    quiet: bool = False,
) -> PairResults:
    """Render pairs for every texture and condition and run every method on them."""
    import cv2
    from tqdm import tqdm

    win = cv2.createHanningWindow((256, 256), cv2.CV_32F)
    use_sk = with_skimage and _have_skimage()
    if use_sk:
        from skimage.registration import phase_cross_correlation
    res = PairResults()
    jobs = [(t, c) for t in textures for c in conditions]
    bar = tqdm(total=len(jobs) * n_per_condition, disable=quiet, desc="pairs", leave=False)
    for k, (tex, cond) in enumerate(jobs):
        specs = pairs.random_specs(tex, n_per_condition, seed=seed + 1000 * k, **CONDITIONS[cond])
        for spec in specs:
            a, b = pairs.render_pair(spec)
            truth_c = np.asarray(spec.shift_px, dtype=float)
            est = estimate_shift(a, b)
            truth_p = pairs.true_shift_at(spec, est.point_px)
            e = est.shift_px - truth_p
            res.errors["ours"].append(float(np.hypot(*e)))
            res.errors["ours@centre"].append(float(np.hypot(*(est.shift_px - truth_c))))
            res.valid.append(est.valid)
            fixed = estimate_shift(a, b, windows="fixed")
            e_fixed = fixed.shift_px - pairs.true_shift_at(spec, fixed.point_px)
            res.errors["ours-fixed"].append(float(np.hypot(*e_fixed)))
            if np.all(np.isfinite(est.cov_px2)) and np.all(np.isfinite(e)):
                res.nees.append(float(e @ np.linalg.solve(est.cov_px2, e)))
            (cu, cv), _ = cv2.phaseCorrelate(a.astype(np.float32), b.astype(np.float32), win)
            res.errors["cv2"].append(float(np.hypot(cu - truth_c[0], cv - truth_c[1])))
            res.errors["paper"].append(float(np.hypot(*(paper_integer_shift(a, b) - truth_c))))
            if use_sk:
                # skimage returns the shift that registers b onto a: minus the content motion.
                sk_out = phase_cross_correlation(a, b, upsample_factor=100)  # type: ignore[no-untyped-call]
                sk = -np.asarray(sk_out[0])[::-1]
                res.errors["skimage"].append(float(np.hypot(*(sk - truth_c))))
            else:
                res.errors["skimage"].append(math.nan)
            res.texture.append(tex)
            res.condition.append(cond)
            bar.update()
    bar.close()
    return res


def rms(err: Array) -> float:
    """RMS of finite errors (NaN if none)."""
    e = err[np.isfinite(err)]
    return float(np.sqrt(np.mean(e * e))) if len(e) else math.nan


def outlier_pct(err: Array, *, limit_px: float = 1.0) -> float:
    """Percentage of errors above ``limit_px``; a missing estimate (NaN) counts as one."""
    if len(err) == 0:
        return math.nan
    bad = ~np.isfinite(err) | (err > limit_px)
    return float(100.0 * np.mean(bad))


def table(res: PairResults, textures: Sequence[str]) -> str:
    """Text table: RMS / 95th percentile / outliers per texture, condition and method."""
    methods = [m for m in METHODS if np.isfinite(res.errors[m]).any()]
    conds = [c for c in CONDITIONS if c in set(res.condition)]
    head = f"{'texture':<10} {'condition':<9}" + "".join(f"{m:>20}" for m in methods)
    lines = [head, f"{'':<20}" + "".join(f"{'rms/p95/out%':>20}" for _ in methods)]
    for tex in textures:
        for cond in [*conds, "pooled"]:
            cs = conds if cond == "pooled" else [cond]
            row = f"{tex:<10} {cond:<9}"
            for m in methods:
                e = res.select(m, [tex], cs)
                p95 = float(np.nanpercentile(e, 95)) if np.isfinite(e).any() else math.nan
                row += f"{rms(e):>8.3f}/{p95:.3f}/{outlier_pct(e):4.1f}"
            lines.append(row)
    return "\n".join(lines)


def covariance_calibration(res: PairResults) -> tuple[float, float, int]:
    """Mean normalised squared error (2 if honest), the fraction inside the 95% chi-square
    bound (5.99 for 2 degrees of freedom; 0.95 if honest) and the number of estimates."""
    n = np.asarray(res.nees, dtype=float)
    if len(n) == 0:
        return math.nan, math.nan, 0
    return float(n.mean()), float(np.mean(n <= 5.991)), len(n)


def speed(texture: str, *, n_frames: int = 60, repeats: int = 20) -> tuple[float, float, float]:
    """Single-thread throughput: our streaming tracker (frames/s) with its default aligned
    windows and with fixed windows, and ``cv2.phaseCorrelate`` (pairs/s) on the same frames,
    in short alternating rounds, best round of each (the least disturbed by other load on
    the machine).

    cv2 gets its frames already converted to float32 and its window made once (it rejects
    uint8); ours gets the raw uint8 frames and converts them itself.

    cv2.phaseCorrelate's rate depends on the allocator's state: on this machine about 1040
    pairs/s in a process that has not yet freed a large array, 1600-1700 once one has been
    (glibc then serves cv2's large temporaries from its heap instead of fresh, zeroed
    pages; our tracker's rate barely changes). Both run in the same state here, and after
    the imports and :func:`evaluate` it is cv2's fast one: the ratio is the conservative one.
    """
    import cv2

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        frames = list(pairs.frame_sequence(texture, n_frames))
        frames32 = [f.astype(np.float32) for f in frames]
        win = cv2.createHanningWindow(frames[0].shape[::-1], cv2.CV_32F)
        best = {"aligned": math.inf, "fixed": math.inf, "cv2": math.inf}
        for _ in range(repeats):
            for mode in ("aligned", "fixed"):
                tracker = ShiftTracker(windows=mode)
                t0 = time.perf_counter()
                for f in frames:
                    tracker.push(f)
                best[mode] = min(best[mode], time.perf_counter() - t0)
            t0 = time.perf_counter()
            for i in range(len(frames32) - 1):
                cv2.phaseCorrelate(frames32[i], frames32[i + 1], win)
            best["cv2"] = min(best["cv2"], time.perf_counter() - t0)
    finally:
        cv2.setNumThreads(threads)
    n = len(frames)
    return n / best["aligned"], n / best["fixed"], (n - 1) / best["cv2"]
