"""The algebra of a chain of relative ``BetweenFactorPose2`` factors, outside GTSAM.

Noise models made exactly as given (:func:`covariance_model`), the factors' Jacobian in local
coordinates (:func:`local_jacobian`), the marginal covariances along a chain in closed form
(:func:`chain_covariances`), the information-weighted motion of a step with two factors
(:func:`fused_steps`) and bulk reads of window poses (:func:`window_poses`): what
:class:`visiodometry.fusion.smoother.Smoother` computes beside iSAM2. Poses and motions are
``(x_m, y_m, theta_rad)``; covariances are in GTSAM's local coordinates ``(x, y, theta)``.
"""

from __future__ import annotations

from typing import Any

import gtsam
import numpy as np
import numpy.typing as npt
from gtsam.symbol_shorthand import X

from visiodometry.core import se2
from visiodometry.core.errors import InputError
from visiodometry.fusion.steps import covariance_problem

Array = npt.NDArray[np.float64]


def gaussian_model(cov: Array, what: str, *, check: bool = True) -> Any:
    """:func:`covariance_model` of ``cov``, checked first unless ``check=False``: a bad
    covariance raises :class:`visiodometry.core.errors.InputError` naming ``what``."""
    c = np.asarray(cov, dtype=float)
    if check:
        problem = covariance_problem(c)
        if problem is not None:
            raise InputError(f"{what}: {problem}")
    return covariance_model(c)


def covariance_model(cov: Array) -> Any:
    """The Gaussian noise model of ``cov`` exactly as given.

    Not GTSAM's "smart" default, which takes a covariance whose off-diagonal entries are
    all below 1e-9 in magnitude for a diagonal one: visiodometry-grade covariances (entries
    of 1e-13 to 1e-11) would lose their correlations there. And made from the information
    (NumPy's inverse, symmetrised), not with ``Gaussian.Covariance``: for a covariance of
    condition number 1e12 (a one-camera step, whose rotation variance is a million times
    its translation variances, :func:`visiodometry.vision.motion.solve_one_camera_batch`) GTSAM's
    own inversion gives 4,000 times the information along its loose direction (measured),
    NumPy's within 1e-6 of it.
    """
    info = np.linalg.inv(np.asarray(cov, dtype=float))
    return gtsam.noiseModel.Gaussian.Information(0.5 * (info + info.T), False)


def window_poses(values: Any, i0: int, i1: int) -> Array:
    """Poses ``X(i0) .. X(i1 - 1)`` of ``values`` as ``(n, 3)``.

    One bulk read when ``values`` holds exactly the poses ``X(first) .. X(last)`` for some
    range (the fixed-lag window: iSAM2 keeps them in key order), else one read per pose.
    """
    n = int(values.size())
    if n:
        first = gtsam.Symbol(values.keys()[0]).index()
        last = first + n - 1
        if first <= i0 and i1 - 1 <= last and values.exists(X(last)):
            rows: Array = gtsam.utilities.extractPose2(values)
            return np.array(rows[i0 - first : i1 - first])
    return np.array(
        [[p.x(), p.y(), p.theta()] for p in (values.atPose2(X(i)) for i in range(i0, i1))]
    )


def fused_steps(
    em: Array,
    info_e: Array,
    ev: npt.NDArray[np.bool_],
    wm: Array,
    info_w: Array,
    wv: npt.NDArray[np.bool_],
) -> Array:
    """``(n, 3)`` relative motions that best fit both factors of each step (one Gauss-Newton
    step from the exteroceptive motion ``e``: ``e * Exp(-(W_e + W_w)^-1 W_w Log(w^-1 e))``);
    a step's only motion where it has one."""
    out = np.where(ev[:, None], em, wm)
    both = np.flatnonzero(ev & wv)
    if both.size:
        e, w = em[both], wm[both]
        r = se2.logmap(se2.between(w, e))
        xi = -np.linalg.solve(info_e[both] + info_w[both], (info_w[both] @ r[:, :, None]))
        out[both] = se2.compose(e, se2.expmap(xi[:, :, 0]))
    fused: Array = out
    return fused


