"""The numerical parts of the dual-camera rigid fit (:func:`.motion.solve_vis_motion_batch`).

Vectorised over ``n`` steps and ``c`` cameras, in the V frame (metres, radians): the ground
points of each camera's shift, the closed-form weighted Procrustes start, the Gauss-Newton
refinement with the full 2x2 weights, the covariance in the tangent space of the result,
and the rigidity residual. The model and conventions are those of :mod:`.motion`.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from visiodometry.core.rig import Rig

Array = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def _ground_points(
    rig: Rig, s: Array, S: Array, pts: Array, use: BoolArray, model: str
) -> tuple[Array, Array, Array, Array]:
    """Each camera's ground point in the V frame at k and at k + 1, m.

    Returns ``P`` (n, c, 2) at frame k, ``Qp`` (n, c, 2) at frame k + 1, the metric
    shifts' covariances ``Sm`` (n, c, 2, 2) m^2 and the Procrustes weights ``w`` (n, c),
    m^-2 (zero for unused cameras).
    """
    cams = rig.cameras
    A = np.stack([c.pixel_to_ground for c in cams])  # (nc, 2, 2)
    origins = np.stack([c.origin_m for c in cams])  # (nc, 2)
    At = np.swapaxes(A, 1, 2)
    # Row vectors: (A p)^T = p^T A^T.
    c_pt = origins[None] + (pts[..., None, :] @ At)[..., 0, :]
    m = (s[..., None, :] @ At)[..., 0, :]
    Sm = A @ S @ At
    if model == "midpoint":
        P, Qp = c_pt - 0.5 * m, c_pt + 0.5 * m
    else:
        P, Qp = c_pt, c_pt + m
    w = np.where(use, 2.0 / np.maximum(Sm[..., 0, 0] + Sm[..., 1, 1], 1e-300), 0.0)
    return P, Qp, Sm, w


def _procrustes(P: Array, Qp: Array, w: Array) -> tuple[Array, Array, Array]:
    """The closed-form start: ``t`` (n, 2) m and ``theta`` (n,) rad with
    ``P = R(theta) Qp + t`` best in the weights ``w``, and the spread (n,) m of the used
    points of frame k + 1 (zero: the rotation is not observable)."""
    # Closed-form weighted Procrustes (2-D Umeyama): exact for noise-free points.
    wsum = np.maximum(w.sum(axis=1), 1e-300)
    pbar = (w[..., None] * P).sum(axis=1) / wsum[:, None]
    qbar = (w[..., None] * Qp).sum(axis=1) / wsum[:, None]
    pc, qc = P - pbar[:, None], Qp - qbar[:, None]
    sin_sum = (w * (qc[..., 0] * pc[..., 1] - qc[..., 1] * pc[..., 0])).sum(axis=1)
    cos_sum = (w * (qc[..., 0] * pc[..., 0] + qc[..., 1] * pc[..., 1])).sum(axis=1)
    theta = np.arctan2(sin_sum, cos_sum)
    # Spread of the used points (frame k+1): zero means the rotation is not observable.
    spread = np.sqrt((w * (qc**2).sum(axis=2)).sum(axis=1) / wsum)
    R = _rot(theta)
    t = pbar - (R @ qbar[..., None])[..., 0]
    return t, theta, spread


def _gauss_newton(
    P: Array,
    Qp: Array,
    Sm: Array,
    use: BoolArray,
    t: Array,
    theta: Array,
    model: str,
    iterations: int,
) -> tuple[Array, Array, Array]:
    """``iterations`` Gauss-Newton steps with the full 2x2 weights from ``(t, theta)``.

    Returns the refined ``t`` (n, 2) m, ``theta`` (n,) rad and the information matrix
    ``H`` (n, 3, 3) of ``(tx, ty, theta)`` at the result.
    """
    n, nc = use.shape
    n_used = use.sum(axis=1)
    R = _rot(theta)
    J90 = np.array([[0.0, -1.0], [1.0, 0.0]])
    eye = np.eye(2)
    H = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    for it in range(max(iterations, 0) + 1):
        B = 0.5 * (eye + R) if model == "midpoint" else R
        Bn = B[:, None]
        Se = Bn @ Sm @ np.swapaxes(Bn, -1, -2)
        W = _inv2(Se) * use[..., None, None]
        Rt = np.swapaxes(R, 1, 2)[:, None]
        e = P - (Qp[..., None, :] @ Rt)[..., 0, :] - t[:, None]
        # Jacobian of e wrt (tx, ty, theta): [-I, -R J q].
        RJq = (Qp[..., None, :] @ (J90.T @ Rt))[..., 0, :]  # rows (R J q)^T
        Jx = np.zeros((n, nc, 2, 3))
        Jx[..., 0, 0] = -1.0
        Jx[..., 1, 1] = -1.0
        Jx[..., :, 2] = -RJq
        JtW = np.swapaxes(Jx, -1, -2) @ W
        H = (JtW @ Jx).sum(axis=1)
        if it == max(iterations, 0):
            break
        g = (JtW @ e[..., None])[..., 0].sum(axis=1)
        ok = n_used >= 2
        Hs = np.where(ok[:, None, None], H, np.eye(3))
        delta = -np.linalg.solve(Hs, np.where(ok[:, None], g, 0.0)[..., None])[..., 0]
        t = t + delta[:, :2]
        theta = theta + delta[:, 2]
        R = _rot(theta)
    return t, theta, H


def _tangent_covariance(H: Array, theta: Array, ok: BoolArray) -> Array:
    """Covariance (n, 3, 3) of the motion in the right-perturbation tangent space from the
    information ``H`` of ``(tx, ty, theta)`` (the identity's inverse where not ``ok``)."""
    n = H.shape[0]
    R = _rot(theta)
    Hs = np.where(ok[:, None, None], H, np.eye(3))
    cov_param = np.linalg.inv(Hs)
    # Parameters (tx, ty, theta) to the right-perturbation tangent: dt = R dxi_xy.
    G = np.zeros((n, 3, 3))
    G[:, :2, :2] = np.swapaxes(R, 1, 2)
    G[:, 2, 2] = 1.0
    return np.asarray(G @ cov_param @ np.swapaxes(G, 1, 2))


def _rot(theta: Array) -> Array:
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def _inv2(M: Array) -> Array:
    det = M[..., 0, 0] * M[..., 1, 1] - M[..., 0, 1] * M[..., 1, 0]
    det = np.where(np.abs(det) > 0, det, 1.0)
    out = np.empty_like(M)
    out[..., 0, 0] = M[..., 1, 1] / det
    out[..., 1, 1] = M[..., 0, 0] / det
    out[..., 0, 1] = -M[..., 0, 1] / det
    out[..., 1, 0] = -M[..., 1, 0] / det
    return out


def _rigidity(P: Array, Qp: Array, Sm: Array, use: BoolArray, model: str) -> tuple[Array, Array]:
    """Distance change between camera points, frame k to k+1, and its predicted std."""
    n, nc = use.shape
    best_res = np.full(n, np.nan)
    best_std = np.full(n, np.nan)
    best_score = np.full(n, -1.0)
    for i in range(nc):
        for j in range(i + 1, nc):
            dp, dq = P[:, i] - P[:, j], Qp[:, i] - Qp[:, j]
            lp, lq = np.linalg.norm(dp, axis=1), np.linalg.norm(dq, axis=1)
            up = dp / np.maximum(lp, 1e-300)[:, None]
            uq = dq / np.maximum(lq, 1e-300)[:, None]
            # d(lq - lp)/dm_i: the points move by +-m/2 (midpoint) or q by m (centre).
            gi = 0.5 * (uq + up) if model == "midpoint" else uq
            var = np.einsum("ni,nij,nj->n", gi, Sm[:, i], gi) + np.einsum(
                "ni,nij,nj->n", gi, Sm[:, j], gi
            )
            res = lq - lp
            std = np.sqrt(var)
            score = np.abs(res) / np.maximum(std, 1e-300)
            pick = use[:, i] & use[:, j] & (score > best_score)
            best_res = np.where(pick, res, best_res)
            best_std = np.where(pick, std, best_std)
            best_score = np.where(pick, score, best_score)
    return best_res, best_std
