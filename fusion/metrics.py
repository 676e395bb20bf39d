"""Trajectory and slip-detection metrics.

Trajectory metrics compare an estimate with ground truth at the same stamps (``(n, 3)``
poses ``(x, y, theta)``, row ``k`` of both at the same time):

* percentage heading error (paper §4.2): ``|e_theta| / sum(tau) * 100``, with ``e_theta``
  the error of the cumulative (unwrapped) heading change from start to end and ``sum(tau)``
  the total angle turned by the ground truth, ``sum |dtheta|`` over the steps (the paper's
  runs turn one way only, where this equals its start-to-end heading change);
* end-pose error: the start-to-end relative pose of the estimate against the truth's
  (translation in m, heading in rad), what the paper's survey measures (§4.1);
* ATE: evo's APE on the translation part, RMSE of ``|p_est - p_gt|`` after an alignment:
  ``origin`` (default; evo's ``--align_origin``: the estimate's first pose is moved onto
  the truth's), ``se2`` (evo's ``--align`` in the plane: least-squares rotation and
  translation of the positions, Umeyama/Horn without scale) or ``none``;
* RPE per metre: evo's RPE, translation part, with ``--delta 1 --delta_unit m``: pairs of
  poses one metre of ground-truth path apart (evo's ``filter_pairs_by_path``, consecutive
  pairs), error ``(Q_i^-1 Q_j)^-1 (P_i^-1 P_j)``, RMSE of its translation (m per metre);
* drift: end position error (after origin alignment) over the path length, in %;
* NEES: ``delta^T P^-1 delta`` with ``delta = Log(est^-1 gt)`` in the estimate's local
  coordinates (GTSAM's convention for marginals); for honest covariances its mean is 3.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from calibration import se2
from calibration.errors import InputError
from fusion.slip import SlipInterval
from fusion.stats import chi2_isf

Array = npt.NDArray[np.float64]

ALIGNMENTS = ("origin", "se2", "none")


def _pair(est: npt.ArrayLike, gt: npt.ArrayLike) -> tuple[Array, Array]:
    e = np.asarray(est, dtype=float)
    g = np.asarray(gt, dtype=float)
    if e.ndim != 2 or e.shape[1] != 3 or e.shape != g.shape or e.shape[0] < 2:
        raise InputError(
            f"metrics: estimate {e.shape} and ground truth {g.shape} must both be (n >= 2, 3)"
        )
    if not (np.isfinite(e).all() and np.isfinite(g).all()):
        raise InputError("metrics: poses must be finite")
    return e, g


def total_turned_rad(poses: npt.ArrayLike) -> float:
    """Total angle turned, ``sum |dtheta|`` over consecutive poses."""
    p = np.asarray(poses, dtype=float)
    return float(np.sum(np.abs(se2.wrap_angle(np.diff(p[:, 2])))))


def path_length_m(poses: npt.ArrayLike) -> float:
    """Length of the polyline through the positions."""
    p = np.asarray(poses, dtype=float)
    return float(np.sum(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1)))


def heading_error_pct(est: npt.ArrayLike, gt: npt.ArrayLike) -> float:
    """The paper's percentage heading error (§4.2; module docstring)."""
    e, g = _pair(est, gt)
    de = float(np.sum(se2.wrap_angle(np.diff(e[:, 2]))))
    dg = float(np.sum(se2.wrap_angle(np.diff(g[:, 2]))))
    turned = total_turned_rad(g)
    if turned <= 0:
        raise InputError("heading error: the ground truth does not turn (total angle 0)")
    return abs(de - dg) / turned * 100.0


def end_pose_error(est: npt.ArrayLike, gt: npt.ArrayLike) -> tuple[float, float]:
    """Start-to-end pose error: ``(translation_m, heading_rad)`` (module docstring)."""
    e, g = _pair(est, gt)
    err = se2.between(se2.between(g[0], g[-1]), se2.between(e[0], e[-1]))
    return float(np.hypot(err[0], err[1])), float(abs(se2.wrap_angle(err[2])))


def align(est: npt.ArrayLike, gt: npt.ArrayLike, method: str = "origin") -> Array:
    """The estimate aligned to the truth (``origin``, ``se2`` or ``none``; module docstring)."""
    e, g = _pair(est, gt)
    if method == "none":
        return e
    if method == "origin":
        T = se2.compose(g[0], se2.inverse(e[0]))
    elif method == "se2":
        me, mg = e[:, :2].mean(axis=0), g[:, :2].mean(axis=0)
        H = (e[:, :2] - me).T @ (g[:, :2] - mg)
        angle = math.atan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1])
        R = se2.rot2(angle)
        t = mg - R @ me
        T = np.array([t[0], t[1], angle])
    else:
        raise InputError(f"metrics: alignment must be one of {ALIGNMENTS}, got {method!r}")
    return se2.compose(T, e)


