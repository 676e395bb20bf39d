"""The model of the joint calibration: intervals grouped into residuals, the residuals
``Log(W^-1 T V T^-1)`` and their Jacobians, the window of intervals per residual and the
mirror symmetry of the solution (see :mod:`visiodometry.calibration.joint`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from visiodometry.core import kinematics, se2

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class _Groups:
    """Intervals grouped into residuals, padded with identity motions to equal length."""

    phi_l: Array  # (G, w)
    phi_r: Array  # (G, w)
    vis: Array  # (G, 3) composed V motion
    vis_cov: Array | None  # (G, 3, 3) in the composed motion's tangent space
    spans: IntArray  # (G, 2) interval ranges [start, stop)
    last: IntArray  # (G,) position of the last real interval in the padded row


def _group(
    dphi_l: Array,
    dphi_r: Array,
    vis: Array,
    vis_cov: Array | None,
    good: npt.NDArray[np.bool_],
    window: int,
) -> _Groups:
    """Consecutive good intervals in groups of ``window`` (a bad interval ends a group)."""
    spans: list[tuple[int, int]] = []
    k, n = 0, len(dphi_l)
    while k < n:
        if not good[k]:
            k += 1
            continue
        stop = k
        while stop < n and stop - k < window and good[stop]:
            stop += 1
        spans.append((k, stop))
        k = stop
    G = len(spans)
    pl = np.zeros((G, window))
    pr = np.zeros((G, window))
    steps = np.zeros((G, window, 3))
    covs = np.zeros((G, window, 3, 3)) if vis_cov is not None else None
    last = np.zeros(G, dtype=np.int64)
    for g, (a, b) in enumerate(spans):
        m = b - a
        pl[g, :m] = dphi_l[a:b]
        pr[g, :m] = dphi_r[a:b]
        steps[g, :m] = vis[a:b]
        if covs is not None and vis_cov is not None:
            covs[g, :m] = vis_cov[a:b]
        last[g] = m - 1
    composed, cov = _compose_with_covariance(steps, covs)
    return _Groups(pl, pr, composed, cov, np.array(spans, dtype=np.int64).reshape(-1, 2), last)


def _compose_with_covariance(steps: Array, covs: Array | None) -> tuple[Array, Array | None]:
    """Compose ``(G, w, 3)`` motions; covariances in the right-perturbation tangent space.

    ``V_1 e^d1 ... V_w e^dw = V exp(sum_k Ad(S_k^-1) d_k)`` with ``S_k = V_{k+1} ... V_w``.
    """
    prefix = se2.cumulative(steps)  # V_1 ... V_k
    total = prefix[:, -1]
    if covs is None:
        return total, None
    S = se2.between(prefix, total[:, None, :])  # V_{k+1} ... V_w
    Ad = se2.adjoint(se2.inverse(S))
    cov = np.einsum("gkij,gkjl,gkml->gim", Ad, covs, Ad)
    return total, cov


def _wheel_motion(groups: _Groups, p: Array) -> Array:
    """Composed exact-arc robot motions of every group for ``p = (r_L, r_R, b)``."""
    dl, dr = kinematics.wheel_distances(groups.phi_l, groups.phi_r, float(p[0]), float(p[1]))
    return se2.cumulative(kinematics.arc_motion(dl, dr, float(p[2])))[:, -1]


def _residuals(groups: _Groups, x: Array) -> Array:
    """``Log(W^-1 T V T^-1)`` of every group for ``x = (r_L, r_R, b, x, y, yaw)``."""
    W = _wheel_motion(groups, x[:3])
    A = se2.conjugate(x[3:], groups.vis)
    return se2.logmap(se2.between(W, A))


def _jacobian(groups: _Groups, x: Array) -> Array:
    """``(G, 3, 6)``: derivative of the residuals for ``r_L, r_R, b`` (additive) and ``T``
    (right perturbation ``T * Exp(d)``, GTSAM's tangent space for ``Pose2``), by central
    differences (the residual is smooth; steps are scaled to the parameters)."""
    J = np.zeros((len(groups.vis), 3, 6))
    W = _wheel_motion(groups, x[:3])  # the wheel parameters move W only, T moves A only
    A = se2.conjugate(x[3:], groups.vis)
    for i in range(6):
        if i < 3:
            h = 1e-6 * max(abs(float(x[i])), 1e-3)
            pp, pm = x[:3].copy(), x[:3].copy()
            pp[i] += h
            pm[i] -= h
            rp = se2.logmap(se2.between(_wheel_motion(groups, pp), A))
            rm = se2.logmap(se2.between(_wheel_motion(groups, pm), A))
        else:
            h = 1e-7
            d = np.zeros(3)
            d[i - 3] = h
            Tp = se2.compose(x[3:], se2.expmap(d))
            Tm = se2.compose(x[3:], se2.expmap(-d))
            rp = se2.logmap(se2.between(W, se2.conjugate(Tp, groups.vis)))
            rm = se2.logmap(se2.between(W, se2.conjugate(Tm, groups.vis)))
        J[:, :, i] = (rp - rm) / (2 * h)
    return J


def auto_window(
    dphi_left_rad: npt.ArrayLike, dphi_right_rad: npt.ArrayLike, wheel_sigma_rad: float
) -> int:
    """Intervals per residual so that wheel-reading noise stays below 0.3 % of the motion.

    A group's wheel increments carry the error of two readings (``2 sigma^2``) whatever its
    length; the window is the smallest ``w`` with ``sqrt(2) sigma / (w m) <= 0.003``, ``m``
    the median wheel angle per moving interval. The errors-in-variables bias of the
    wheelbase goes with the square of that ratio; spot rotations, slower at the wheels than
    the median, still keep it near 0.01 %.
    """
    pl = np.abs(np.asarray(dphi_left_rad, dtype=float))
    pr = np.abs(np.asarray(dphi_right_rad, dtype=float))
    moving = 0.5 * (pl + pr)
    moving = moving[moving > 0]
    if wheel_sigma_rad <= 0 or len(moving) == 0:
        return 1
    m = float(np.median(moving))
    return max(1, math.ceil(math.sqrt(2.0) * wheel_sigma_rad / (m * 3e-3)))


def mirror_solution(values: npt.ArrayLike) -> Array:
    """The mirror of a solution ``(r_L, r_R, b, x, y, yaw)``: negated radii and wheelbase,
    ``T`` turned by 180 degrees about the robot origin; it predicts exactly the same motions.
    """
    v = np.array(values, dtype=float)
    out = v.copy()
    out[:3] = -v[:3]
    out[3:] = se2.compose([0.0, 0.0, math.pi], v[3:])
    return np.asarray(out, dtype=float)
