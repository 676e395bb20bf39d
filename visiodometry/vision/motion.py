"""The dual-camera motion solve: image shifts of two or more cameras to the rig's motion.

Paper §2.2 (eq. 7-9) solves a 4x4 linear system for ``(cos tau, sin tau, tx, ty)`` from
the two cameras' shift vectors. Here the same geometry is solved as a weighted rigid fit,
with the rotation kept orthonormal, the shift covariances as weights, a covariance for the
result, and a rigidity check; the paper's system is kept as :func:`paper_linear_solve`.

Model (the midpoint model of ``visiodometry.core.rig.Camera.shift_for_motion``): camera ``i``
measures the image shift ``s_i`` of the ground point at image offset ``p_i`` (pixels,
``ShiftEstimate.point_px``; the image centre by default) midway between the frames. With
``A_i`` its pixel-to-ground matrix and ``O_i`` its scene origin in V, that point is at
``c_i - m_i / 2`` in V at frame k and at ``c_i + m_i / 2`` in V at frame k+1, where
``c_i = O_i + A_i p_i`` and ``m_i = A_i s_i``; the V-frame motion ``(R, t)`` (the pose of
V at k+1 in V at k) satisfies ``c_i - m_i / 2 = R (c_i + m_i / 2) + t`` for every camera.
The first-order "centre" model of DESIGN.md and the paper, ``O_i = R (O_i + m_i) + t``,
is available as ``model="centre"``.

Covariances are in GTSAM's convention: the tangent space of ``Pose2`` at the estimate,
ordered ``(x, y, theta)``, with the perturbation on the right (``T * Exp(xi)``), so they can
be handed to ``gtsam.noiseModel.Gaussian.Covariance`` for a ``BetweenFactorPose2``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from visiodometry.core import se2
from visiodometry.core.errors import InputError
from visiodometry.core.rig import Rig
from visiodometry.vision._rigid_fit import (
    _gauss_newton,
    _ground_points,
    _procrustes,
    _rigidity,
    _rot,
    _tangent_covariance,
)

Array = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

MODELS = ("midpoint", "centre")

#: Smallest separation (m) of two cameras' points for the rotation to be observable.
_MIN_BASELINE_M = 1e-6


@dataclass(frozen=True)
class VisMotion:
    """One step of the V frame.

    Attributes
    ----------
    motion : ndarray (3,)
        ``(x, y, theta)``: pose of V at frame k+1 in V at frame k (metres, radians). NaN
        when not valid.
    cov : ndarray (3, 3)
        Its covariance in the right-perturbation tangent space, ordered ``(x, y, theta)``.
    rigidity_residual_m : float
        Change of the distance between the cameras' points from frame k to k+1, which a
        rigid motion keeps: zero up to noise (for more than two cameras, the pair that
        is most inconsistent relative to its standard deviation). NaN when not observable.
    rigidity_std_m : float
        Standard deviation of ``rigidity_residual_m`` predicted from the shift covariances.
    valid : bool
        Whether the step could be solved.
    reason : str
        ``""`` when valid, else why not.
    """

    motion: Array
    cov: Array
    rigidity_residual_m: float
    rigidity_std_m: float
    valid: bool
    reason: str = ""


@dataclass(frozen=True)
class VisMotionBatch:
    """Many steps at once: the fields of :class:`VisMotion` with a leading step axis."""

    motion: Array  # (n, 3)
    cov: Array  # (n, 3, 3)
    rigidity_residual_m: Array  # (n,)
    rigidity_std_m: Array  # (n,)
    valid: BoolArray  # (n,)
    reason: list[str]

    def __len__(self) -> int:
        return len(self.motion)

    def __getitem__(self, k: int) -> VisMotion:
        return VisMotion(
            motion=self.motion[k],
            cov=self.cov[k],
            rigidity_residual_m=float(self.rigidity_residual_m[k]),
            rigidity_std_m=float(self.rigidity_std_m[k]),
            valid=bool(self.valid[k]),
            reason=self.reason[k],
        )


def _as_array(name: str, values: npt.ArrayLike, shape: tuple[int, ...]) -> Array:
    try:
        a = np.asarray(values, dtype=float)
    except (TypeError, ValueError) as err:
        raise InputError(f"{name}: expected numbers, got {type(values).__name__}") from err
    if a.shape != shape:
        raise InputError(f"{name}: expected shape {shape}, got {a.shape}")
    return a


def solve_vis_motion_batch(
    rig: Rig,
    shifts_px: npt.ArrayLike,
    covs_px2: npt.ArrayLike | None = None,
    *,
    valid: npt.ArrayLike | None = None,
    points_px: npt.ArrayLike | None = None,
    model: str = "midpoint",
    iterations: int = 2,
) -> VisMotionBatch:
    """V-frame motions of ``n`` steps from the cameras' shifts (vectorised).

    Parameters
    ----------
    rig : Rig
        Cameras (pixel-to-ground matrices, scene origins) in the order of the shifts.
    shifts_px : array (n, n_cameras, 2)
        Shifts ``[du, dv]`` per step and camera (content displacement from frame k to k+1).
    covs_px2 : array (n, n_cameras, 2, 2), optional
        Their covariances; without them every camera is weighted alike (isotropic, 1 px^2).
    valid : array (n, n_cameras) of bool, optional
        Cameras to use per step. A camera with a non-finite shift or covariance is never
        used. A step with fewer than two usable cameras is invalid (rotation not
        observable).
    points_px : array (n, n_cameras, 2), optional
        Image offsets from the centre of the points the shifts refer to
        (``ShiftEstimate.point_px``); default the image centres.
    model : {'midpoint', 'centre'}
        The shift model (see the module docstring).
    iterations : int
        Gauss-Newton refinements with the full 2x2 weights after the closed-form start.

    Returns
    -------
    VisMotionBatch

    Notes
    -----
    The start is the closed-form weighted Procrustes fit (Umeyama's method in 2-D, scalar
    weights from the mean variance of each camera's metric shift), exact on noise-free data;
    Gauss-Newton then weights each camera by the inverse covariance of its residual
    ``c - m/2 - R (c + m/2) - t``, which is ``B A Sigma_s A^T B^T`` with ``B = (I + R) / 2``
    (``R`` for the centre model). The covariance of the motion is the inverse of the
    Gauss-Newton information matrix, mapped to the tangent space of the estimate.
    """
    if model not in MODELS:
        raise InputError(f"model: expected one of {list(MODELS)}, got {model!r}")
    cams = rig.cameras
    s, S, use, pts = _checked_inputs(rig, shifts_px, covs_px2, valid, points_px)
    n = s.shape[0]
    P, Qp, Sm, w = _ground_points(rig, s, S, pts, use, model)
    n_used = use.sum(axis=1)
    t, theta, spread = _procrustes(P, Qp, w)
    t, theta, H = _gauss_newton(P, Qp, Sm, use, t, theta, model, iterations)
    ok = (n_used >= 2) & (spread > _MIN_BASELINE_M)
    cov = _tangent_covariance(H, theta, ok)
    motion = np.stack([t[:, 0], t[:, 1], se2.wrap_angle(theta)], axis=1)
    motion[~ok] = np.nan
    cov[~ok] = np.nan

    rig_res, rig_std = _rigidity(P, Qp, Sm, use, model)
    reasons = []
    for k in range(n):
        if ok[k]:
            reasons.append("")
        elif n_used[k] < 2:
            bad = [cams[i].name for i in range(len(cams)) if not use[k, i]]
            reasons.append(
                f"only {int(n_used[k])} usable camera(s) (no valid shift from {bad}): "
                "the rotation is not observable"
            )
        else:
            reasons.append("the cameras' points coincide: the rotation is not observable")
    return VisMotionBatch(motion, cov, rig_res, rig_std, ok, reasons)


def _checked_inputs(
    rig: Rig,
    shifts_px: npt.ArrayLike,
    covs_px2: npt.ArrayLike | None,
    valid: npt.ArrayLike | None,
    points_px: npt.ArrayLike | None,
) -> tuple[Array, Array, BoolArray, Array]:
    """The inputs of :func:`solve_vis_motion_batch` checked, as float arrays.

    Returns the shifts (n, c, 2) px and covariances (n, c, 2, 2) px^2, zero and the
    identity where not used; which cameras are used (n, c); the points (n, c, 2) px.
    """
    nc = len(rig.cameras)
    try:
        s = np.asarray(shifts_px, dtype=float)
    except (TypeError, ValueError) as err:
        raise InputError(f"shifts_px: expected numbers, got {type(shifts_px).__name__}") from err
    if s.ndim != 3 or s.shape[1:] != (nc, 2):
        raise InputError(
            f"shifts_px: expected shape (n_steps, {nc}, 2) for the rig's {nc} cameras, "
            f"got {s.shape}"
        )
    n = s.shape[0]
    if covs_px2 is None:
        S = np.broadcast_to(np.eye(2), (n, nc, 2, 2)).copy()
    else:
        S = _as_array("covs_px2", covs_px2, (n, nc, 2, 2))
    use = np.ones((n, nc), dtype=bool)
    if valid is not None:
        v = np.asarray(valid)
        if v.shape != (n, nc):
            raise InputError(f"valid: expected shape {(n, nc)}, got {v.shape}")
        use &= v.astype(bool)
    if points_px is None:
        pts = np.zeros((n, nc, 2))
    else:
        pts = _as_array("points_px", points_px, (n, nc, 2))
        if not np.all(np.isfinite(pts)):
            raise InputError("points_px: NaN or infinite value; expected finite offsets")
    finite = np.all(np.isfinite(s), axis=2) & np.all(np.isfinite(S), axis=(2, 3))
    use &= finite
    # Covariances must be symmetric positive definite where used.
    det_s = S[..., 0, 0] * S[..., 1, 1] - S[..., 0, 1] * S[..., 1, 0]
    bad_cov = use & ~((S[..., 0, 0] > 0) & (det_s > 0))
    if bad_cov.any():
        k, i = (int(x) for x in np.argwhere(bad_cov)[0])
        raise InputError(
            f"covs_px2[{k}, {i}]: expected a positive definite 2x2 covariance, "
            f"got {S[k, i].tolist()}"
        )
    s = np.where(use[..., None], s, 0.0)
    S = np.where(use[..., None, None], S, np.eye(2))
    return s, S, use, pts


#: Standard deviation of the rotation of a one-camera step (:func:`solve_one_camera_batch`):
#: its information on the rotation, 100 rad^-2, is 3e-4 of a wheel step's (about 3e5 rad^-2:
#: a rotation of 1.8 mrad, the default rig's quantisation at 25 fps), while its covariance
#: stays well conditioned (condition number about 1e10 for shifts of 0.02 px).
ONE_CAMERA_ROTATION_STD_RAD = 0.1


def solve_one_camera_batch(
    rig: Rig,
    camera: npt.ArrayLike,
    shifts_px: npt.ArrayLike,
    covs_px2: npt.ArrayLike,
    rotation_rad: npt.ArrayLike,
    *,
    points_px: npt.ArrayLike | None = None,
    model: str = "midpoint",
    rotation_std_rad: float = ONE_CAMERA_ROTATION_STD_RAD,
) -> VisMotionBatch:
    """V-frame motions of ``n`` steps that only one camera measured, at a given rotation.

    One camera's shift fixes the motion of its ground point: with the model of
    :func:`solve_vis_motion_batch`, ``c - m/2 = R(tau) (c + m/2) + t``, so for every
    rotation ``tau`` there is exactly one translation ``t(tau) = c - m/2 - R(tau)(c + m/2)``:
    two of the three degrees of freedom, a one-parameter family of motions. This returns
    the member at ``rotation_rad`` (another source's rotation for the step, the wheels'
    in the pipeline) with a covariance that holds the camera's information and none about
    the rotation, so that a ``BetweenFactorPose2`` with it adds only what the camera
    measured and does not count the other source's rotation twice.

    In the tangent space at the returned motion (right perturbation ``V Exp(xi)``), the
    camera measures ``xi_xy + J q xi_theta = w`` (``q = c + m/2``, ``J`` the quarter turn),
    with ``Cov(w) = R^T B Sigma_m B^T R``, ``B = (I + R)/2`` (``R`` for the centre model),
    ``Sigma_m`` the metric shift covariance. Moving along the family by ``delta`` is
    ``xi = (-J q delta, delta)``: the covariance is that of ``(w - J q delta, delta)`` with
    ``delta ~ N(0, rotation_std_rad^2)``,
    ``[[Cov(w) + s^2 u u^T, -s^2 u], [-s^2 u^T, s^2]]``, ``u = J q``. Its information
    is the camera's on the two constrained directions plus ``1 / s^2`` on the rotation.
    Why this and not a custom two-dimensional factor: the fusion layer takes any source's
    steps as Pose2 motions with covariances, and in those coordinates the family is exactly
    a straight line: ``V(tau)^-1 V(tau + delta)`` is a rotation by ``delta`` about the
    camera's point, whose logarithm is ``(-J q delta, delta)`` for any ``delta``. So the
    factor is exact whatever the error of the rotation it was linearised at.

    Parameters
    ----------
    rig : Rig
        The cameras (pixel-to-ground matrices, scene origins).
    camera : array (n,) of int
        The camera (index in ``rig.cameras``) that measured each step.
    shifts_px, covs_px2 : arrays (n, 2) and (n, 2, 2)
        Its shifts and their covariances (finite, positive definite).
    rotation_rad : array (n,)
        The rotation of each step to linearise at (robot and V frame turn alike).
    points_px : array (n, 2), optional
        Image offsets of the points the shifts refer to (``ShiftEstimate.point_px``).
    model : {'midpoint', 'centre'}
        The shift model (module docstring).
    rotation_std_rad : float
        ``s``: how little the step says about the rotation.

    Returns
    -------
    VisMotionBatch
        Rigidity residuals are NaN (one camera cannot be checked); steps whose inputs
        are not finite are invalid.
    """
    if model not in MODELS:
        raise InputError(f"model: expected one of {list(MODELS)}, got {model!r}")
    idx = np.asarray(camera, dtype=np.int64).reshape(-1)
    n = idx.shape[0]
    if n and not (idx.min() >= 0 and idx.max() < len(rig.cameras)):
        raise InputError(f"camera: expected indices of the rig's {len(rig.cameras)} cameras")
    s = _as_array("shifts_px", shifts_px, (n, 2))
    S = _as_array("covs_px2", covs_px2, (n, 2, 2))
    tau = _as_array("rotation_rad", rotation_rad, (n,))
    pts = np.zeros((n, 2)) if points_px is None else _as_array("points_px", points_px, (n, 2))
    if not (math.isfinite(rotation_std_rad) and rotation_std_rad > 0):
        raise InputError(f"rotation_std_rad: expected a positive angle, got {rotation_std_rad!r}")
    A = np.stack([c.pixel_to_ground for c in rig.cameras])[idx]  # (n, 2, 2)
    origins = np.stack([c.origin_m for c in rig.cameras])[idx]
    ok = (
        np.all(np.isfinite(s), axis=1)
        & np.all(np.isfinite(S), axis=(1, 2))
        & np.isfinite(tau)
        & np.all(np.isfinite(pts), axis=1)
    )
    s, S, tau, pts = (np.where(_bc(ok, x), x, 0.0) for x in (s, S, tau, pts))
    S = np.where(ok[:, None, None], S, np.eye(2))
    At = np.swapaxes(A, 1, 2)
    c_pt = origins + (A @ pts[..., None])[..., 0]
    m = (A @ s[..., None])[..., 0]
    Sm = A @ S @ At
    P, Qp = (c_pt - 0.5 * m, c_pt + 0.5 * m) if model == "midpoint" else (c_pt, c_pt + m)
    R = _rot(tau)
    t = P - (R @ Qp[..., None])[..., 0]
    B = 0.5 * (np.eye(2) + R) if model == "midpoint" else R
    Rt = np.swapaxes(R, 1, 2)
    Cw = Rt @ B @ Sm @ np.swapaxes(B, 1, 2) @ R
    u = np.stack([-Qp[:, 1], Qp[:, 0]], axis=1)  # J q
    var = rotation_std_rad**2
    cov = np.zeros((n, 3, 3))
    cov[:, :2, :2] = Cw + var * u[:, :, None] * u[:, None, :]
    cov[:, :2, 2] = cov[:, 2, :2] = -var * u
    cov[:, 2, 2] = var
    motion = np.stack([t[:, 0], t[:, 1], se2.wrap_angle(tau)], axis=1)
    motion[~ok] = np.nan
    cov[~ok] = np.nan
    reasons = ["" if k else "shift, covariance or rotation not finite" for k in ok]
    nan = np.full(n, np.nan)
    return VisMotionBatch(
        motion, 0.5 * (cov + np.swapaxes(cov, 1, 2)), nan, nan.copy(), ok, reasons
    )


def _bc(ok: BoolArray, x: Array) -> BoolArray:
    """``ok`` broadcast over the trailing axes of ``x``."""
    return ok.reshape(ok.shape + (1,) * (x.ndim - 1))


def solve_vis_motion(
    rig: Rig,
    shifts_px: npt.ArrayLike,
    covs_px2: npt.ArrayLike | None = None,
    *,
    valid: npt.ArrayLike | None = None,
    points_px: npt.ArrayLike | None = None,
    model: str = "midpoint",
) -> VisMotion:
    """The V-frame motion of one step from the cameras' shifts ``(n_cameras, 2)``.

    See :func:`solve_vis_motion_batch` for the parameters (without the step axis). An
    invalid step (fewer than two usable cameras) has NaN motion and a reason.
    """
    nc = len(rig.cameras)

    def one(name: str, x: npt.ArrayLike | None, shape: tuple[int, ...]) -> Array | None:
        if x is None:
            return None
        return _as_array(name, x, shape)[None]

    s = one("shifts_px", shifts_px, (nc, 2))
    return solve_vis_motion_batch(
        rig,
        s if s is not None else np.zeros((1, nc, 2)),
        one("covs_px2", covs_px2, (nc, 2, 2)),
        valid=None if valid is None else np.asarray(valid, dtype=bool).reshape(1, -1),
        points_px=one("points_px", points_px, (nc, 2)),
        model=model,
    )[0]


def solve_from_estimates(rig: Rig, estimates: list[object], **options: object) -> VisMotion:
    """:func:`solve_vis_motion` from ``ShiftEstimate`` objects, one per camera (or ``None``).

    Uses each estimate's ``shift_px``, ``cov_px2``, ``valid`` and ``point_px``.
    """
    from visiodometry.vision.shifts import ShiftEstimate

    nc = len(rig.cameras)
    if len(estimates) != nc:
        raise InputError(f"estimates: expected {nc} (one per camera), got {len(estimates)}")
    s = np.full((nc, 2), np.nan)
    c = np.broadcast_to(np.eye(2), (nc, 2, 2)).copy()
    v = np.zeros(nc, dtype=bool)
    p = np.zeros((nc, 2))
    for i, est in enumerate(estimates):
        if est is None:
            continue
        if not isinstance(est, ShiftEstimate):
            raise InputError(f"estimates[{i}]: expected a ShiftEstimate or None")
        if est.valid:
            s[i], c[i], v[i], p[i] = est.shift_px, est.cov_px2, True, est.point_px
    model = str(options.pop("model", "midpoint"))
    if options:
        raise InputError(f"unknown options {sorted(options)}")
    return solve_vis_motion(rig, s, c, valid=v, points_px=p, model=model)


def robot_motion(rig: Rig, vis_motion: VisMotion) -> tuple[Array, Array]:
    """The robot's motion ``T_robot_vis * V * T_robot_vis^-1`` (paper eq. 5) and its
    covariance ``Ad(T_robot_vis) cov Ad(T_robot_vis)^T`` (right-perturbation tangent,
    ``(x, y, theta)``, as ``gtsam.Pose2.AdjointMap``)."""
    motion = rig.vis_to_robot_motion(vis_motion.motion)
    Ad = se2.adjoint(rig.T_robot_vis)
    return np.asarray(motion), np.asarray(Ad @ vis_motion.cov @ Ad.T)


def robot_motion_batch(rig: Rig, batch: VisMotionBatch) -> tuple[Array, Array]:
    """:func:`robot_motion` for every step of a batch: ``(n, 3)`` and ``(n, 3, 3)``."""
    motion = rig.vis_to_robot_motion(batch.motion)
    Ad = se2.adjoint(rig.T_robot_vis)
    return np.asarray(motion), np.asarray(np.einsum("ij,njk,lk->nil", Ad, batch.cov, Ad))


def integrate(start: npt.ArrayLike, motions: npt.ArrayLike) -> Array:
    """Poses from relative motions, ``p_{k+1} = p_k * M_k`` (paper eq. 5): ``(n + 1, 3)``.

    NaN (invalid) motions must be replaced (e.g. by wheel odometry) before integrating.
    """
    m = np.asarray(motions, dtype=float).reshape(-1, 3)
    if not np.all(np.isfinite(m)):
        k = int(np.argwhere(~np.all(np.isfinite(m), axis=1))[0, 0])
        raise InputError(f"motions[{k}]: NaN or infinite; fill invalid steps before integrating")
    return se2.accumulate(start, m)


def paper_linear_solve(rig: Rig, shifts_px: npt.ArrayLike) -> Array:
    """The paper's linear system (§2.2, eq. 7-9), as a reference: motion ``(x, y, theta)``.

    Centre model ``O_i = R (O_i + m_i) + t`` with ``R = [[a, -b], [b, a]]`` and the four
    unknowns ``(a, b, tx, ty)`` left unconstrained (``a^2 + b^2`` is not forced to 1); each
    camera gives two rows::

        [Ox + mx, -(Oy + my), 1, 0] x = Ox
        [Oy + my,   Ox + mx,  0, 1] x = Oy

    (the printed A matrix lost its minus sign; this is the system eq. 7-9 describe). Two
    cameras give the paper's 4x4 system; more are solved by least squares. ``tau =
    atan2(b, a)``.
    """
    cams = rig.cameras
    s = _as_array("shifts_px", shifts_px, (len(cams), 2))
    if not np.all(np.isfinite(s)):
        raise InputError("shifts_px: NaN or infinite value; expected finite shifts")
    rows, rhs = [], []
    for cam, si in zip(cams, s):
        o = cam.origin_m
        q = o + cam.pixel_to_ground @ si
        rows += [[q[0], -q[1], 1.0, 0.0], [q[1], q[0], 0.0, 1.0]]
        rhs += [o[0], o[1]]
    M, b = np.array(rows), np.array(rhs)
    x, *_ = np.linalg.lstsq(M, b, rcond=None)
    return np.array([x[2], x[3], math.atan2(x[1], x[0])])