_H = 1e-6
# Exp(+h e_i) then Exp(-h e_i), i = x, y, theta: the steps of local_jacobian's differences
_PROBES = se2.expmap(np.concatenate([_H * np.eye(3), -_H * np.eye(3)]))


def local_jacobian(error_pose: Array) -> Array:
    """``(n, 3, 3)`` derivative of ``Log(E Exp(d))`` in ``d`` at ``d = 0``, for ``E =
    Exp(e)`` given as poses ``(n, 3)``.

    The Jacobian of ``BetweenFactorPose2``'s error ``e = Log(z^-1 x_i^-1 x_j)`` in the local
    coordinates of ``x_j`` (GTSAM includes it; it is the identity only at zero error).
    Central differences of :mod:`visiodometry.core.se2`'s exact maps (accurate to about 1e-10),
    all six evaluations in one vectorised pass.
    """
    n = error_pose.shape[0]
    E = np.broadcast_to(error_pose[None], (6, n, 3)).reshape(-1, 3)
    D = np.broadcast_to(_PROBES[:, None], (6, n, 3)).reshape(-1, 3)
    log = se2.logmap(se2.compose(E, D)).reshape(6, n, 3)
    out: Array = np.transpose((log[:3] - log[3:]) / (2.0 * _H), (1, 2, 0))
    return out


def chain_covariances(
    base_cov: Array, lin_poses: Array, factors: list[tuple[Array, Array]]
) -> Array:
    """Marginal covariances along a chain of relative factors, from the first pose's.

    ``lin_poses`` ``(m + 1, 3)`` are the linearisation points of poses ``0 .. m`` and
    ``base_cov`` the marginal covariance of pose 0, in GTSAM's local coordinates;
    ``factors`` holds, per kind of ``BetweenFactorPose2`` between consecutive poses, the
    measurements ``(m, 3)`` (NaN where a step has none) and their information ``(m, 3, 3)``
    (zero where none) as the factors' noise models hold it (``model.information()``).

    Linearised at ``x``, a factor with error ``e = Log(z^-1 h)``, ``h = between(x_k, x_k+1)``,
    constrains ``J (d_k+1 - A_k d_k)`` with ``A_k = Ad(h^-1)`` and ``J`` =
    :func:`local_jacobian` at ``e``. Later factors carry no information about earlier poses,
    so ``S_k+1 = A_k S_k A_k^T + Q_k`` with ``Q_k^-1 = sum_f J_f^T W_f J_f``: iSAM2's
    ``marginalCovariance`` of the same linear system, in closed form. Vectorised in the frame
    of pose 0: with ``G_k = Ad(between(x_0, x_k))`` (so ``A_k = G_k+1^-1 G_k``),
    ``S_k = G_k^-1 (S_0 + sum_{j < k} G_j+1 Q_j G_j+1^T) G_k^-T``. Returns ``(m, 3, 3)`` for
    poses ``1 .. m``.
    """
    step = se2.between(lin_poses[:-1], lin_poses[1:])
    m = step.shape[0]
    z = np.concatenate([f[0] for f in factors])
    w = np.concatenate([f[1] for f in factors])
    used = np.asarray(np.isfinite(z).all(axis=1))
    hx = np.tile(step, (len(factors), 1))
    J = local_jacobian(se2.between(np.where(used[:, None], z, hx), hx))
    info = (np.transpose(J, (0, 2, 1)) @ w @ J).reshape(len(factors), m, 3, 3).sum(axis=0)
    Q = np.linalg.inv(info)
    rel = se2.between(lin_poses[:1], lin_poses[1:])
    G = se2.adjoint(rel)
    acc = base_cov[None] + np.cumsum(G @ Q @ np.transpose(G, (0, 2, 1)), axis=0)
    Gi = se2.adjoint(se2.inverse(rel))
    cov = Gi @ acc @ np.transpose(Gi, (0, 2, 1))
    out: Array = 0.5 * (cov + np.transpose(cov, (0, 2, 1)))
    return out