def ate_rmse(est: npt.ArrayLike, gt: npt.ArrayLike, *, alignment: str = "origin") -> float:
    """Absolute trajectory error, translation RMSE in metres (evo APE; module docstring)."""
    e = align(est, gt, alignment)
    g = np.asarray(gt, dtype=float)
    return float(np.sqrt(np.mean(np.sum((e[:, :2] - g[:, :2]) ** 2, axis=1))))


def path_pairs(gt: npt.ArrayLike, delta_m: float) -> list[tuple[int, int]]:
    """Consecutive pose pairs ``delta_m`` of path apart (evo's ``filter_pairs_by_path``)."""
    g = np.asarray(gt, dtype=float)
    steps = np.linalg.norm(np.diff(g[:, :2], axis=0), axis=1)
    ids: list[int] = []
    current = 0.0
    for i, d in enumerate(steps, start=1):
        current += float(d)
        if current >= delta_m:
            ids.append(i)
            current = 0.0
    return list(itertools.pairwise(ids))


def rpe_translation(est: npt.ArrayLike, gt: npt.ArrayLike, *, delta_m: float = 1.0) -> Array:
    """Per-pair RPE translation errors (m) for pairs ``delta_m`` of path apart (evo RPE)."""
    e, g = _pair(est, gt)
    pairs = path_pairs(g, delta_m)
    if not pairs:
        return np.zeros(0)
    i = np.array([p[0] for p in pairs])
    j = np.array([p[1] for p in pairs])
    E = se2.between(se2.between(g[i], g[j]), se2.between(e[i], e[j]))
    return np.asarray(np.hypot(E[:, 0], E[:, 1]))


def rpe_rmse(est: npt.ArrayLike, gt: npt.ArrayLike, *, delta_m: float = 1.0) -> float:
    """RMSE of :func:`rpe_translation` (m per ``delta_m`` of path; NaN if no pair)."""
    err = rpe_translation(est, gt, delta_m=delta_m)
    return float(np.sqrt(np.mean(err**2))) if err.size else math.nan


def drift_pct(est: npt.ArrayLike, gt: npt.ArrayLike) -> float:
    """End position error (origin-aligned) as a percentage of the path length."""
    e = align(est, gt, "origin")
    g = np.asarray(gt, dtype=float)
    length = path_length_m(g)
    if length <= 0:
        raise InputError("drift: the ground truth does not move (path length 0)")
    return float(np.hypot(*(e[-1, :2] - g[-1, :2])) / length * 100.0)


def nees(est: npt.ArrayLike, gt: npt.ArrayLike, covariances: npt.ArrayLike) -> Array:
    """Normalised estimation error squared per pose (module docstring)."""
    e, g = _pair(est, gt)
    P = np.asarray(covariances, dtype=float)
    if P.shape != (e.shape[0], 3, 3):
        raise InputError(f"NEES: covariances must be ({e.shape[0]}, 3, 3), got {P.shape}")
    d = se2.logmap(se2.between(e, g))
    return np.asarray(np.einsum("ni,ni->n", d, np.linalg.solve(P, d[:, :, None])[:, :, 0]))


@dataclass(frozen=True)
class TrajectoryMetrics:
    """The metrics of one estimate against ground truth (module docstring)."""

    heading_error_pct: float
    end_translation_m: float
    end_heading_rad: float
    ate_rmse_m: float
    rpe_rmse_m_per_m: float
    drift_pct: float
    path_length_m: float
    total_turned_rad: float
    mean_nees: float
    nees_within_95: float
    alignment: str

    def to_dict(self) -> dict[str, Any]:
        """Plain values for JSON."""
        return asdict(self)


