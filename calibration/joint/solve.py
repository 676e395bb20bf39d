"""The nonlinear refinement of the joint calibration: Levenberg-Marquardt with GTSAM,
the Cauchy M-estimate by reweighting and one Gauss-Newton step."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.calibration.joint.kinds import _about_kinds, _kinds
from visiodometry.calibration.joint.model import _Groups, _jacobian, _residuals
from visiodometry.calibration.joint.noise import _Noise, _Whitener
from visiodometry.core import se2

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: Most reweighting rounds of the robust start.
ROBUST_ROUNDS = 20


class _Cache:
    """Residuals and Jacobians of all groups at one parameter vector, computed once.

    GTSAM calls each factor's error function separately; all of them see the same values,
    so evaluating the whole (vectorised) model once per distinct value keeps the cost of a
    linearisation at one numpy pass instead of one Python evaluation per factor.
    """

    def __init__(self, groups: _Groups) -> None:
        self.groups = groups
        self.key: tuple[float, ...] | None = None
        self.r: Array = np.zeros((0, 3))
        self.J: Array | None = None

    def get(self, x: Array, need_jacobian: bool) -> tuple[Array, Array | None]:
        key = tuple(float(v) for v in x)
        if key != self.key:
            self.key, self.r, self.J = key, _residuals(self.groups, x), None
        if need_jacobian and self.J is None:
            self.J = _jacobian(self.groups, x)
        return self.r, self.J


def _optimise(
    groups: _Groups,
    x0: Array,
    noise: _Noise,
    active: npt.NDArray[np.bool_],
    *,
    covariance: bool = True,
    max_iterations: int = 100,
) -> tuple[Array, Array | None, int]:
    """Levenberg-Marquardt with GTSAM over the active groups; ``(x, cov6, iterations)``.

    One ``CustomFactor`` holds all active residuals whitened with the full (correlated)
    covariance; its marginals give the covariance of the result (``None`` without
    ``covariance``).
    """
    import gtsam

    KW, KT = 0, 1
    cache = _Cache(groups)

    def values_x(values: Any) -> Array:
        p = values.atVector(KW)
        T = values.atPose2(KT)
        return np.array([p[0], p[1], p[2], T.x(), T.y(), T.theta()])

    graph = gtsam.NonlinearFactorGraph()
    white = _Whitener.build(noise, active)

    def error_all(_: Any, values: Any, H: Any) -> Array:
        r, J = cache.get(values_x(values), H is not None)
        if H is not None and J is not None:
            Jw = white.apply(J).reshape(-1, 6)
            H[0] = Jw[:, :3]
            H[1] = Jw[:, 3:]
        return np.asarray(white.apply(r[:, :, None]).reshape(-1))

    dim = 3 * len(white.index)
    graph.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(dim), [KW, KT], error_all))
    initial = gtsam.Values()
    initial.insert(KW, np.array(x0[:3], dtype=float))
    initial.insert(KT, gtsam.Pose2(*x0[3:]))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-12)
    params.setDiagonalDamping(True)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
    result = optimizer.optimize()
    x = values_x(result)
    cov6 = None
    if covariance:
        marginals = gtsam.Marginals(graph, result)
        local = marginals.jointMarginalCovariance([KW, KT]).fullMatrix()
        # Pose2's tangent is (dx, dy) in T's own frame, dtheta: rotate to the robot frame
        B = np.eye(6)
        B[3:5, 3:5] = se2.rot2(float(x[5]))
        cov6 = B @ local @ B.T
    return x, cov6, int(optimizer.iterations())


def _robust_fit(
    groups: _Groups, x0: Array, noise: _Noise, active: npt.NDArray[np.bool_]
) -> tuple[Array, int]:
    """Cauchy M-estimate (scale 1 on the Mahalanobis distance) by iterative reweighting.

    Each round weights residual ``g`` by ``1 / (1 + d_g^2)`` (``d_g`` its Mahalanobis
    distance at the current estimate, about its kind's offset) and refits: outlier
    intervals do not pull. Same fixed point as a Cauchy kernel per residual, at the cost of
    one factor per round.
    """
    x, iters = x0, 0
    kinds, scale = _kinds(groups)
    weight = np.ones(len(noise.blocks))
    for _ in range(ROBUST_ROUNDS):
        scaled = _Noise(noise.blocks / weight[:, None, None], None)
        x, _, it = _optimise(groups, x, scaled, active, covariance=False, max_iterations=5)
        iters += it
        r = _about_kinds(_residuals(groups, x), kinds, scale, active)
        new = 1.0 / (1.0 + noise.mahalanobis2(r))
        settled = np.max(np.abs(new - weight)[active]) < 0.01
        weight = new
        if settled:
            break
    return x, iters


def _gauss_newton_step(
    groups: _Groups, x: Array, noise: _Noise, active: npt.NDArray[np.bool_]
) -> tuple[Array, Array]:
    """One Gauss-Newton step over the active groups; ``(x, inverse normal matrix)``, the
    latter in the Jacobian's tangent space (``r_L, r_R, b``, then ``T * Exp(d)``)."""
    white = _Whitener.build(noise, active)
    Jw = white.apply(_jacobian(groups, x)).reshape(-1, 6)
    rw = white.apply(_residuals(groups, x)[:, :, None]).reshape(-1)
    cov = np.linalg.inv(Jw.T @ Jw)
    d = -cov @ (Jw.T @ rw)
    out = x.copy()
    out[:3] += d[:3]
    out[3:] = se2.compose(x[3:], se2.expmap(d[3:]))
    return out, np.asarray(cov)
