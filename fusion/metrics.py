"""Trajectory and slip-detection metrics.

Trajectory metrics compare an estimate with ground truth at the same stamps (``(n, 3)``
poses ``(x, y, theta)``, row ``k`` of both at the same time):

* percentage heading error (paper §4.2): ``|e_theta| / sum(tau) * 100``, with ``e_theta``
  the error of the cumulative (unwrapped) heading change from start to end and ``sum(tau)``
  the total angle turned by the ground truth, ``sum |dtheta|`` over the steps (the paper's
  runs turn one way only, where this equals its start-to-end heading change);
* end-pose error: the start-to-end relative pose of the estimate against the truth's
  (translation in m, heading in rad), what the paper's survey measures (§4.1);
* ATE: evo's APE (``evo_ape``, ``--pose_relation trans_part``), the RMSE of
  ``|p_est - p_gt|`` after an alignment of the estimate (:data:`ALIGNMENTS`);
* RPE: evo's RPE (``evo_rpe --delta 1 --delta_unit m``, translation part): pose pairs
  ``(i, j)`` about one metre of path apart, error ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)``
  (``Q`` the truth, ``P`` the estimate), RMSE of ``|t(E)|`` (m per metre of path);
* drift: end position error (after origin alignment) over the path length, in %;
* NEES: ``delta^T P^-1 delta`` with ``delta = Log(est^-1 gt)`` in the estimate's local
  coordinates (GTSAM's convention for marginals); for honest covariances its mean is 3.

ATE and RPE follow evo 1.38 (``evo/core/metrics.py``, ``filters.py``, ``geometry.py``,
``main_ape.py``, ``main_rpe.py``) and agree with it to 1e-6 relative or better
(``tests/fusion/test_metrics_evo.py`` runs evo itself), with evo's defaults:

* **no alignment** by default (evo's default; this module's default was ``origin`` before).
  ``origin`` is ``--align_origin`` (the estimate's first pose moved onto the truth's),
  ``se2`` is ``--align`` (Umeyama's least-squares fit of the positions, no scale),
  ``sim2`` is ``--align --correct_scale`` (with scale) and ``scale`` is
  ``--correct_scale`` alone (the positions scaled about the world origin by Umeyama's
  scale, nothing else). evo fits 3-D positions with ``z = 0``; its fit is a rotation
  about z, except where the estimate fits the truth better as a mirror image: then its
  3-D rotation turns the estimate over, and the ATE does not show the mirror (on a nearly
  straight run that is a matter of noise). This module computes the same fit in the plane
  (:func:`align`), turned-over case included, and refuses, as evo does, positions that
  do not determine a rotation (a straight line: "degenerate covariance rank");
* RPE pairs taken on the **estimate's** path (evo's default; this module used the truth's
  before); ``pairs_from_reference`` takes them on the truth's (``--pairs_from_reference``).
  Consecutive pairs as evo's ``filter_pairs_by_path``: the pair list starts at pose 0,
  the path is summed step by step (``|p_k - p_k-1|`` of the 3-D positions with ``z = 0``)
  and a pose ends a pair when the sum since the last one reaches ``delta_m`` (``>=``).
  The sums are formed with exactly evo's floating-point operations, so that a path whose
  pair boundaries fall exactly on a metre (a knife edge) chooses the same pairs; on the
  same input values, that is: positions rounded to a file's 9 decimals are other values.
  ``all_pairs`` is evo's ``--all_pairs``: from every pose, the pose whose path distance is
  nearest ``delta_m``, kept when within ``rel_delta_tol * delta_m`` (``--delta_tol``);
* the alignment is applied before the pairs are chosen, as evo does; its rigid part
  cancels in the RPE, so only a scale is applied (:func:`rpe_translation`).

The trajectories are planar: z, roll and pitch of a 3-D file are ignored where evo would
use them. Associating poses by time (evo's ``sync``) is the caller's work; ``visiodometry
evaluate`` does it as evo does.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.core import se2
from visiodometry.core.errors import InputError
from visiodometry.fusion.slip import SlipInterval
from visiodometry.fusion.stats import chi2_isf

Array = npt.NDArray[np.float64]

#: Alignments of the estimate to the truth before ATE and RPE, as evo's flags say them.
ALIGNMENTS = ("none", "origin", "se2", "sim2", "scale")
EVO_ALIGNMENT_FLAGS = {
    "none": "",
    "origin": "--align_origin",
    "se2": "--align",
    "sim2": "--align --correct_scale",
    "scale": "--correct_scale",
}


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


def _umeyama(x: Array, y: Array, with_scale: bool) -> tuple[Array, Array, float]:
    """Umeyama's fit ``y ~ s M x + t`` of ``(n, 2)`` points as evo computes it: ``(M, t, s)``.

    evo's ``geometry.umeyama_alignment`` on 3-D positions with ``z = 0``: means, ``C = 1/n
    sum (y - my)(x - mx)^T``, ``R = U S V^T`` from the SVD of ``C``. Its third singular
    value is 0, so the sign correction ``S`` costs nothing and the in-plane block of ``R``
    is the best orthogonal 2x2 map ``M``: a rotation, or a mirror image when that fits
    better (``R`` then turns the plane over). ``s = trace(D S) / sigma_x^2``, the sum of the
    two in-plane singular values over the estimate's variance (1 without ``with_scale``).
    evo refuses fewer than two singular values above machine epsilon (absolute, m^2), a
    straight or motionless trajectory; so does this.
    """
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    C = yc.T @ xc / x.shape[0]
    # singular values of a 2x2 matrix: d1 + d2 and |d1 - d2| are these two, the larger
    # being d1 + d2; which one it is says whether the best orthogonal map is a rotation
    rotation = math.hypot(C[0, 0] + C[1, 1], C[1, 0] - C[0, 1])
    mirror = math.hypot(C[0, 0] - C[1, 1], C[0, 1] + C[1, 0])
    if abs(rotation - mirror) / 2.0 <= np.finfo(float).eps:
        raise InputError(
            "alignment: the positions lie on a line or at one point, so they do not determine "
            "a rotation (evo refuses them too: degenerate covariance rank); use no alignment "
            "or the origin alignment"
        )
    if rotation >= mirror:
        M = se2.rot2(math.atan2(C[1, 0] - C[0, 1], C[0, 0] + C[1, 1]))
    else:
        a = math.atan2(C[0, 1] + C[1, 0], C[0, 0] - C[1, 1])
        M = np.array([[math.cos(a), math.sin(a)], [math.sin(a), -math.cos(a)]])
    s = max(rotation, mirror) / float(np.mean(np.sum(xc**2, axis=1))) if with_scale else 1.0
    return M, my - s * (M @ mx), s


def align(est: npt.ArrayLike, gt: npt.ArrayLike, method: str = "none") -> Array:
    """The estimate aligned to the truth, as evo aligns it before APE and RPE.

    Parameters
    ----------
    est, gt : (n, 3) array_like
        Poses ``(x_m, y_m, theta_rad)`` at the same stamps.
    method : str
        One of :data:`ALIGNMENTS` (module docstring): ``none`` (evo's default),
        ``origin``, ``se2``, ``sim2`` or ``scale``.

    Returns
    -------
    (n, 3) ndarray
        The estimate's poses in the truth's frame; a scale multiplies positions only. Where
        evo's fit turns the estimate over (a mirror image in the plane), positions are
        mirrored and each heading is that of the turned-over pose's x axis.
    """
    e, g = _pair(est, gt)
    if method not in ALIGNMENTS:
        raise InputError(f"metrics: alignment must be one of {ALIGNMENTS}, got {method!r}")
    if method == "none":
        return e
    if method == "origin":
        return se2.compose(se2.compose(g[0], se2.inverse(e[0])), e)
    M, t, s = _umeyama(e[:, :2], g[:, :2], with_scale=method != "se2")
    if method == "scale":
        return np.column_stack((s * e[:, :2], e[:, 2]))
    xy = (s * e[:, :2]) @ M.T + t
    angle = math.atan2(M[1, 0], M[0, 0])
    mirrored = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0] < 0
    heading = angle - e[:, 2] if mirrored else angle + e[:, 2]
    return np.column_stack((xy, se2.wrap_angle(heading)))


def _rmse(err: Array) -> float:
    """evo's ``rmse`` statistic, ``sqrt(mean(err^2))``; NaN for no errors."""
    return float(np.sqrt(np.mean(err**2))) if err.size else math.nan


def ape_translation(est: npt.ArrayLike, gt: npt.ArrayLike, *, alignment: str = "none") -> Array:
    """Per-pose APE translation errors ``|p_est - p_gt|`` (m) after ``alignment``.

    evo's ``APE`` with ``PoseRelation.translation_part``; the default is evo's (no
    alignment; module docstring).
    """
    e = align(est, gt, alignment)
    g = np.asarray(gt, dtype=float)
    return np.asarray(np.linalg.norm(e[:, :2] - g[:, :2], axis=1))


def ate_rmse(est: npt.ArrayLike, gt: npt.ArrayLike, *, alignment: str = "none") -> float:
    """Absolute trajectory error: RMSE of :func:`ape_translation` (m; evo APE ``rmse``)."""
    return _rmse(ape_translation(est, gt, alignment=alignment))


def _positions_xyz(poses: npt.ArrayLike) -> Array:
    p = np.asarray(poses, dtype=float)
    return np.column_stack((p[:, 0], p[:, 1], np.zeros(p.shape[0])))


def path_pairs(
    poses: npt.ArrayLike,
    delta_m: float = 1.0,
    *,
    all_pairs: bool = False,
    rel_delta_tol: float = 0.1,
) -> list[tuple[int, int]]:
    """Pose pairs ``delta_m`` of path apart: evo's ``filter_pairs_by_path``.

    Parameters
    ----------
    poses : (n, 3) array_like
        The trajectory whose path chooses the pairs (evo: the estimate by default).
    delta_m : float
        Path distance between the poses of a pair, metres (> 0).
    all_pairs : bool
        evo's ``--all_pairs``: a pair from every pose to the pose whose path distance is
        nearest ``delta_m``, if within ``rel_delta_tol * delta_m``. Otherwise consecutive
        pairs from pose 0 (module docstring).
    rel_delta_tol : float
        evo's ``--delta_tol``, used with ``all_pairs`` only.

    Returns
    -------
    list of (int, int)
        Index pairs ``(i, j)``, ``i < j``, in the order evo lists them.
    """
    if not (math.isfinite(delta_m) and delta_m > 0):
        raise InputError(f"RPE: the pair distance must be metres > 0, got {delta_m}")
    if not (math.isfinite(rel_delta_tol) and rel_delta_tol >= 0):
        raise InputError(f"RPE: the relative pair tolerance must be >= 0, got {rel_delta_tol}")
    p = _positions_xyz(poses)
    if p.shape[0] < 2:
        return []
    if all_pairs:
        return _all_path_pairs(p, delta_m, delta_m * rel_delta_tol)
    # evo: current_path += float(np.linalg.norm(p_k - p_k-1)) for each 3-vector, reset to 0
    # at each pair end. The same operations in the same order give the same float sums;
    # a vectorised norm or np.hypot differs in the last bit and moves knife-edge pairs.
    steps = p[1:] - p[:-1]
    ids = [0]
    current = 0.0
    for k in range(1, p.shape[0]):
        current += float(np.linalg.norm(steps[k - 1]))
        if current >= delta_m:
            ids.append(k)
            current = 0.0
    return list(itertools.pairwise(ids))


def _all_path_pairs(p: Array, delta_m: float, tol_m: float) -> list[tuple[int, int]]:
    # evo: distances = accumulated_distances(positions); for each i, the first j > i
    # minimising |(d_j - d_i) - delta|, kept if <= tol. The distances never decrease, so
    # only the j whose d_j lies within tol (plus rounding) of d_i + delta can qualify: the
    # same arithmetic on that window finds evo's j without evo's O(n^2) search.
    d = np.concatenate((np.array([0]), np.cumsum(np.linalg.norm(p[:-1] - p[1:], axis=1))))
    pad = 8.0 * np.finfo(float).eps * (d[-1] + delta_m + tol_m)
    lo = np.searchsorted(d, d + (delta_m - tol_m) - pad, side="left")
    hi = np.searchsorted(d, d + (delta_m + tol_m) + pad, side="right")
    pairs = []
    for i in range(d.size - 1):
        start = max(int(lo[i]), i + 1)
        if hi[i] <= start:
            continue
        off = np.abs((d[start : hi[i]] - d[i]) - delta_m)
        k = int(np.argmin(off))
        if off[k] <= tol_m:
            pairs.append((i, start + k))
    return pairs


def rpe_translation(
    est: npt.ArrayLike,
    gt: npt.ArrayLike,
    *,
    delta_m: float = 1.0,
    pairs_from_reference: bool = False,
    all_pairs: bool = False,
    rel_delta_tol: float = 0.1,
    alignment: str = "none",
) -> Array:
    """Per-pair RPE translation errors (m) for pairs ``delta_m`` of path apart.

    evo's ``RPE`` with ``PoseRelation.translation_part``, ``delta_unit`` metres: the
    estimate aligned as :func:`align` (evo's default: not at all), pairs from
    :func:`path_pairs` on the estimate's path (evo's default) or, with
    ``pairs_from_reference``, on the truth's; the error of pair ``(i, j)`` is the
    translation of ``(Q_i^-1 Q_j)^-1 (P_i^-1 P_j)``. Empty when no pair exists (evo
    refuses such a trajectory).

    The rigid part of any alignment cancels in ``P_i^-1 P_j`` (evo's too, a 3-D rotation
    that turns the estimate over included), so only the scale of ``sim2`` and ``scale``
    is applied: the estimate's positions times Umeyama's scale (the same pairs and errors
    as evo's, whose aligned path lengths differ only by rounding).
    """
    e, g = _pair(est, gt)
    if alignment in ("sim2", "scale"):
        e = align(e, g, "scale")
    elif alignment not in ALIGNMENTS:
        raise InputError(f"metrics: alignment must be one of {ALIGNMENTS}, got {alignment!r}")
    pairs = path_pairs(
        g if pairs_from_reference else e,
        delta_m,
        all_pairs=all_pairs,
        rel_delta_tol=rel_delta_tol,
    )
    if not pairs:
        return np.zeros(0)
    i = np.array([p[0] for p in pairs])
    j = np.array([p[1] for p in pairs])
    E = se2.between(se2.between(g[i], g[j]), se2.between(e[i], e[j]))
    return np.asarray(np.hypot(E[:, 0], E[:, 1]))


def rpe_rmse(
    est: npt.ArrayLike,
    gt: npt.ArrayLike,
    *,
    delta_m: float = 1.0,
    pairs_from_reference: bool = False,
    all_pairs: bool = False,
    rel_delta_tol: float = 0.1,
    alignment: str = "none",
) -> float:
    """RMSE of :func:`rpe_translation` (m per ``delta_m`` of path; NaN if no pair)."""
    err = rpe_translation(
        est,
        gt,
        delta_m=delta_m,
        pairs_from_reference=pairs_from_reference,
        all_pairs=all_pairs,
        rel_delta_tol=rel_delta_tol,
        alignment=alignment,
    )
    return _rmse(err)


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


#: The evo command (``evo_ape``/``evo_rpe tum GT EST`` plus flags) that computes each ATE and
#: RPE field of :class:`TrajectoryMetrics` (its ``rmse``).
EVO_EQUIVALENTS = {
    "ate_rmse_m_align_none": ("evo_ape", ""),
    "ate_rmse_m_align_origin": ("evo_ape", "--align_origin"),
    "ate_rmse_m_align_se2": ("evo_ape", "--align"),
    "rpe_rmse_m_per_m_pairs_est": ("evo_rpe", "--delta 1 --delta_unit m"),
    "rpe_rmse_m_per_m_pairs_gt": ("evo_rpe", "--delta 1 --delta_unit m --pairs_from_reference"),
}


@dataclass(frozen=True)
class TrajectoryMetrics:
    """The metrics of one estimate against ground truth (module docstring).

    Each ATE and RPE field says its alignment or pairing in its name: ATE (m) without
    alignment (evo's default), with the origin alignment and with the ``se2`` (Umeyama)
    alignment; RPE per metre of path (m/m) with the pairs taken on the estimate's path
    (evo's default) and on the truth's, with the numbers of pairs. :data:`EVO_EQUIVALENTS`
    gives the evo command of each.
    """

    heading_error_pct: float
    end_translation_m: float
    end_heading_rad: float
    ate_rmse_m_align_none: float
    ate_rmse_m_align_origin: float
    ate_rmse_m_align_se2: float
    rpe_rmse_m_per_m_pairs_est: float
    rpe_rmse_m_per_m_pairs_gt: float
    rpe_pairs_est: int
    rpe_pairs_gt: int
    drift_pct: float
    path_length_m: float
    total_turned_rad: float
    mean_nees: float
    nees_within_95: float

    def to_dict(self) -> dict[str, Any]:
        """Plain values for JSON, with the two angles also in degrees."""
        d = asdict(self)
        d["end_heading_deg"] = math.degrees(self.end_heading_rad)
        d["total_turned_deg"] = math.degrees(self.total_turned_rad)
        return d


def trajectory_metrics(
    est: npt.ArrayLike,
    gt: npt.ArrayLike,
    *,
    covariances: npt.ArrayLike | None = None,
    skip_first_nees: int = 1,
) -> TrajectoryMetrics:
    """All trajectory metrics at once; NEES only with ``covariances``.

    ``skip_first_nees`` poses are left out of the NEES (the first pose's prior is exact).
    The ``se2`` ATE is NaN when the positions do not determine a rotation (a robot that
    never moves); the RPE is NaN when no pair of poses is a metre of path apart.
    """
    e, g = _pair(est, gt)
    t_m, t_h = end_pose_error(e, g)
    turned = total_turned_rad(g)
    mean_nees = within = math.nan
    if covariances is not None:
        v = nees(e, g, covariances)[skip_first_nees:]
        mean_nees = float(np.mean(v))
        within = float(np.mean(v <= chi2_isf(0.05, 3)))
    try:
        ate_se2 = ate_rmse(e, g, alignment="se2")
    except InputError:
        ate_se2 = math.nan
    rpe_est = rpe_translation(e, g)
    rpe_gt = rpe_translation(e, g, pairs_from_reference=True)
    return TrajectoryMetrics(
        heading_error_pct=heading_error_pct(e, g) if turned > 0 else math.nan,
        end_translation_m=t_m,
        end_heading_rad=t_h,
        ate_rmse_m_align_none=ate_rmse(e, g, alignment="none"),
        ate_rmse_m_align_origin=ate_rmse(e, g, alignment="origin"),
        ate_rmse_m_align_se2=ate_se2,
        rpe_rmse_m_per_m_pairs_est=_rmse(rpe_est),
        rpe_rmse_m_per_m_pairs_gt=_rmse(rpe_gt),
        rpe_pairs_est=int(rpe_est.size),
        rpe_pairs_gt=int(rpe_gt.size),
        drift_pct=drift_pct(e, g) if path_length_m(g) > 0 else math.nan,
        path_length_m=path_length_m(g),
        total_turned_rad=turned,
        mean_nees=mean_nees,
        nees_within_95=within,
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
    :class:`visiodometry.datasets.model.SlipLabel`)."""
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
