"""Where V sits on the robot, from spot rotations and straight drives (paper §3.2).

The paper adjusts ``T_robot_vis`` by hand until spot rotations show no translation and
straight drives run along x. Here both become least squares, with the manoeuvres found in
the wheel increments (``visiodometry.calibration.manoeuvres``):

- During a spot rotation the robot's kinematic origin stays put. Its position ``c`` in V is
  the fixed point of every V-frame step ``(R_k, t_k)`` of the rotation:
  ``(I - R_k) c = t_k``, linear least squares over all spot-rotation steps.
- During a straight drive the robot moves along its x axis. A V-frame step's translation
  with the rotation about ``c`` taken out, ``u_k = t_k - (I - R_k) c``, is the robot's
  displacement seen in V, ``R(yaw)^T`` times the robot's (along ``theta_k / 2`` for the
  slight arc), so the heading of V is the weighted mean angle between them.

Then ``T_robot_vis = (-R(yaw) c, yaw)``. Only V motions and the wheels' *signs* enter: no
radii, no wheelbase. The centre of a commanded spot rotation is the kinematic origin only
if both wheels roll equal distances; with radii differing by ``d`` (relative) it lies about
``b d / 4`` off to the side. The joint calibration (``visiodometry.calibration.joint``) has no such
bias.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from visiodometry.calibration.manoeuvres import SPOT, STRAIGHT, Manoeuvre, find_manoeuvres
from visiodometry.core import se2
from visiodometry.core.checks import finite_array
from visiodometry.core.errors import CalibrationError, CalibrationWarning, InputError

Array = npt.NDArray[np.float64]

#: Spot rotations that turn less than this in total cannot place the origin.
MIN_SPOT_ROTATION_RAD = math.radians(20.0)

#: Residuals beyond this many robust sigma are dropped (and refit).
TRIM_SIGMA = 4.0


@dataclass(frozen=True, eq=False)
class MountingCalibration:
    """The result of :func:`calibrate_mounting`.

    ``T_robot_vis`` ``(x_m, y_m, yaw_rad)`` with its 3x3 ``covariance``; ``origin_in_vis``
    (``c``, the robot's kinematic origin in V) with ``origin_covariance``; the counts of
    steps used and dropped, the RMS residuals and the manoeuvres found.
    """

    T_robot_vis: Array
    covariance: Array
    origin_in_vis: Array
    origin_covariance: Array
    spot_steps: int
    straight_steps: int
    dropped_steps: int
    spot_rms_m: float
    straight_rms_rad: float
    manoeuvres: tuple[Manoeuvre, ...]
    warnings: tuple[str, ...] = field(default=())

    @property
    def uncertainty(self) -> dict[str, float]:
        """1-sigma of ``T_robot_vis``, keyed by its dotted rig names."""
        sd = np.sqrt(np.maximum(np.diag(self.covariance), 0.0))
        return {
            "T_robot_vis.x_m": float(sd[0]),
            "T_robot_vis.y_m": float(sd[1]),
            "T_robot_vis.yaw_rad": float(sd[2]),
        }


def _robust_sigma(values: Array) -> float:
    return float(1.4826 * np.median(np.abs(values - np.median(values))))


def _select(
    manoeuvres: Sequence[Manoeuvre], kind: str, good: npt.NDArray[np.bool_]
) -> npt.NDArray[np.int64]:
    idx = [np.arange(m.start, m.stop) for m in manoeuvres if m.kind == kind]
    rows = np.concatenate(idx) if idx else np.zeros(0, dtype=np.int64)
    return rows[good[rows]].astype(np.int64)


def calibrate_mounting(
    dphi_left_rad: npt.ArrayLike,
    dphi_right_rad: npt.ArrayLike,
    vis_motion: npt.ArrayLike,
    *,
    manoeuvres: Sequence[Manoeuvre] | None = None,
    window: int = 5,
    tolerance: float = 0.1,
) -> MountingCalibration:
    """``T_robot_vis`` from spot rotations and straight drives (paper §3.2, least squares).

    Parameters
    ----------
    dphi_left_rad, dphi_right_rad
        ``(n,)`` wheel angle increments per interval; only used to find the manoeuvres.
    vis_motion
        ``(n, 3)`` V-frame motion per interval (pose of V at its end in V at its start).
        Rows with NaN are skipped.
    manoeuvres
        The spot rotations and straight drives; by default found with
        :func:`visiodometry.calibration.manoeuvres.find_manoeuvres` (``window``, ``tolerance``).

    Raises
    ------
    CalibrationError
        No (or too little) spot rotation, or no straight drive, in the data: the message
        names the manoeuvre to add.
    """
    vis = np.asarray(vis_motion, dtype=float)
    if vis.ndim != 2 or vis.shape[1] != 3:
        raise InputError(f"vis_motion: expected shape (n, 3), got {vis.shape}")
    left = finite_array(
        "dphi_left_rad", np.asarray(dphi_left_rad, dtype=float).reshape(-1), (len(vis),)
    )
    right = finite_array(
        "dphi_right_rad", np.asarray(dphi_right_rad, dtype=float).reshape(-1), (len(vis),)
    )
    found = (
        tuple(manoeuvres)
        if manoeuvres is not None
        else find_manoeuvres(left, right, window=window, tolerance=tolerance)
    )
    good = np.all(np.isfinite(vis), axis=1)
    messages: list[str] = []
    if not good.all():
        messages.append(
            f"mounting calibration: skipped {int(np.count_nonzero(~good))} intervals with NaN "
            "or infinite V motion"
        )
    spot = _select(found, SPOT, good)
    straight = _select(found, STRAIGHT, good)
    turned = float(np.sum(np.abs(vis[spot, 2]))) if len(spot) else 0.0
    if len(spot) < 3 or turned < MIN_SPOT_ROTATION_RAD:
        raise CalibrationError(
            f"mounting calibration: {len(spot)} spot-rotation steps turning "
            f"{math.degrees(turned):.1f} degrees in all; the robot origin in V needs spot "
            "rotations (wheels turning in opposite directions), at least a quarter turn each way"
        )
    if len(straight) < 3:
        raise CalibrationError(
            f"mounting calibration: {len(straight)} straight-drive steps; the heading of V "
            "needs straight drives (both wheels turning alike), forward and back"
        )

    # spot rotations: (I - R_k) c = t_k
    keep = np.ones(len(spot), dtype=bool)
    th = vis[spot, 2]
    cth, sth = np.cos(th), np.sin(th)
    A = np.zeros((len(spot), 2, 2))
    A[:, 0, 0], A[:, 0, 1] = 1.0 - cth, sth
    A[:, 1, 0], A[:, 1, 1] = -sth, 1.0 - cth
    t = vis[spot, :2]
    for _ in range(5):
        Ak, tk = A[keep].reshape(-1, 2), t[keep].reshape(-1)
        c, *_ = np.linalg.lstsq(Ak, tk, rcond=None)
        e = np.linalg.norm(t - A @ c, axis=1)
        s = max(_robust_sigma(e[keep]), 1e-15)
        new = e <= np.median(e[keep]) + TRIM_SIGMA * s
        if np.array_equal(new, keep):
            break
        keep = new
    Ak, tk = A[keep].reshape(-1, 2), t[keep].reshape(-1)
    e_spot = tk - Ak @ c
    dof = max(len(tk) - 2, 1)
    var = float(e_spot @ e_spot) / dof
    cov_c = var * np.linalg.inv(Ak.T @ Ak)
    dropped = int(np.count_nonzero(~keep))

    # straight drives: R(yaw) u_k is along the robot's direction of travel
    th2 = vis[straight, 2]
    R = np.zeros((len(straight), 2, 2))
    R[:, 0, 0], R[:, 0, 1] = 1.0 - np.cos(th2), np.sin(th2)
    R[:, 1, 0], R[:, 1, 1] = -np.sin(th2), 1.0 - np.cos(th2)
    u = vis[straight, :2] - R @ c
    sign = np.sign(left[straight] + right[straight])
    want = np.stack([sign * np.cos(th2 / 2), sign * np.sin(th2 / 2)], axis=-1)
    ang = se2.wrap_angle(np.arctan2(want[:, 1], want[:, 0]) - np.arctan2(u[:, 1], u[:, 0]))
    w = np.sum(u**2, axis=1)
    keep2 = (w > 0) & (sign != 0)
    for _ in range(5):
        yaw = math.atan2(
            np.sum(w[keep2] * np.sin(ang[keep2])), np.sum(w[keep2] * np.cos(ang[keep2]))
        )
        d = se2.wrap_angle(ang - yaw)
        s = max(_robust_sigma(d[keep2] * np.sqrt(w[keep2] / np.mean(w[keep2]))), 1e-15)
        new = (w > 0) & (sign != 0) & (np.abs(d) * np.sqrt(w / np.mean(w[keep2])) <= TRIM_SIGMA * s)
        if np.array_equal(new, keep2):
            break
        keep2 = new
    d = se2.wrap_angle(ang - yaw)[keep2]
    wk = w[keep2]
    var_yaw = float(np.sum(wk * d**2) / (max(len(d) - 1, 1) * np.sum(wk)))
    dropped += int(np.count_nonzero(~keep2))

    Ryaw = se2.rot2(yaw)
    J = np.array([[0.0, -1.0], [1.0, 0.0]])
    pos = -Ryaw @ c
    Jc = -Ryaw
    Jy = -Ryaw @ J @ c
    cov = np.zeros((3, 3))
    cov[:2, :2] = Jc @ cov_c @ Jc.T + np.outer(Jy, Jy) * var_yaw
    cov[:2, 2] = cov[2, :2] = Jy * var_yaw
    cov[2, 2] = var_yaw
    if dropped:
        messages.append(
            f"mounting calibration: dropped {dropped} of {len(spot) + len(straight)} steps "
            "that disagree with the rest (slip or failed exteroceptive motion)"
        )
    for m in messages:
        warnings.warn(m, CalibrationWarning, stacklevel=2)
    return MountingCalibration(
        T_robot_vis=np.array([pos[0], pos[1], yaw]),
        covariance=cov,
        origin_in_vis=c,
        origin_covariance=cov_c,
        spot_steps=int(np.count_nonzero(keep)),
        straight_steps=int(np.count_nonzero(keep2)),
        dropped_steps=dropped,
        spot_rms_m=float(np.sqrt(np.mean(e_spot**2))),
        straight_rms_rad=float(np.sqrt(np.mean(d**2))),
        manoeuvres=found,
        warnings=tuple(messages),
    )
