"""Joint kinematic-extrinsic calibration: wheel radii, wheelbase and ``T_robot_vis`` at once.

From any drive that excites them: per interval the wheel angle increments and the motion of
the exteroceptive frame V (pose of V at the interval's end in V at its start). The robot
motion the wheels predict is the exact arc ``W_k`` of ``visiodometry.core.kinematics``; the one V
implies is ``T V_k T^-1`` with ``T = T_robot_vis`` (paper eq. 5). The residual of interval
(or group of consecutive intervals) ``k`` is::

    r_k = Log(W_k^-1 * T V_k T^-1)          (robot-frame twist: x_m, y_m, theta_rad)

Method (Censi, Franchi, Marchionni, Oriolo, "Simultaneous calibration of odometry and sensor
parameters for mobile robots", IEEE T-RO 29(2), 2013):

1. Closed-form start. The heading change is linear in ``J21 = -r_L / b`` and
   ``J22 = r_R / b``: ``theta_k = J21 dphi_L + J22 dphi_R`` (linear least squares). With
   those fixed the robot translation is ``b`` times a known vector, so ``W_k T = T V_k`` is
   linear in ``(b, x, y, cos yaw, sin yaw)``; minimising it on ``cos^2 + sin^2 = 1`` reduces
   to the smallest eigenvector of a 2x2 Schur complement. Both steps trim outliers.
2. Nonlinear refinement with GTSAM (one ``CustomFactor`` holding all whitened residuals,
   Levenberg-Marquardt): first reweighted as a Cauchy M-estimate (outlier intervals do not
   pull), then, with the outliers found by their Mahalanobis distance removed, with the
   Gaussian model below, whose marginals give the covariance of the result.

Noise: either known (``vis_covariance`` of the V motions and ``wheel_sigma_rad``, the
quantisation sigma of one wheel angle reading), propagated to every residual; or, when
neither is given, estimated from the data (what Censi et al. do): a diagonal covariance per
kind of manoeuvre (spot rotations, straight runs, turns about one wheel, each way: the
noise of a spot rotation is not that of a straight run).

Model error. On real data the residuals of one kind of manoeuvre share an offset that does
not average out: on Censi's l90 drive the mean heading residual of the two runs of
clockwise spot rotations is -0.061 and -0.052 degrees, of counter-clockwise ones -0.016 and
-0.011 degrees, each with a standard error of 0.009. Fitted from the spot rotations and one
kind of turn about one wheel, the wheelbase comes out between 85.8 and 90.4 mm, where
independent noise gives each fit a 1-sigma of 0.7 %. So the covariance holds, besides the
noise, one random offset per kind (sectors of the direction of ``(dphi_L, dphi_R)``,
:data:`KIND_SECTORS`), of size proportional to the group's wheel motion, with a diagonal
variance estimated from how far the kinds disagree beyond their noise (``model_sigma``;
only when they disagree beyond it at the 1 % level, :data:`HETEROGENEITY_Z`: on simulated
drives without model error there is none). More of one manoeuvre then stops helping once
its offset dominates: a parameter is as good as the variety of manoeuvres that determine
it, and the advice for a poorly determined one is the manoeuvre that would cut its
variance most, judged from this covariance.

Symmetries. Besides the mirror below, wheel data ``(-dphi_R, -dphi_L)`` fit exactly as
well as ``(dphi_L, dphi_R)``, with the radii exchanged and ``T`` turned by 180 degrees: the
robot's forward taken as its back. With the radii free in sign, negated wheels, swapped
wheels and a mirrored V (its y and theta negated) all fit exactly, with both radii negative
and V put at three different mountings; only a nominal mounting tells them apart. One
negative radius is one encoder counting backwards. Radii of implausible size are units:
increments in degrees or ticks, V translations in millimetres (see :func:`_diagnose`).

The model has an exact mirror ambiguity: negative radii and wheelbase with ``T`` turned by
180 degrees about the robot origin predict the same motions; the physical solution
(positive wheelbase) is returned. The camera scale (from the tape calibration) and the
wheel radii are not both observable from driving: scaling V by ``k`` scales the radii,
wheelbase and the position of V by ``k`` and fits equally well. The radii are therefore
exactly as good as the tape scale; ``scale_rel_sigma`` adds its uncertainty.

Quantised encoders: one tick error on an interval of a 25 fps recording is 15 % of the wheel
motion, but it does not accumulate (the count is exact up to the last tick). Grouping
``window`` consecutive intervals into one residual (compose the V motions, compose the
per-interval arcs) keeps the error of one tick while the motion grows: use about one second.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.core import kinematics, se2
from visiodometry.core.checks import finite_array
from visiodometry.core.errors import CalibrationError, CalibrationWarning, InputError
from visiodometry.core.rig import Wheels

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: Order of the estimated parameters, with the rig's dotted names.
PARAMETER_NAMES = (
    "wheels.radius_left_m",
    "wheels.radius_right_m",
    "wheels.wheelbase_m",
    "T_robot_vis.x_m",
    "T_robot_vis.y_m",
    "T_robot_vis.yaw_rad",
)

#: Mahalanobis distance squared beyond which a residual is an outlier: the chi-square
#: (3 dof) quantile at 0.999: one clean residual in a thousand is dropped, which costs little,
#: while an interval with a failed shift of a few pixels inside a group is caught.
OUTLIER_CHI2 = 16.27

#: The same for single intervals screened inside groups: the chi-square quantile at 1 - 1e-6.
#: A single interval's residual is less Gaussian (one encoder tick is a large part of it,
#: and the two wheels' ticks are correlated when they turn in lockstep), so the bound is
#: wider; a failed exteroceptive motion is far beyond it in the lateral component anyway.
SCREEN_CHI2 = 30.7

#: Less rotation than this (sum of |heading change|) leaves wheelbase and V's position free.
MIN_ROTATION_RAD = math.radians(5.0)

#: Below this share of the wheel motion, "no translation" / "no rotation".
MIN_SHARE = 0.02

#: Least circular spread (1 - resultant length) of the wheel ratio ``dphi_R : dphi_L`` over
#: the residuals, as a doubled angle (direction-free): less than this is one wheel-speed
#: ratio throughout (within about 5 %), which cannot separate the radii.
MIN_RATIO_SPREAD = 5e-3

#: Manoeuvre kinds for the model error: sectors of the direction of ``(dphi_L, dphi_R)``,
#: centred on straight runs, spot rotations and turns about one standing wheel, each way.
KIND_SECTORS = 8

#: Fewer residuals than this in a kind: its noise is the pooled estimate, not its own.
MIN_KIND_RESIDUALS = 30

#: Fewer residuals than this in a kind: outlier tests do not remove its offset.
MIN_KIND_OFFSET = 5

#: Most alternations of fit and model-error estimate (they settle in three or four).
MODEL_ITERATIONS = 8

#: The kinds of manoeuvre must disagree beyond their noise at this level (standard normal
#: quantile: 1 % of drives without model error) before a model error is estimated; a
#: variance from a few kinds is too noisy to be added where there is none (on clean
#: simulated drives it inflated the radii's sigma up to twelvefold in half of them).
HETEROGENEITY_Z = 2.326

#: Most reweighting rounds of the robust start.
ROBUST_ROUNDS = 20

#: Plausible wheel radius per wheelbase (differential-drive robots are at about 0.05-0.6:
#: small wheels under a wide cart, large ones on a narrow robot), and plausible wheelbase
#: in metres; outside them the units are wrong (wheel increments in degrees give 1/57 of
#: the ratio, encoder ticks less still, millimetres of V a 1000 times larger wheelbase).
RADIUS_PER_WHEELBASE = (0.04, 2.0)
WHEELBASE_M = (0.01, 20.0)

#: 1-sigma bounds beyond which a parameter is reported as poorly determined.
WEAK_RELATIVE = 0.01  # radii and wheelbase: 1 %
WEAK_POSITION_M = 0.005
WEAK_YAW_RAD = math.radians(1.0)


@dataclass(frozen=True, eq=False)
class JointCalibration:
    """The result of :func:`calibrate_joint`.

    ``wheels`` and ``T_robot_vis`` are the estimate; ``covariance`` its 6x6 covariance in
    the order of :data:`PARAMETER_NAMES` (``T_robot_vis`` as ``(x_m, y_m, yaw_rad)`` in the
    robot frame). ``initial`` is the closed-form start in the same order. Per residual
    (group of intervals ``groups[g] = (start, stop)``): ``residuals`` (robot-frame twist
    ``x_m, y_m, theta_rad``), ``mahalanobis2`` and ``inlier``. ``noise_estimated`` tells
    whether the residual covariance was estimated from the data; ``residual_sigma`` is its
    per-component 1-sigma (median over residuals where it was propagated or estimated per
    kind of manoeuvre); ``model_sigma`` the 1-sigma of the model error shared by the
    residuals of one kind (``x_m, y_m, theta_rad`` at the median wheel motion per residual;
    see the module docstring), which ``covariance`` includes.
    """

    wheels: Wheels
    T_robot_vis: Array
    covariance: Array
    initial: Array
    groups: IntArray
    residuals: Array
    mahalanobis2: Array
    inlier: npt.NDArray[np.bool_]
    screened: IntArray
    window: int
    noise_estimated: bool
    residual_sigma: Array
    model_sigma: Array
    scale_rel_sigma: float
    iterations: int
    warnings: tuple[str, ...] = field(default=())

    @property
    def values(self) -> Array:
        """The estimate as a vector in the order of :data:`PARAMETER_NAMES`."""
        w = self.wheels
        return np.array([w.radius_left_m, w.radius_right_m, w.wheelbase_m, *self.T_robot_vis])

    @property
    def uncertainty(self) -> dict[str, float]:
        """1-sigma of each parameter, keyed by its dotted rig name."""
        sd = np.sqrt(np.maximum(np.diag(self.covariance), 0.0))
        return {name: float(s) for name, s in zip(PARAMETER_NAMES, sd)}

    def residual_stats(self) -> dict[str, float | int]:
        """Residual statistics of the inliers (RMS per component) and counts."""
        r = self.residuals[self.inlier]
        dof = max(3 * len(r) - 6, 1)
        return {
            "residuals": len(self.residuals),
            "outliers": int(np.count_nonzero(~self.inlier)),
            "rms_x_mm": float(np.sqrt(np.mean(r[:, 0] ** 2)) * 1e3),
            "rms_y_mm": float(np.sqrt(np.mean(r[:, 1] ** 2)) * 1e3),
            "rms_theta_deg": float(np.degrees(np.sqrt(np.mean(r[:, 2] ** 2)))),
            "chi2_per_dof": float(np.sum(self.mahalanobis2[self.inlier]) / dof),
        }


# --------------------------------------------------------------------------- data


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


def _wheel_noise(groups: _Groups, x: Array, sigma_rad: float) -> tuple[Array, Array]:
    """Residual covariance from the quantisation of the wheel angle readings.

    Interval ``k`` of a group spans readings ``c_k`` and ``c_{k+1}``; an error in reading
    ``c_j`` enters interval ``j - 1`` with ``+`` and interval ``j`` with ``-``. Every reading
    of the group (its two ends and those inside, which bend the composed path) contributes
    ``sigma_rad**2 * D_j D_j^T`` with ``D_j = dr/dphi_{j-1} - dr/dphi_j``, per wheel,
    independently. Consecutive groups share the reading between them, which correlates
    their residuals: ``cross[g] = Cov(r_{g+1}, r_g)`` (zero where they are not contiguous).
    """
    G, w = groups.phi_l.shape
    cov = np.zeros((G, 3, 3))
    cross = np.zeros((G, 3, 3))
    if sigma_rad <= 0:
        return cov, cross
    h = 1e-6
    rows = np.arange(G)
    contiguous = np.zeros(G, dtype=bool)
    contiguous[:-1] = groups.spans[1:, 0] == groups.spans[:-1, 1]
    for side in ("l", "r"):
        dphi = np.zeros((G, w + 2, 3))  # dr/dphi_k at position k + 1, zero padding around
        for k in range(w):
            col = np.full(G, k, dtype=np.int64)
            plus = _shifted(groups, side, rows, col, h)
            minus = _shifted(groups, side, rows, col, -h)
            d = (_residuals(plus, x) - _residuals(minus, x)) / (2 * h)
            d[k > groups.last] = 0.0  # padding is not an interval
            dphi[:, k + 1] = d
        D = dphi[:, :-1] - dphi[:, 1:]  # (G, w + 1, 3): readings c_0 .. c_w
        cov += sigma_rad**2 * np.einsum("gji,gjk->gik", D, D)
        first = D[:, 0]
        last = D[rows, groups.last + 1]
        cross[:-1] += sigma_rad**2 * np.einsum("gi,gj->gij", first[1:], last[:-1])
    cross[~contiguous] = 0.0
    return cov, cross


def _shifted(groups: _Groups, side: str, rows: IntArray, col: IntArray, h: float) -> _Groups:
    pl, pr = groups.phi_l.copy(), groups.phi_r.copy()
    (pl if side == "l" else pr)[rows, col] += h
    return _Groups(pl, pr, groups.vis, groups.vis_cov, groups.spans, groups.last)


@dataclass(frozen=True)
class _Noise:
    """Residual covariance: per-group blocks, cross blocks between neighbours and the model
    error shared by the groups of one manoeuvre kind.

    ``Cov(r_g, r_h) = blocks[g]`` (``g == h``), ``cross[h]`` (``g == h + 1``), plus
    ``scale[g] * scale[h] * diag(model_var)`` when ``kinds[g] == kinds[h]``.
    """

    blocks: Array  # (G, 3, 3)
    cross: Array | None  # (G, 3, 3): cross[g] = Cov(r_{g+1}, r_g); None: independent
    kinds: IntArray | None = None  # (G,) manoeuvre kind of each group (see _kinds)
    scale: Array | None = None  # (G,) size of each group's wheel motion, median 1
    model_var: Array | None = None  # (3,) variance of the model error per kind at scale 1

    def with_model(self, kinds: IntArray, scale: Array, model_var: Array) -> _Noise:
        return _Noise(self.blocks, self.cross, kinds, scale, np.asarray(model_var, dtype=float))

    def marginal(self) -> Array:
        """Per-group ``(G, 3, 3)`` covariance including the model error."""
        if self.model_var is None or self.scale is None:
            return self.blocks
        return self.blocks + (self.scale**2)[:, None, None] * np.diag(self.model_var)

    def mahalanobis2(self, r: Array) -> Array:
        """Per-group ``r^T C^-1 r`` with the marginal blocks."""
        return np.asarray(np.einsum("gi,gij,gj->g", r, np.linalg.inv(self.marginal()), r))


def _residual_covariance(
    groups: _Groups, x: Array, wheel_sigma_rad: float, fallback: Array | None
) -> _Noise:
    """Propagated residual covariance (V noise through ``Ad_T``, wheel quantisation), or
    ``fallback`` (one ``(3, 3)`` or per group ``(G, 3, 3)``) when the noise is estimated."""
    if groups.vis_cov is None and fallback is not None:
        return _Noise(np.broadcast_to(fallback, (len(groups.vis), 3, 3)).copy(), None)
    cov, cross = _wheel_noise(groups, x, wheel_sigma_rad)
    if groups.vis_cov is not None:
        Ad = se2.adjoint(x[3:])
        cov = cov + Ad @ groups.vis_cov @ Ad.T
    # a tiny floor keeps a perfectly noiseless component invertible
    cov = cov + np.eye(3) * 1e-14
    return _Noise(cov, cross if np.any(cross) else None)


@dataclass(frozen=True)
class _Whitener:
    """Whitening of the active residuals: ``e = C^-1/2 v`` for ``C`` of :class:`_Noise`.

    First the block Cholesky of the block-tridiagonal part, ``C0 = L L^T`` with diagonal
    blocks ``L_a`` and sub-diagonal blocks ``M_a``: the forward substitution ``e_a = L_a^-1
    (v_a - M_a e_{a-1})``. The model error adds ``F F^T`` (``F`` one column per kind and
    component, whitened by ``L``). With ``F^T F = V diag(lam) V^T``, ``(I + F F^T)^-1/2 = I
    + F K F^T`` with ``K = V diag(f(lam)) V^T``, ``f(lam) = ((1 + lam)^-1/2 - 1) / lam =
    -1 / (sqrt(1 + lam) (1 + sqrt(1 + lam)))`` (finite at ``lam = 0``).
    """

    index: IntArray
    Linv: Array  # (A, 3, 3)
    M: Array | None  # (A, 3, 3), M[0] = 0
    F: Array | None = None  # (3A, c) model-error columns, whitened by L
    K: Array | None = None  # (c, c)

    @staticmethod
    def build(noise: _Noise, active: npt.NDArray[np.bool_]) -> _Whitener:
        idx = np.flatnonzero(active).astype(np.int64)
        blocks = noise.blocks[idx]
        if noise.cross is None:
            L = np.linalg.cholesky(blocks)
            white = _Whitener(idx, np.linalg.inv(L), None)
        else:
            A = len(idx)
            Linv = np.zeros((A, 3, 3))
            M = np.zeros((A, 3, 3))
            prev_Linv: Array | None = None
            for a, g in enumerate(idx):
                D = blocks[a]
                if a > 0 and idx[a - 1] == g - 1 and prev_Linv is not None:
                    # M L_prev^T = Cov(r_g, r_{g-1})
                    M[a] = noise.cross[g - 1] @ prev_Linv.T
                    D = D - M[a] @ M[a].T
                L = np.linalg.cholesky(D)
                Linv[a] = np.linalg.inv(L)
                prev_Linv = Linv[a]
            white = _Whitener(idx, Linv, M)
        if noise.model_var is None or noise.kinds is None or noise.scale is None:
            return white
        F = _model_columns(noise.kinds, noise.scale, noise.model_var)
        if F.shape[2] == 0:
            return white
        Fw = white._block_apply(F[idx]).reshape(3 * len(idx), -1)
        lam, V = np.linalg.eigh(Fw.T @ Fw)
        root = np.sqrt(1.0 + np.maximum(lam, 0.0))
        K = (V * (-1.0 / (root * (1.0 + root)))) @ V.T
        return _Whitener(idx, white.Linv, white.M, Fw, K)

    def _block_apply(self, va: Array) -> Array:
        if self.M is None:
            return np.asarray(self.Linv @ va)
        out = np.zeros_like(va)
        for a in range(len(va)):
            rhs = va[a] - self.M[a] @ out[a - 1] if a > 0 else va[a]
            out[a] = self.Linv[a] @ rhs
        return out

    def apply(self, v: Array) -> Array:
        """Whiten ``(G, 3, k)`` per-group vectors (all groups; the active ones are used)."""
        out = self._block_apply(v[self.index])
        if self.F is None or self.K is None:
            return out
        flat = out.reshape(3 * len(self.index), -1)
        flat = flat + self.F @ (self.K @ (self.F.T @ flat))
        return np.asarray(flat.reshape(out.shape))


def _model_columns(kinds: IntArray, scale: Array, model_var: Array) -> Array:
    """``(G, 3, c)``: one column per kind and component with a positive model variance."""
    G = len(kinds)
    cols = []
    for kind in np.unique(kinds):
        member = (kinds == kind) * scale
        if not np.any(member):
            continue
        for i in range(3):
            if model_var[i] > 0:
                col = np.zeros((G, 3))
                col[:, i] = member * math.sqrt(float(model_var[i]))
                cols.append(col)
    return np.stack(cols, axis=-1) if cols else np.zeros((G, 3, 0))


# --------------------------------------------------------------------------- model error


def _kinds(groups: _Groups) -> tuple[IntArray, Array]:
    """Manoeuvre kind and motion size of every group.

    The kind is the direction of the wheel increments ``(dphi_L, dphi_R)`` in one of
    :data:`KIND_SECTORS` equal sectors centred on straight runs, spot rotations and turns
    about one standing wheel, each way (0: left wheel forward alone, counter-clockwise in
    steps of 45 degrees); groups that do not move are a kind of their own,
    ``KIND_SECTORS``. The size is ``|dphi_L| + |dphi_R|`` over its median over the moving
    groups (standing still: 0, no motion and no model error).
    """
    PL = groups.phi_l.sum(axis=1)
    PR = groups.phi_r.sum(axis=1)
    width = 2.0 * math.pi / KIND_SECTORS
    kinds = np.round(np.arctan2(PR, PL) / width).astype(np.int64) % KIND_SECTORS
    size = np.abs(PL) + np.abs(PR)
    moving = size > 0
    kinds[~moving] = KIND_SECTORS
    scale = size / np.median(size[moving]) if moving.any() else size
    return kinds, scale


def _about_kinds(r: Array, kinds: IntArray, scale: Array, sel: npt.NDArray[np.bool_]) -> Array:
    """Residuals less their kind's robust offset (``scale`` times the median over the kind's
    selected residuals of ``r / scale``): what outlier tests judge, so that a kind whose
    model error stands out of the noise is not taken for outliers as a whole."""
    out = r.copy()
    for kind in np.unique(kinds[sel]):
        members = (kinds == kind) & (scale > 0)
        chosen = members & sel
        if np.count_nonzero(chosen) < MIN_KIND_OFFSET:
            continue
        offset = np.median(r[chosen] / scale[chosen, None], axis=0)
        out[members] -= scale[members, None] * offset
    return np.asarray(out)


def _kind_noise(r: Array, kinds: IntArray, scale: Array, sel: npt.NDArray[np.bool_]) -> Array:
    """``(G, 3, 3)`` diagonal noise per kind, from the scatter about each kind's model error.

    Within a kind the residuals scatter about ``scale * u`` (the kind's own offset); their
    variance about that offset is the noise. Kinds with fewer than
    :data:`MIN_KIND_RESIDUALS` selected residuals take the pooled value.
    """
    var = np.zeros((len(r), 3))
    pooled_ss = np.zeros(3)
    pooled_dof = 0
    own = np.zeros(len(r), dtype=bool)
    for kind in np.unique(kinds[sel]):
        m = sel & (kinds == kind)
        a = scale[m]
        na = float(np.linalg.norm(a))
        dev = r[m] - (np.outer(a / na, (a / na) @ r[m]) if na > 0 else 0.0)
        ss = np.sum(dev**2, axis=0)
        pooled_ss += ss
        pooled_dof += int(np.count_nonzero(m)) - 1
        if np.count_nonzero(m) >= MIN_KIND_RESIDUALS:
            var[kinds == kind] = ss / (np.count_nonzero(m) - 1)
            own[kinds == kind] = True
    var[~own] = pooled_ss / max(pooled_dof, 1)
    var = np.maximum(var, 1e-24)
    return np.asarray(np.einsum("gi,ij->gij", var, np.eye(3)))


def _chi2_quantile(dof: int, z: float) -> float:
    """Quantile of chi-square(``dof``) at the standard normal quantile ``z`` (Wilson and
    Hilferty 1931: within 1 % of the exact value from 3 degrees of freedom on)."""
    k = max(dof, 1)
    return float(k * (1.0 - 2.0 / (9.0 * k) + z * math.sqrt(2.0 / (9.0 * k))) ** 3)


def _model_variance(
    noise: _Noise,
    kinds: IntArray,
    scale: Array,
    r: Array,
    J: Array,
    active: npt.NDArray[np.bool_],
    cov_local: Array,
) -> tuple[Array, float, int]:
    """Moment estimate of the per-kind model error variance (one value per component),
    with the kinds' heterogeneity statistic ``(Q, dof)``.

    Per kind ``c`` the residuals projected on its unit scale vector ``a_c / |a_c|`` give
    ``rho_c``; at the weighted least-squares solution ``E[rho_c rho_c^T] = P_c C_e P_c^T +
    |a_c|^2 Sigma_u - (P_c J) Cov (P_c J)^T``. Summed over the kinds this is solved for
    the diagonal ``Sigma_u`` (negative values mean none: 0; DerSimonian and Laird's
    estimator of a between-study variance, 1986). ``Q`` sums ``rho_ci^2`` over its
    expectation without model error, over the ``dof`` kind-components the fit does not
    absorb (at least a tenth of their variance left): about chi-square(dof) when the kinds
    agree within their noise (Cochran's Q).
    """
    num = np.zeros(3)
    den = 0.0
    q, dof = 0.0, 0
    idx = np.flatnonzero(active)
    for kind in np.unique(kinds[idx]):
        m = idx[kinds[idx] == kind]
        a = scale[m]
        na2 = float(a @ a)
        if na2 == 0:
            continue
        ah = a / math.sqrt(na2)
        rho = ah @ r[m]
        PJ = np.einsum("g,gia->ia", ah, J[m])
        Ce = np.einsum("g,gij->ij", ah**2, noise.blocks[m])
        if noise.cross is not None:
            nxt = np.flatnonzero(np.diff(m) == 1)  # m[k + 1] == m[k] + 1: neighbours
            X = np.einsum("k,kij->ij", ah[nxt] * ah[nxt + 1], noise.cross[m[nxt]])
            Ce = Ce + X + X.T
        h = np.einsum("ia,ab,ib->i", PJ, cov_local, PJ)
        num += rho**2 - np.diag(Ce) + h
        den += na2
        left = np.diag(Ce) - h
        free = left > 0.1 * np.diag(Ce)
        q += float(np.sum(rho[free] ** 2 / left[free]))
        dof += int(np.count_nonzero(free))
    var = np.maximum(num / den, 0.0) if den > 0 else np.zeros(3)
    return var, q, dof


# --------------------------------------------------------------------------- closed form


def _robust_sigma(values: Array) -> float:
    """1.4826 * median absolute deviation (scale of a Gaussian, blind to outliers)."""
    med = np.median(values)
    return float(1.4826 * np.median(np.abs(values - med)))


def _unit_arcs(groups: _Groups, J21: float, J22: float) -> Array:
    """Composed robot motions with the wheelbase set to 1 (translations are ``1/b`` of the
    true ones): per interval the twist ``((J22 phi_R - J21 phi_L) / 2, 0, J21 phi_L + J22
    phi_R)``."""
    pl, pr = groups.phi_l, groups.phi_r
    twist = np.stack([(J22 * pr - J21 * pl) / 2.0, np.zeros_like(pl), J21 * pl + J22 * pr], axis=-1)
    return se2.cumulative(se2.expmap(twist))[:, -1]


def _closed_form(
    groups: _Groups, use: npt.NDArray[np.bool_]
) -> tuple[Array, npt.NDArray[np.bool_]]:
    """Censi et al. 2013 closed form with trimming; returns ``(x0, used)``.

    The wheelbase is positive (of the two mirror solutions); the radii come out with the
    signs the data give them (see :func:`_diagnose`).
    """
    PL = groups.phi_l.sum(axis=1)
    PR = groups.phi_r.sum(axis=1)
    th = groups.vis[:, 2]
    keep = use.copy()
    for _ in range(4):
        L = np.stack([PL[keep], PR[keep]], axis=-1)
        J21, J22 = np.linalg.lstsq(L, th[keep], rcond=None)[0]
        e = th - (J21 * PL + J22 * PR)
        s = max(_robust_sigma(e[use]), 1e-12)
        new = use & (np.abs(e) <= 4.0 * s)
        if np.array_equal(new, keep):
            break
        keep = new
    keep2 = keep.copy()
    for _ in range(4):
        unit = _unit_arcs(groups, float(J21), float(J22))
        C = unit[:, :2]
        c, s_ = np.cos(th), np.sin(th)
        vx, vy = groups.vis[:, 0], groups.vis[:, 1]
        # b C + (R(th) - I) l = R(yaw) v  ->  rows . (b, lx, ly, cos yaw, sin yaw) = 0
        A = np.zeros((len(th), 2, 5))
        A[:, 0] = np.stack([C[:, 0], c - 1.0, -s_, -vx, vy], axis=-1)
        A[:, 1] = np.stack([C[:, 1], s_, c - 1.0, -vy, -vx], axis=-1)
        M = np.einsum("gia,gib->ab", A[keep2], A[keep2])
        M11, M12, M22 = M[:3, :3], M[:3, 3:], M[3:, 3:]
        try:
            S = M22 - M12.T @ np.linalg.solve(M11, M12)
        except np.linalg.LinAlgError as err:
            raise CalibrationError(
                "joint calibration: the closed-form start is singular; the data do not excite "
                "wheelbase and sensor position (drive spot rotations and straight runs)"
            ) from err
        _, evecs = np.linalg.eigh(S)
        cs = evecs[:, 0]
        x3 = -np.linalg.solve(M11, M12 @ cs)
        if x3[0] < 0:  # the mirror solution: choose the positive wheelbase
            x3, cs = -x3, -cs
        e2 = np.linalg.norm(np.einsum("gia,a->gi", A, np.concatenate([x3, cs])), axis=1)
        s2 = max(_robust_sigma(e2[keep2]), 1e-15)
        new = keep & (e2 <= np.median(e2[keep2]) + 4.0 * s2)
        if np.array_equal(new, keep2):
            break
        keep2 = new
    b = float(x3[0])
    rl, rr = -float(J21) * b, float(J22) * b
    x0 = np.array([rl, rr, b, x3[1], x3[2], math.atan2(cs[1], cs[0])])
    return x0, keep2


# --------------------------------------------------------------------------- diagnoses


def _mm_deg(T: Array) -> str:
    return f"({T[0] * 1e3:.1f} mm, {T[1] * 1e3:.1f} mm, {math.degrees(T[2]):.1f} degrees)"


def _fit_volume(groups: _Groups, x: Array) -> float:
    """Log of the product over x, y, theta of the robust residual scale at ``x`` relative
    to the robust scale of the V motions (so that rescaling one component does not count
    as a better fit)."""
    r = _residuals(groups, x)
    rel = np.sqrt(np.median(r**2, axis=0)) / np.sqrt(np.median(groups.vis**2, axis=0) + 1e-300)
    return float(np.sum(np.log(rel + 1e-300)))


def _sign_hypotheses(x0: Array) -> list[tuple[str, str, Array, Array]]:
    """For a closed-form solution with both radii negative: the three repairs that fit the
    data exactly, as ``(cause, fix, radii, T_robot_vis)`` of the physical solution each
    implies.

    With free signs the model fits all three exactly (module docstring): negated wheels are
    absorbed by negative radii; swapped wheels are negated wheels of the robot turned by 180
    degrees (``T`` turned, radii swapped); a mirrored V is negated wheels seen through the
    reflection ``x -> -x`` of the robot frame.
    """
    rl, rr = float(x0[0]), float(x0[1])
    T = x0[3:]
    turned = se2.compose([0.0, 0.0, math.pi], T)
    reflected = np.array([-T[0], T[1], float(se2.wrap_angle(math.pi - T[2]))])
    return [
        (
            "both wheel increments have the wrong sign (or the V motions are inverted, start "
            "pose in end pose)",
            "negate dphi_left_rad and dphi_right_rad",
            np.array([-rl, -rr]),
            np.array(T, dtype=float),
        ),
        (
            "the left and right wheels are swapped",
            "swap dphi_left_rad and dphi_right_rad",
            np.array([-rr, -rl]),
            turned,
        ),
        (
            "V's motion is mirrored (its y and theta negated: a left-handed sensor frame, or a "
            "camera's mirrored flag set the wrong way)",
            "negate y and theta of vis_motion",
            np.array([-rl, -rr]),
            reflected,
        ),
    ]


def _nominal_distance(T: Array, nominal: Array, wheelbase_m: float) -> float:
    """Distance of a mounting from the nominal one: yaw in 10 degrees plus position in
    tenths of the wheelbase."""
    dyaw = abs(float(se2.wrap_angle(T[2] - nominal[2])))
    return dyaw / math.radians(10.0) + float(np.hypot(*(T[:2] - nominal[:2]))) / (0.1 * wheelbase_m)


def _check_nominal(x0: Array, nominal: Array) -> None:
    """Raise when a physical solution puts V far from the nominal mounting and one of the
    double errors that fit the data as well (with positive radii) puts it there."""
    T, b = x0[3:], float(x0[2])
    here = _nominal_distance(T, nominal, b)
    if here <= 2.0:
        return
    images = [
        (
            "the wheels look swapped and negated (the robot's forward is its back)",
            "swap dphi_left_rad and dphi_right_rad and negate both",
            se2.compose([0.0, 0.0, math.pi], T),
        ),
        (
            "the wheels look swapped and V's motion mirrored (its y and theta negated)",
            "swap dphi_left_rad and dphi_right_rad and negate y and theta of vis_motion",
            np.array([T[0], -T[1], -T[2]]),
        ),
        (
            "the wheels look negated and V's motion mirrored (its y and theta negated)",
            "negate dphi_left_rad, dphi_right_rad and y and theta of vis_motion",
            np.array([-T[0], T[1], float(se2.wrap_angle(math.pi - T[2]))]),
        ),
    ]
    d = np.array([_nominal_distance(img[2], nominal, b) for img in images])
    near = [images[k] for k in np.argsort(d) if 3.0 * d[k] < here and d[k] <= 3.0 * d.min()]
    if not near:
        return
    said = f"joint calibration: the data fit with V at {_mm_deg(T)}, far from the nominal "
    said += f"mounting {_mm_deg(nominal)}"
    if len(near) == 1:
        cause, fix, img = near[0]
        raise CalibrationError(
            f"{said}: {cause}, which fits as well and puts V at {_mm_deg(img)}; {fix} (or "
            "correct nominal_T_robot_vis)"
        )
    listed = "; or ".join(f"{cause}: V at {_mm_deg(img)}" for cause, _, img in near)
    raise CalibrationError(
        f"{said}; these fit as well and put V near it: {listed}; the one that matches the "
        "sensor's mounting is the cause (or correct nominal_T_robot_vis)"
    )


def _units_problem(radii: Array, wheelbase_m: float, ticks_per_rev: int | None) -> str | None:
    """What is implausible about physical radii and wheelbase, and the likely unit; None
    when they are plausible (see :data:`RADIUS_PER_WHEELBASE`, :data:`WHEELBASE_M`)."""
    lo, hi = RADIUS_PER_WHEELBASE
    r = float(np.mean(radii))
    ratio = r / wheelbase_m
    said = (
        f"the wheel radii come out {radii[0] * 1e3:.3g} mm and {radii[1] * 1e3:.3g} mm on a "
        f"wheelbase of {wheelbase_m * 1e3:.4g} mm"
    )
    if ratio < lo:
        ticks = ""
        if ticks_per_rev is not None:
            as_ticks = r * ticks_per_rev / (2.0 * math.pi)
            ticks = f", as ticks of the nominal {ticks_per_rev} per turn {as_ticks * 1e3:.3g} mm"
        if lo <= ratio * 180.0 / math.pi <= hi:
            return (
                f"{said} ({ratio:.2g} of it): the wheel increments are not in radians; as "
                f"degrees the radii would be {r * 180 / math.pi * 1e3:.3g} mm{ticks}: convert "
                "dphi_left_rad and dphi_right_rad to radians (degrees: pi / 180; encoder "
                "ticks: 2 pi / ticks per revolution)"
            )
        return (
            f"{said} ({ratio:.2g} of it): the wheel increments are neither radians nor "
            f"degrees (encoder ticks?){ticks}: convert dphi_left_rad and dphi_right_rad with "
            "2 pi / ticks per revolution"
        )
    if ratio > hi:
        if lo <= ratio / (2.0 * math.pi) <= hi:
            return (
                f"{said} ({ratio:.2g} times it): the wheel increments look like revolutions, "
                f"not radians (the radii would be {r / (2 * math.pi) * 1e3:.3g} mm); "
                "convert dphi_left_rad and dphi_right_rad with 2 pi"
            )
        return f"{said} ({ratio:.2g} times it): check the unit of the wheel increments (radians)"
    b_lo, b_hi = WHEELBASE_M
    if wheelbase_m > b_hi:
        if b_lo <= wheelbase_m / 1000.0 <= b_hi:
            return (
                f"{said}: the V translations look like millimetres, not metres (they would give "
                f"a wheelbase of {wheelbase_m:.4g} mm); convert x and y of vis_motion to metres"
            )
        return f"{said}: the V translations are not in metres; check the camera scale"
    if wheelbase_m < b_lo:
        return (
            f"{said}: the V translations are far too small for metres; check the camera "
            "scale (metres per pixel) and the unit of x and y of vis_motion"
        )
    return None


def _diagnose(
    data: tuple[Array, Array, Array, Array | None],
    good: npt.NDArray[np.bool_],
    window: int,
    groups: _Groups,
    x0: Array,
    nominal_T: Array | None,
    ticks_per_rev: int | None,
) -> None:
    """Raise a one-line CalibrationError naming the cause when the closed-form solution
    has radii of the wrong sign or implausible size.

    Tells apart: V's rotation in degrees (the repaired data fit far better), one encoder
    counting backwards (one radius negative), and, both negative, negated wheels, swapped
    wheels and a mirrored V, which fit equally well and differ in where they put V (the
    nominal mounting, when given, chooses); and, with the signs right, implausible units.
    """
    rl, rr, b = float(x0[0]), float(x0[1]), float(x0[2])
    if rl > 0 and rr > 0 and _units_problem(np.array([rl, rr]), b, ticks_per_rev) is None:
        if nominal_T is not None:
            _check_nominal(x0, nominal_T)
        return
    head = f"joint calibration: the wheel radii come out {rl * 1e3:.3g} mm and {rr * 1e3:.3g} mm"
    pl, pr, vis, _ = data
    theta = vis[good, 2]
    deg = vis.copy()
    deg[:, 2] = np.radians(vis[:, 2])
    g_deg = _group(pl, pr, deg, None, good, window)
    try:
        x_deg, _ = _closed_form(g_deg, np.ones(len(g_deg.vis), dtype=bool))
        better = _fit_volume(groups, x0) - _fit_volume(g_deg, x_deg)
    except CalibrationError:
        better = -math.inf
    if better > math.log(10.0):
        beyond = np.abs(theta) > math.pi
        seen = f" (|theta| reaches {np.max(np.abs(theta)):.3g}, beyond pi)" if beyond.any() else ""
        raise CalibrationError(
            f"{head}: the rotation of the V motions looks like degrees, not radians{seen}: "
            f"read as degrees the data fit {math.exp(better / 3):.3g} times better per "
            "component; convert theta of vis_motion with pi / 180"
        )
    if (rl > 0) != (rr > 0):
        side = "left" if rl <= 0 else "right"
        msg = (
            f"{head}: the {side} wheel increments have the wrong sign (the {side} encoder "
            f"counts backwards); negate dphi_{side}_rad"
        )
        units = _units_problem(np.abs([rl, rr]), b, ticks_per_rev)
        raise CalibrationError(msg + (f"; also {units}" if units else ""))
    if rl <= 0 and rr <= 0:
        hyps = _sign_hypotheses(x0)
        units = _units_problem(np.abs([rl, rr]), b, ticks_per_rev)
        tail = f"; also {units}" if units else ""
        if nominal_T is not None:
            d = np.array([_nominal_distance(h[3], nominal_T, b) for h in hyps])
            order = np.argsort(d)
            if d[order[1]] > 3.0 * d[order[0]]:
                cause, fix, _, T = hyps[int(order[0])]
                raise CalibrationError(
                    f"{head}, both negative: {cause}: repaired, the data put V at {_mm_deg(T)}, "
                    f"nearest the nominal mounting {_mm_deg(nominal_T)}; {fix}{tail}"
                )
            hyps = [hyps[int(k)] for k in order if d[k] <= 3.0 * d[order[0]]]
        listed = "; ".join(f"{cause}: V at {_mm_deg(T)}" for cause, _, _, T in hyps)
        raise CalibrationError(
            f"{head}, both negative: the signs or the handedness of the wheel and V data "
            f"disagree; these repairs fit equally well and differ in where they put V: "
            f"{listed}; the one that matches the sensor's mounting is the cause (or pass "
            f"nominal_T_robot_vis to choose){tail}"
        )
    units = _units_problem(np.array([rl, rr]), b, ticks_per_rev)
    raise CalibrationError(f"joint calibration: {units}")


# --------------------------------------------------------------------------- checks


def _excitation(groups: _Groups, use: npt.NDArray[np.bool_]) -> None:
    """Raise a one-line CalibrationError naming the missing manoeuvre."""
    PL = groups.phi_l[use].sum(axis=1)
    PR = groups.phi_r[use].sum(axis=1)
    forward = float(np.sum(np.abs(PL + PR)))
    turning = float(np.sum(np.abs(PR - PL)))
    total = forward + turning
    rotation = float(np.sum(np.abs(groups.vis[use, 2])))
    n = int(np.count_nonzero(use))
    if total <= 0:
        raise CalibrationError(
            f"joint calibration: the wheels do not turn in any of the {n} intervals; "
            "drive the robot (spot rotations both ways and straight runs forward and back)"
        )
    if rotation < MIN_ROTATION_RAD or turning < MIN_SHARE * total:
        raise CalibrationError(
            f"joint calibration: the data hold almost no rotation ({math.degrees(rotation):.1f} "
            "degrees in total): the wheelbase and the position of V on the robot are not "
            "observable; add spot rotations or curves (a full turn each way)"
        )
    if forward < MIN_SHARE * total:
        raise CalibrationError(
            "joint calibration: the data hold almost no translation (the wheels turn in "
            "opposite directions throughout): only radius/wheelbase and the robot origin in V "
            "are observable, not the radii, the wheelbase or the heading of V; "
            "add straight runs forward and back"
        )
    # The ratio dphi_R : dphi_L as an angle, direction-free (doubled): a spot rotation and a
    # straight run are opposite on the doubled circle, a single ratio is one point on it.
    size = np.abs(PL) + np.abs(PR)
    weight = size * (size > 0.2 * np.median(size[size > 0]))  # ignore ticks at a stop
    doubled = 2.0 * np.arctan2(PR, PL)
    resultant = abs(np.sum(weight * np.exp(1j * doubled))) / np.sum(weight)
    if 1.0 - resultant < MIN_RATIO_SPREAD:
        moving = weight > 0
        left, right = np.abs(PL[moving]), np.abs(PR[moving])
        if np.all(left <= 1e-3 * right):
            ratio = "only the right wheel turns"
        elif np.all(right <= 1e-3 * left):
            ratio = "only the left wheel turns"
        else:
            ratio = f"right/left {float(np.median(PR[moving] / PL[moving])):.3g}"
        raise CalibrationError(
            f"joint calibration: the wheels keep one speed ratio throughout ({ratio}), so "
            "the left and right radii cannot be told apart; drive both straight runs and "
            "spot rotations"
        )
    if n < 10:
        raise CalibrationError(
            f"joint calibration: {n} usable residuals, at least 10 are needed; "
            "record a longer calibration drive"
        )


@dataclass(frozen=True)
class _Family:
    """A manoeuvre a drive can add, both ways: its name in the advice, its short name in
    the drive's content, its wheel increment directions ``(dphi_L, dphi_R)`` (wheel motion
    ``|dphi_L| + |dphi_R|`` of 2) and their kinds (sectors of :func:`_kinds`)."""

    name: str
    short: str
    directions: tuple[tuple[float, float], ...]
    kinds: tuple[int, ...]


FAMILIES = (
    _Family("spot rotations both ways", "spot rotations", ((-1, 1), (1, -1)), (3, 7)),
    _Family("straight runs forward and back", "straight runs", ((1, 1), (-1, -1)), (1, 5)),
    _Family(
        "turns about the standing right wheel (left wheel forward and back)",
        "turns about the right wheel",
        ((2, 0), (-2, 0)),
        (0, 4),
    ),
    _Family(
        "turns about the standing left wheel (right wheel forward and back)",
        "turns about the left wheel",
        ((0, 2), (0, -2)),
        (2, 6),
    ),
)

#: Adding a family must cut a variance by this share to be advised.
MIN_GAIN = 0.2


def _weak_parameters(x: Array, cov: Array) -> list[tuple[int, str]]:
    """Parameters whose 1-sigma exceeds the bounds, with the 1-sigma as said."""
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    out = []
    for i in range(6):
        if i < 3:
            weak = sd[i] > WEAK_RELATIVE * abs(x[i])
            what = f"{100 * sd[i] / abs(x[i]):.2g} %"
        elif i < 5:
            weak = sd[i] > WEAK_POSITION_M
            what = f"{sd[i] * 1e3:.2g} mm"
        else:
            weak = sd[i] > WEAK_YAW_RAD
            what = f"{math.degrees(sd[i]):.2g} degrees"
        if weak:
            out.append((i, what))
    return out


def _content(kinds: IntArray, scale: Array, active: npt.NDArray[np.bool_]) -> str:
    """The drive's share of wheel motion in each manoeuvre family, as said."""
    total = float(np.sum(scale[active]))
    parts = []
    for fam in FAMILIES:
        share = float(np.sum(scale[active & np.isin(kinds, fam.kinds)]))
        parts.append(f"{100 * share / total if total > 0 else 0.0:.0f} % {fam.short}")
    return ", ".join(parts)


def _family_gains(
    groups: _Groups, x: Array, noise: _Noise, active: npt.NDArray[np.bool_]
) -> dict[str, Array]:
    """Per family: the share by which adding it would cut each parameter's variance.

    The addition is as many residuals per direction as the drive has in a typical kind,
    each with the drive's median wheel motion and noise, and V's motion exactly as the
    estimate predicts. A direction of a kind the drive already holds shares that kind's
    model error (more of the same helps only against the noise); a new kind brings its own.
    """
    kinds, scale = _kinds(groups)
    idx = np.flatnonzero(active)
    counts = np.bincount(kinds[idx], minlength=KIND_SECTORS + 1)[:KIND_SECTORS]
    n_add = max(10, int(np.median(counts[counts > 0])))
    sizes = (np.abs(groups.phi_l) + np.abs(groups.phi_r)).sum(axis=1)
    size = float(np.median(sizes[idx]))
    unit = float(np.median(sizes[sizes > 0]))  # what _kinds divides by
    block = np.median(noise.blocks[idx], axis=0)
    B = np.eye(6)
    B[3:5, 3:5] = se2.rot2(float(x[5]))
    J_all = _jacobian(groups, x)[idx]
    base = _Noise(noise.blocks[idx], None, kinds[idx], scale[idx], noise.model_var)
    Jw = _Whitener.build(base, np.ones(len(idx), dtype=bool)).apply(J_all).reshape(-1, 6)
    before = np.diag(B @ np.linalg.inv(Jw.T @ Jw) @ B.T)
    out: dict[str, Array] = {}
    for fam in FAMILIES:
        steps = np.array([d for d in fam.directions for _ in range(n_add)]) * (size / 2.0)
        W = kinematics.arc_motion(steps[:, 0] * x[0], steps[:, 1] * x[1], float(x[2]))
        extra = _Groups(
            steps[:, :1],
            steps[:, 1:],
            se2.conjugate(se2.inverse(x[3:]), W),  # T^-1 W T: what V sees, exactly
            None,
            np.zeros((len(steps), 2), dtype=np.int64),
            np.zeros(len(steps), dtype=np.int64),
        )
        aug = _Noise(
            np.concatenate([noise.blocks[idx], np.broadcast_to(block, (len(steps), 3, 3))]),
            None,
            np.concatenate([kinds[idx], _kinds(extra)[0]]),
            np.concatenate([scale[idx], np.full(len(steps), size / unit)]),
            noise.model_var,
        )
        J = np.concatenate([J_all, _jacobian(extra, x)])
        Jw = _Whitener.build(aug, np.ones(len(J), dtype=bool)).apply(J).reshape(-1, 6)
        after = np.diag(B @ np.linalg.inv(Jw.T @ Jw) @ B.T)
        out[fam.name] = 1.0 - after / before
    return out


def _advice(
    weak: list[tuple[int, str]],
    fit_weak: set[int],
    gains: dict[str, Array],
    content: str,
    kinds: IntArray,
    active: npt.NDArray[np.bool_],
) -> list[str]:
    """One warning per weak parameter, with the family that would help it most (or the
    camera scale, when only its uncertainty makes the parameter weak)."""
    out = []
    present = set(np.unique(kinds[active]).tolist())
    for i, what in weak:
        head = f"joint calibration: {PARAMETER_NAMES[i]} is poorly determined (1-sigma {what}"
        if i not in fit_weak:
            out.append(
                f"{head}, mostly from the camera scale's uncertainty); calibrate the camera "
                "scale more precisely (tape calibration: longer tape, more placements)"
            )
            continue
        best = max(gains, key=lambda name: float(gains[name][i]))
        gain = float(gains[best][i])
        head = f"{head}; the drive holds {content})"
        if gain >= MIN_GAIN:
            fam = next(f for f in FAMILIES if f.name == best)
            more = "more " if set(fam.kinds) <= present else ""
            out.append(
                f"{head}; add {more}{best} to the calibration drive (they would cut its "
                f"variance by {100 * gain:.0f} %)"
            )
        else:
            out.append(
                f"{head}; no manoeuvre would cut its variance by {100 * MIN_GAIN:.0f} %: the "
                "manoeuvres disagree by more than their noise (model error between kinds of "
                "manoeuvre); check the time alignment of wheels and V"
            )
    return out


# --------------------------------------------------------------------------- refinement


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


def calibrate_joint(
    dphi_left_rad: npt.ArrayLike,
    dphi_right_rad: npt.ArrayLike,
    vis_motion: npt.ArrayLike,
    *,
    vis_covariance: npt.ArrayLike | None = None,
    wheel_sigma_rad: float | None = None,
    window: int | None = None,
    nominal: Wheels | None = None,
    scale_rel_sigma: float = 0.0,
    robust: bool = True,
    model_sigma: npt.ArrayLike | None = None,
    nominal_T_robot_vis: npt.ArrayLike | None = None,
) -> JointCalibration:
    """Estimate wheel radii, wheelbase and ``T_robot_vis`` from a drive (Censi et al. 2013).

    Parameters
    ----------
    dphi_left_rad, dphi_right_rad
        ``(n,)`` wheel angle increments per interval (positive: the wheel rolls the robot
        forward).
    vis_motion
        ``(n, 3)`` motion of V over each interval: pose of V at its end in V at its start,
        ``(x_m, y_m, theta_rad)``, as ``gtsam.Pose2``. Intervals with a NaN anywhere are
        skipped (a warning counts them).
    vis_covariance
        ``(3, 3)`` or ``(n, 3, 3)`` covariance of ``vis_motion`` in its tangent space (GTSAM
        convention: ``V * Exp(d)``, order x, y, theta).
    wheel_sigma_rad
        1-sigma error of one wheel angle reading (encoder quantisation: ``tick / sqrt(12)``).
        With neither this nor ``vis_covariance`` the residual covariance is estimated from
        the data; with one of them the other is taken as zero.
    window
        Consecutive intervals per residual (compose V, compose the per-interval arcs). By
        default the smallest window in which the quantisation error of the wheel readings
        is at most 0.3 % of the typical wheel motion (see :func:`auto_window`); 1 when
        ``wheel_sigma_rad`` is not given. Noisy wheel increments bias least squares
        (errors in the variables: the wheelbase comes out too large by about the relative
        variance of the increments, 2 % at 25 fps with 500-tick encoders), grouping removes
        that bias.
    nominal
        Encoder description (ticks per revolution, counter width) copied to the result's
        wheels; without it they say 1 tick per revolution and no counter wrap-around
        (``export.calibrated_rig`` keeps the rig's own encoder values either way). Its ticks
        per revolution also size the radii when wheel increments look like encoder ticks.
    scale_rel_sigma
        Relative 1-sigma of the camera scale (from the tape calibration): radii, wheelbase
        and the position of V scale with it, and the covariance includes it.
    robust
        Cauchy M-estimate first, then outliers (Mahalanobis squared over
        :data:`OUTLIER_CHI2`) removed; otherwise plain least squares over everything.
    model_sigma
        ``(3,)`` 1-sigma of the model error shared by the residuals of one kind of
        manoeuvre (``x_m, y_m, theta_rad`` at the drive's median wheel motion per residual;
        see the module docstring). By default estimated from the data (the result's
        ``model_sigma``); zeros: noise alone. Give the value of a long drive to compare a
        part of it with the whole under one noise model.
    nominal_T_robot_vis
        ``(3,)`` mounting of V as designed or roughly measured, ``(x_m, y_m, yaw_rad)``.
        Only used to name the cause among sign and handedness errors that fit the data
        equally well (they put V at different mountings).

    Returns
    -------
    JointCalibration

    Raises
    ------
    CalibrationError
        No rotation, no translation, one wheel-speed ratio throughout, too few intervals
        (the message names the manoeuvre that would provide what is missing); or inputs
        with the wrong sign, handedness or unit, named as such: one encoder counting
        backwards, both wheel increments negated, left and right swapped, V's motion
        mirrored (with the mounting each of these implies, the nominal one choosing when
        given), V's rotation in degrees, wheel increments in degrees or ticks, V
        translations in millimetres.
    InputError
        Arrays of the wrong shape, or no finite interval at all.
    """
    vis_raw = np.asarray(vis_motion, dtype=float)
    if vis_raw.ndim != 2 or vis_raw.shape[1] != 3:
        raise InputError(f"vis_motion: expected shape (n, 3), got {vis_raw.shape}")
    n = len(vis_raw)
    pl = np.asarray(dphi_left_rad, dtype=float).reshape(-1)
    pr = np.asarray(dphi_right_rad, dtype=float).reshape(-1)
    if pl.shape != (n,) or pr.shape != (n,):
        raise InputError(
            f"wheel increments: expected {n} values each (one per vis_motion row), got "
            f"{pl.shape[0]} left and {pr.shape[0]} right"
        )
    if window is not None:
        if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 1:
            raise InputError(f"window: expected a positive integer, got {window!r}")
        window = int(window)
    if not (math.isfinite(scale_rel_sigma) and scale_rel_sigma >= 0):
        raise InputError(f"scale_rel_sigma: expected a number >= 0, got {scale_rel_sigma!r}")
    cov_in: Array | None = None
    if vis_covariance is not None:
        c = np.asarray(vis_covariance, dtype=float)
        if c.shape == (3, 3):
            c = np.broadcast_to(c, (n, 3, 3)).copy()
        if c.shape != (n, 3, 3):
            raise InputError(f"vis_covariance: expected shape (3, 3) or ({n}, 3, 3), got {c.shape}")
        cov_in = c
    nominal_T = (
        None
        if nominal_T_robot_vis is None
        else finite_array("nominal_T_robot_vis", nominal_T_robot_vis, (3,))
    )
    fixed_model_var: Array | None = None
    if model_sigma is not None:
        ms = finite_array("model_sigma", model_sigma, (3,))
        if np.any(ms < 0):
            raise InputError(f"model_sigma: expected three numbers >= 0, got {ms.tolist()}")
        fixed_model_var = ms**2
    if wheel_sigma_rad is not None:
        finite_array("wheel_sigma_rad", [wheel_sigma_rad], (1,))
        if wheel_sigma_rad < 0:
            raise InputError(f"wheel_sigma_rad: expected a number >= 0, got {wheel_sigma_rad}")
    known = cov_in is not None or wheel_sigma_rad is not None
    good = np.isfinite(pl) & np.isfinite(pr) & np.all(np.isfinite(vis_raw), axis=1)
    if cov_in is not None:
        good &= np.all(np.isfinite(cov_in.reshape(n, 9)), axis=1)
    messages: list[str] = []
    if not good.any():
        raise InputError(
            f"joint calibration: all {n} intervals hold NaN or infinite values; "
            "expected finite wheel increments and V motions"
        )
    if not good.all():
        bad = np.flatnonzero(~good)
        messages.append(
            f"joint calibration: skipped {len(bad)} of {n} intervals with NaN or infinite "
            f"values (first at index {int(bad[0])})"
        )
    if cov_in is None and known:
        cov_in = np.zeros((n, 3, 3))
    sigma_w = float(wheel_sigma_rad or 0.0)
    if window is None:
        window = auto_window(pl[good], pr[good], sigma_w)
    data = (
        np.where(good, pl, 0.0),
        np.where(good, pr, 0.0),
        np.where(good[:, None], vis_raw, 0.0),
        None if cov_in is None else np.where(good[:, None, None], cov_in, 0.0),
    )
    groups = _group(*data, good, window)
    use = np.ones(len(groups.vis), dtype=bool)
    _excitation(groups, use)
    x0, _ = _closed_form(groups, use)
    _diagnose(data, good, window, groups, x0, nominal_T, nominal.ticks_per_rev if nominal else None)

    def noise(grp: _Groups, x: Array, sel: npt.NDArray[np.bool_]) -> _Noise:
        # propagated, or (unknown noise) a robust diagonal estimate from the residuals
        fallback = None
        if not known:
            r = _residuals(grp, x)[sel]
            fallback = np.diag([max(_robust_sigma(r[:, i]), 1e-12) ** 2 for i in range(3)])
        return _residual_covariance(grp, x, sigma_w, fallback)

    covs = noise(groups, x0, use)
    if robust:
        x, iters = _robust_fit(groups, x0, covs, use)
    else:
        x, _, iters = _optimise(groups, x0, covs, use)
    screened = np.zeros(n, dtype=bool)
    if robust and window > 1 and known:
        # Screen single intervals: a failed exteroceptive motion that hides in the wheel
        # noise of its group still stands out in the interval's own residual (mostly the
        # lateral part, which wheels cannot produce). Screened intervals end groups. This
        # needs the propagated noise model: one diagonal estimate does not fit intervals
        # of spot rotations and straight runs alike.
        singles = _group(*data, good, 1)
        all1 = np.ones(len(singles.vis), dtype=bool)
        k1, s1 = _kinds(singles)
        r1 = _about_kinds(_residuals(singles, x), k1, s1, all1)
        d1 = noise(singles, x, all1).mahalanobis2(r1)
        screened[singles.spans[d1 > SCREEN_CHI2, 0]] = True
        if screened.any():
            groups = _group(*data, good & ~screened, window)
            use = np.ones(len(groups.vis), dtype=bool)
    inlier = use.copy()
    cov6: Array | None = None
    kinds, scale = _kinds(groups)

    for _ in range(6):
        covs = noise(groups, x, inlier)
        d2 = covs.mahalanobis2(_about_kinds(_residuals(groups, x), kinds, scale, inlier))
        new_inlier = d2 <= OUTLIER_CHI2 if robust else use.copy()
        if np.count_nonzero(new_inlier) < 10:
            raise CalibrationError(
                f"joint calibration: only {int(np.count_nonzero(new_inlier))} of {len(d2)} "
                "residuals agree with the model; the wheel and V data disagree throughout "
                "(check the time alignment, the wheel signs and the V-frame convention)"
            )
        changed = not np.array_equal(new_inlier, inlier)
        inlier = new_inlier
        x, cov6, it = _optimise(groups, x, covs, inlier)
        iters += it
        if not changed:
            break
    # Final noise model. Estimated noise: per manoeuvre kind, about the kind's own offset.
    # Both: the model error shared by the residuals of one kind, estimated from how far the
    # kinds disagree beyond their noise (or as given), alternating with the fit.
    model_var = np.zeros(3) if fixed_model_var is None else fixed_model_var
    # the propagated noise hardly moves in the last fit after outlier removal
    propagated = covs if known else None

    def _base_noise(x: Array) -> _Noise:
        if propagated is not None:
            return propagated
        return _Noise(_kind_noise(_residuals(groups, x), kinds, scale, inlier), None)

    for step in range(0 if fixed_model_var is not None else MODEL_ITERATIONS):
        covs = _base_noise(x).with_model(kinds, scale, model_var)
        x, cov_local = _gauss_newton_step(groups, x, covs, inlier)
        new_var, q, dof = _model_variance(
            covs, kinds, scale, _residuals(groups, x), _jacobian(groups, x), inlier, cov_local
        )
        if step == 0 and q <= _chi2_quantile(dof, HETEROGENEITY_Z):
            break  # the kinds agree within their noise: no model error
        settled = np.all(np.abs(new_var - model_var) <= 0.02 * np.maximum(new_var, model_var))
        model_var = new_var
        if settled:
            break
    covs = _base_noise(x).with_model(kinds, scale, model_var)
    x, cov6, it = _optimise(groups, x, covs, inlier)
    iters += it
    n_screened = int(np.count_nonzero(screened))
    if n_screened or np.count_nonzero(~inlier):
        spans = groups.spans[~inlier]
        listed = [f"{a}-{b - 1}" if b - a > 1 else f"{a}" for a, b in spans]
        listed = [str(k) for k in np.flatnonzero(screened)] + listed
        shown = ", ".join(listed[:6]) + ("" if len(listed) <= 6 else f" and {len(listed) - 6} more")
        parts = []
        if n_screened:
            parts.append(f"{n_screened} single intervals")
        if len(spans):
            parts.append(f"{len(spans)} of {len(inlier)} residuals")
        messages.append(
            f"joint calibration: excluded {' and '.join(parts)} as outliers (intervals "
            f"{shown}): wheel slip or failed exteroceptive motion"
        )
    if x[2] < 0:  # never expected from a positive start, but the mirror is exact
        x = mirror_solution(x)
    if cov6 is None:
        raise CalibrationError("joint calibration: no covariance; the problem is singular")
    cov_fit = cov6
    if scale_rel_sigma > 0:
        p = np.array([x[0], x[1], x[2], x[3], x[4], 0.0])
        cov6 = cov6 + scale_rel_sigma**2 * np.outer(p, p)
    weak = _weak_parameters(x, cov6)
    if weak:
        fit_weak = {i for i, _ in _weak_parameters(x, cov_fit)}
        gains = _family_gains(groups, x, covs, inlier)
        content = _content(kinds, scale, inlier)
        messages += _advice(weak, fit_weak, gains, content, kinds, inlier)
    r = _residuals(groups, x)
    d2 = covs.mahalanobis2(r)
    ticks, bits = (nominal.ticks_per_rev, nominal.counter_bits) if nominal else (1, 0)
    wheels = Wheels(
        radius_left_m=float(x[0]),
        radius_right_m=float(x[1]),
        wheelbase_m=float(x[2]),
        ticks_per_rev=ticks,
        counter_bits=bits,
    )
    for m in messages:
        warnings.warn(m, CalibrationWarning, stacklevel=2)
    sig = np.sqrt(np.median(np.diagonal(covs.blocks[inlier], axis1=1, axis2=2), axis=0))
    return JointCalibration(
        wheels=wheels,
        T_robot_vis=np.array([x[3], x[4], se2.wrap_angle(x[5])]),
        covariance=cov6,
        initial=x0,
        groups=groups.spans,
        residuals=r,
        mahalanobis2=d2,
        inlier=inlier,
        screened=np.flatnonzero(screened).astype(np.int64),
        window=window,
        noise_estimated=not known,
        residual_sigma=sig,
        model_sigma=np.sqrt(model_var),
        scale_rel_sigma=float(scale_rel_sigma),
        iterations=iters,
        warnings=tuple(messages),
    )
