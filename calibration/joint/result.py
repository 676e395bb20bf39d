"""The result of the joint calibration: :class:`JointCalibration` and the order of its
parameters, :data:`PARAMETER_NAMES`."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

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