def trajectory_metrics(
    est: npt.ArrayLike,
    gt: npt.ArrayLike,
    *,
    covariances: npt.ArrayLike | None = None,
    alignment: str = "origin",
    skip_first_nees: int = 1,
) -> TrajectoryMetrics:
    """All trajectory metrics at once; NEES only with ``covariances``.

    ``skip_first_nees`` poses are left out of the NEES (the first pose's prior is exact).
    """
    e, g = _pair(est, gt)
    t_m, t_h = end_pose_error(e, g)
    turned = total_turned_rad(g)
    mean_nees = within = math.nan
    if covariances is not None:
        v = nees(e, g, covariances)[skip_first_nees:]
        mean_nees = float(np.mean(v))
        within = float(np.mean(v <= chi2_isf(0.05, 3)))
    return TrajectoryMetrics(
        heading_error_pct=heading_error_pct(e, g) if turned > 0 else math.nan,
        end_translation_m=t_m,
        end_heading_rad=t_h,
        ate_rmse_m=ate_rmse(e, g, alignment=alignment),
        rpe_rmse_m_per_m=rpe_rmse(e, g, delta_m=1.0),
        drift_pct=drift_pct(e, g) if path_length_m(g) > 0 else math.nan,
        path_length_m=path_length_m(g),
        total_turned_rad=turned,
        mean_nees=mean_nees,
        nees_within_95=within,
        alignment=alignment,
    )


# ---------------------------------------------------------------------- slip detection


@dataclass(frozen=True)
class SlipScores:
    """Detection scores of slip intervals against labelled events.

    A detection matches an event when they overlap, allowing ``tolerance_s`` either side;
    each event is matched by at most one detection (the first). ``precision`` is matched
    detections over all detections, ``recall`` detected events over eligible events
    (slip ratio magnitude >= ``min_ratio`` and lasting >= ``min_duration_s``),
    ``attribution`` the fraction of matched detections with the event's wheels and kind.
    ``latency_*`` is detection time (``detected_ns``) minus onset
    (``latency_within_tolerance``: the fraction of matched events detected within
    ``tolerance_s``); ``onset_error_*`` the reported start minus onset. False alarms are
    unmatched detections, also per 10 minutes of slip-free time.
    """

    n_events: int
    n_eligible: int
    n_detected: int
    matched: int
    precision: float
    recall: float
    attribution: float
    latency_max_s: float
    latency_p95_s: float
    latency_within_tolerance: float
    onset_error_max_s: float
    false_alarms: int
    false_alarms_per_10min: float
    duplicates: int

    def to_dict(self) -> dict[str, Any]:
        """Plain values for JSON."""
        return asdict(self)


def slip_scores(
    intervals: Sequence[SlipInterval],
    events: Sequence[Any],
    *,
    slip_free_s: float,
    tolerance_s: float = 0.2,
    min_ratio: float = 0.05,
    min_duration_s: float = 0.2,
) -> SlipScores:
    """Score detections against labelled events (objects with ``start_ns``, ``end_ns``,
    ``wheels``, ``kind``, ``slip_ratio``, ``duration_s``, like
    :class:`datasets.model.SlipLabel`)."""
    tol = int(tolerance_s * 1e9)
    taken: set[int] = set()
    matched = good = duplicates = false_alarms = 0
    latency: list[float] = []
    onset: list[float] = []
    for iv in intervals:
        best, best_overlap = None, -math.inf
        for i, ev in enumerate(events):
            overlap = min(iv.end_ns, ev.end_ns + tol) - max(iv.start_ns, ev.start_ns - tol)
            if overlap >= 0 and overlap > best_overlap:
                best, best_overlap = i, overlap
        if best is None:
            false_alarms += 1
            continue
        if best in taken:
            duplicates += 1
            continue
        taken.add(best)
        ev = events[best]
        matched += 1
        good += int(set(iv.wheels) == set(ev.wheels) and iv.kind == ev.kind)
        latency.append((iv.detected_ns - ev.start_ns) * 1e-9)
        onset.append((iv.start_ns - ev.start_ns) * 1e-9)
    eligible = [
        i
        for i, ev in enumerate(events)
        if abs(ev.slip_ratio) >= min_ratio and ev.duration_s >= min_duration_s
    ]
    found = sum(1 for i in eligible if i in taken)
    n_det = len(intervals)
    return SlipScores(
        n_events=len(events),
        n_eligible=len(eligible),
        n_detected=n_det,
        matched=matched,
        precision=matched / n_det if n_det else math.nan,
        recall=found / len(eligible) if eligible else math.nan,
        attribution=good / matched if matched else math.nan,
        latency_max_s=max(latency) if latency else math.nan,
        latency_p95_s=float(np.percentile(latency, 95)) if latency else math.nan,
        latency_within_tolerance=(
            float(np.mean(np.asarray(latency) <= tolerance_s)) if latency else math.nan
        ),
        onset_error_max_s=max(abs(x) for x in onset) if onset else math.nan,
        false_alarms=false_alarms,
        false_alarms_per_10min=false_alarms / (slip_free_s / 600.0)
        if slip_free_s > 0
        else math.nan,
        duplicates=duplicates,
    )
