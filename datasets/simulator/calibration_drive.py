"""Calibration drives with known truth: the data of the joint calibration and of the
mounting calibration (paper §3.2) without rendering images.

Everything is generated through the rig model (``Camera.shift_for_motion``,
``Wheels.motion``), so the data obey exactly the conventions the solvers assume, with
realistic noise on top: wheel angles from quantised encoder counts (ticks, not angles, are
what a real robot reports), V-frame motions estimated by least squares from the two cameras'
shifts with Gaussian shift noise (the noise and covariance a visiodometry motion solve
produces, to first order), a few intervals with a failed shift (phase-correlation mis-peak)
and a few with wheel slip. The rendered counterpart is the ``calibration`` preset of
:mod:`visiodometry.datasets.simulator.run`.

The true robot is the simulator's (:class:`~visiodometry.datasets.simulator.robot.RigErrors`
applied by :func:`~visiodometry.datasets.simulator.robot.true_rig`), with errors drawn at
random by :func:`perturbed_rig`. The speed profile is not the simulator's per-millisecond
one (:mod:`visiodometry.datasets.simulator.robot`): a drive here is sampled per frame
interval, each increment the exact difference of the trapezoid's positions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from visiodometry.core.errors import InputError
from visiodometry.core.rig import Camera, Rig, Wheels
from visiodometry.datasets.simulator.robot import RigErrors, true_rig

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


# --------------------------------------------------------------------------- truth


def perturbed_rig(
    nominal: Rig,
    rng: np.random.Generator,
    *,
    wheel_pct: float = 2.0,
    offset_m: float = 0.02,
    yaw_deg: float = 3.0,
    camera_scale_pct: float = 1.0,
    camera_yaw_deg: float = 1.0,
    camera_offset_m: float = 0.005,
) -> Rig:
    """A "true" rig near ``nominal``: each value off by a uniform random amount up to the
    given bounds (radii and wheelbase in percent, ``T_robot_vis`` in metres and degrees,
    cameras' scale, yaw and origin). Camera 1 keeps its yaw and origin: it defines V.

    The errors are drawn as :class:`RigErrors` (radii and wheelbase, ``T_robot_vis``, then
    per camera its yaw, origin and scale) and applied by :func:`true_rig`; the rig's other
    fields (its uncertainty, residuals) are those of ``nominal``.
    """
    rel = [rng.uniform(-1.0, 1.0) * wheel_pct / 100.0 for _ in range(3)]
    offset = rng.uniform(-1.0, 1.0, 2) * offset_m
    dyaw = math.radians(rng.uniform(-1.0, 1.0) * yaw_deg)
    yaws, origins, scales = [], [], []
    for i in range(len(nominal.cameras)):
        if i == 0:
            yaws.append(0.0)
            origins.append((0.0, 0.0))
        else:
            yaws.append(math.radians(rng.uniform(-1.0, 1.0) * camera_yaw_deg))
            o = rng.uniform(-1, 1, 2) * camera_offset_m
            origins.append((float(o[0]), float(o[1])))
        scales.append(rng.uniform(-1.0, 1.0) * camera_scale_pct / 100.0)
    errors = RigErrors(
        radius_left_rel=rel[0],
        radius_right_rel=rel[1],
        wheelbase_rel=rel[2],
        scale_rel=tuple(scales),
        yaw_rad=tuple(yaws),
        origin_offset_m=tuple(origins),
        T_robot_vis_offset=(float(offset[0]), float(offset[1]), dyaw),
    )
    truth = true_rig(nominal, errors)
    return nominal.with_values(
        cameras=truth.cameras, T_robot_vis=truth.T_robot_vis, wheels=truth.wheels
    )


# --------------------------------------------------------------------------- drives

#: A calibration drive as a robot operator would run it: full spot rotations both ways,
#: straight runs forward and back, and arcs left and right (paper §3.2 needs the first two;
#: the arcs excite radii and wheelbase together). ``(kind, amount)``: spot in radians,
#: straight in metres, arc as ``(radius_m, angle_rad)``; ``pause`` in seconds.
DEFAULT_PLAN: tuple[tuple[str, float | tuple[float, float]], ...] = (
    ("pause", 0.5),
    ("spot", 2 * math.pi),
    ("pause", 0.5),
    ("straight", 1.0),
    ("pause", 0.5),
    ("spot", -2 * math.pi),
    ("pause", 0.5),
    ("straight", -1.0),
    ("pause", 0.5),
    ("arc", (0.5, math.pi / 2)),
    ("pause", 0.5),
    ("arc", (-0.5, math.pi / 2)),
    ("pause", 0.5),
    ("arc", (0.8, -math.pi / 2)),
    ("pause", 0.5),
    ("arc", (-0.8, -math.pi / 2)),
    ("pause", 0.5),
)


@dataclass(frozen=True, eq=False)
class SyntheticDrive:
    """A calibration drive with its truth.

    Per interval ``k`` (between frames ``k`` and ``k + 1``): the measured wheel angle
    increments ``dphi_left_rad``/``dphi_right_rad`` (from quantised encoder counts), the
    measured V-frame motion ``vis_motion`` (pose of V at k+1 in V at k) with its
    ``vis_covariance``, and the true robot motion ``robot_motion``. ``wheel_sigma_rad`` is
    the 1-sigma quantisation error of one wheel angle reading (``tick / sqrt(12)``);
    ``outliers`` are the intervals with a failed shift or wheel slip; ``segments`` the
    manoeuvres as ``(kind, start, stop)`` interval ranges.
    """

    truth: Rig
    dphi_left_rad: Array
    dphi_right_rad: Array
    vis_motion: Array
    vis_covariance: Array
    robot_motion: Array
    stamp_ns: npt.NDArray[np.int64]
    wheel_sigma_rad: float
    outliers: IntArray
    segments: tuple[tuple[str, int, int], ...] = field(default=())


def _profile(total: float, v_max: float, accel: float, dt: float) -> Array:
    """Per-interval increments of a trapezoidal (or triangular) motion profile."""
    s = abs(total)
    if s == 0.0:
        return np.zeros(0)
    t_acc = v_max / accel
    if accel * t_acc**2 >= s:  # triangular
        t_acc = math.sqrt(s / accel)
        v_peak = accel * t_acc
        t_total = 2 * t_acc
    else:
        v_peak = v_max
        t_total = 2 * t_acc + (s - accel * t_acc**2) / v_max
    n = max(1, math.ceil(t_total / dt))
    t = np.linspace(0.0, t_total, n + 1)

    def pos(tt: Array) -> Array:
        up = 0.5 * accel * np.minimum(tt, t_acc) ** 2
        cruise = v_peak * np.clip(tt - t_acc, 0.0, t_total - 2 * t_acc)
        down_t = np.clip(tt - (t_total - t_acc), 0.0, t_acc)
        down = v_peak * down_t - 0.5 * accel * down_t**2
        return np.asarray(up + cruise + down, dtype=float)

    p = pos(t)
    p *= s / p[-1]
    return np.asarray(np.sign(total) * np.diff(p), dtype=float)


def _command(
    kind: str,
    amount: float | tuple[float, float],
    nominal: Wheels,
    dt: float,
    speed_mps: float,
    turn_rad_s: float,
) -> tuple[Array, Array]:
    """Wheel angle increments the robot's controller commands (with nominal geometry)."""
    r, b = 0.5 * (nominal.radius_left_m + nominal.radius_right_m), nominal.wheelbase_m
    if kind == "pause":
        n = max(1, round(float(amount) / dt))  # type: ignore[arg-type]
        return np.zeros(n), np.zeros(n)
    if kind == "spot":
        ang = float(amount)  # type: ignore[arg-type]
        d = _profile(ang, turn_rad_s, 2.0 * turn_rad_s, dt) * (b / 2.0) / r
        return -d, d
    if kind == "straight":
        dist = float(amount)  # type: ignore[arg-type]
        d = _profile(dist, speed_mps, 2.0 * speed_mps, dt) / r
        return d, d
    if kind == "arc":
        radius, ang = amount  # type: ignore[misc]
        length = abs(radius * ang) * (1.0 if ang * radius >= 0 else -1.0)
        s = _profile(length, speed_mps, 2.0 * speed_mps, dt)
        curvature = 1.0 / radius
        # ds_l = ds (1 - k b / 2), ds_r = ds (1 + k b / 2)
        return s * (1 - curvature * b / 2) / r, s * (1 + curvature * b / 2) / r
    raise InputError(f"calibration drive plan: unknown manoeuvre {kind!r}")


def _shift_jacobian(cameras: Sequence[Camera], motion: Array) -> tuple[Array, Array]:
    """Stacked shifts of all cameras for ``motion`` ``(n, 3)`` and their ``(n, 2c, 3)``
    Jacobian (central differences of ``Camera.shift_for_motion``)."""
    eps = 1e-7
    J = np.zeros((len(motion), 2 * len(cameras), 3))
    shifts = np.concatenate([c.shift_for_motion(motion) for c in cameras], axis=-1)
    for a in range(3):
        dm = np.zeros(3)
        dm[a] = eps
        plus = np.concatenate([c.shift_for_motion(motion + dm) for c in cameras], axis=-1)
        minus = np.concatenate([c.shift_for_motion(motion - dm) for c in cameras], axis=-1)
        J[:, :, a] = (plus - minus) / (2 * eps)
    return shifts, J


def _vis_estimate(
    cameras: Sequence[Camera],
    motion: Array,
    noise_px: Array,
    solve_cameras: Sequence[Camera] | None = None,
) -> tuple[Array, Array]:
    """Least-squares V motion from noisy shifts, and its covariance (per unit shift variance).

    The shifts the true ``cameras`` see under ``motion`` (``Camera.shift_for_motion``, the
    model the motion solve inverts) get ``noise_px`` added. With the same cameras one
    Gauss-Newton step from the truth gives the estimate (exact to first order in the noise);
    with other ``solve_cameras`` (a calibration's) Gauss-Newton runs to convergence.
    """
    n = len(motion)
    shifts, J = _shift_jacobian(cameras, motion)
    observed = shifts + noise_px
    if solve_cameras is None:
        JtJinv = np.linalg.inv(np.einsum("nki,nkj->nij", J, J))
        est = motion + np.einsum("nij,nkj,nk->ni", JtJinv, J, noise_px)
    else:
        est = motion.copy()
        for _ in range(6):
            pred, J = _shift_jacobian(solve_cameras, est)
            JtJinv = np.linalg.inv(np.einsum("nki,nkj->nij", J, J))
            est = est + np.einsum("nij,nkj,nk->ni", JtJinv, J, observed - pred)
    # covariance in the estimate's own tangent space (GTSAM's V * Exp(d)): the additive
    # translation error seen from the rotated frame, d_xy = R(theta)^T dt
    B = np.zeros((n, 3, 3))
    c, s = np.cos(est[:, 2]), np.sin(est[:, 2])
    B[:, 0, 0], B[:, 0, 1], B[:, 1, 0], B[:, 1, 1], B[:, 2, 2] = c, s, -s, c, 1.0
    return est, B @ JtJinv @ np.swapaxes(B, -1, -2)


def calibration_drive(
    truth: Rig,
    *,
    nominal: Rig | None = None,
    seed: int = 0,
    fps: float = 25.0,
    plan: Sequence[tuple[str, float | tuple[float, float]]] = DEFAULT_PLAN,
    speed_mps: float = 0.15,
    turn_rad_s: float = 0.4,
    shift_noise_px: float = 0.03,
    n_shift_failures: int = 4,
    n_slips: int = 2,
    speed_ripple: float = 0.02,
    solve_cameras: Sequence[Camera] | None = None,
) -> SyntheticDrive:
    """Simulate a calibration drive of the robot ``truth``.

    The controller commands wheel speeds from ``nominal`` geometry (default: ``truth``),
    following ``plan`` with trapezoidal speed profiles; the robot moves by the true wheels'
    exact arcs (each wheel's speed with a smooth random ripple of ``speed_ripple``, as a
    real speed controller leaves it); encoders report whole ticks
    (``truth.wheels.ticks_per_rev``, random initial phase); the cameras' shifts
    (``truth.cameras``) carry isotropic Gaussian noise of ``shift_noise_px`` and the V
    motion is their least-squares solution. ``n_shift_failures`` intervals get a 3-15 px
    error on one camera's shift, ``n_slips`` intervals a wheel that rolls 5-10 mm further
    than the ground moved (both are the ``outliers``). ``solve_cameras`` (for instance a tape
    calibration's) are the cameras the V motion is solved with; by default the true ones.
    """
    rng = np.random.default_rng(seed)
    dt = 1.0 / fps
    base = (nominal or truth).wheels
    parts_l, parts_r, segments = [], [], []
    start = 0
    for kind, amount in plan:
        dl, dr = _command(kind, amount, base, dt, speed_mps, turn_rad_s)
        parts_l.append(dl)
        parts_r.append(dr)
        segments.append((kind, start, start + len(dl)))
        start += len(dl)
    phi_l = np.concatenate(parts_l)  # true wheel angle increments
    phi_r = np.concatenate(parts_r)
    n = len(phi_l)
    if speed_ripple > 0:
        # AR(1) ripple, correlation time about 0.2 s, independent per wheel
        a = math.exp(-dt / 0.2)
        for phi in (phi_l, phi_r):
            e = rng.normal(0.0, speed_ripple * math.sqrt(1 - a * a), n)
            ripple = np.zeros(n)
            for k in range(n):
                ripple[k] = (a * ripple[k - 1] if k else 0.0) + e[k]
            phi *= 1.0 + ripple
    wheels = truth.wheels
    ds_l, ds_r = phi_l * wheels.radius_left_m, phi_r * wheels.radius_right_m
    # wheel slip: the wheel turns further than its contact point moves on the ground
    moving = np.flatnonzero(np.abs(phi_l) + np.abs(phi_r) > 0)
    chosen = rng.choice(moving, size=n_shift_failures + n_slips, replace=False)
    slips, failures = chosen[:n_slips], chosen[n_slips:]
    extra = rng.uniform(0.005, 0.010, n_slips) * rng.choice([-1.0, 1.0], n_slips)
    left = rng.uniform(size=n_slips) < 0.5
    true_phi_l, true_phi_r = phi_l.copy(), phi_r.copy()
    true_phi_l[slips[left]] += extra[left] / wheels.radius_left_m
    true_phi_r[slips[~left]] += extra[~left] / wheels.radius_right_m
    robot = wheels.motion(phi_l, phi_r)  # ground truth: the slip is not on the ground
    # encoders: whole ticks of the (slipping) wheels' angles
    tick = 2.0 * math.pi / wheels.ticks_per_rev
    cum_l = np.concatenate([[0.0], np.cumsum(true_phi_l)]) / tick + rng.uniform()
    cum_r = np.concatenate([[0.0], np.cumsum(true_phi_r)]) / tick + rng.uniform()
    dphi_l = np.diff(np.floor(cum_l)) * tick
    dphi_r = np.diff(np.floor(cum_r)) * tick
    del ds_l, ds_r
    # visiodometry: V-frame motion from noisy shifts
    vis_true = truth.robot_to_vis_motion(robot)
    noise = rng.normal(0.0, shift_noise_px, (n, 2 * len(truth.cameras)))
    for k in failures:
        cam = int(rng.integers(len(truth.cameras)))
        ang = rng.uniform(0, 2 * math.pi)
        noise[k, 2 * cam : 2 * cam + 2] += rng.uniform(3.0, 15.0) * np.array(
            [math.cos(ang), math.sin(ang)]
        )
    vis, cov_unit = _vis_estimate(truth.cameras, vis_true, noise, solve_cameras)
    stamps = (np.arange(n + 1) * (1e9 * dt)).astype(np.int64)
    return SyntheticDrive(
        truth=truth,
        dphi_left_rad=dphi_l,
        dphi_right_rad=dphi_r,
        vis_motion=vis,
        vis_covariance=cov_unit * shift_noise_px**2,
        robot_motion=robot,
        stamp_ns=stamps,
        wheel_sigma_rad=tick / math.sqrt(12.0),
        outliers=np.sort(chosen).astype(np.int64),
        segments=tuple(segments),
    )
