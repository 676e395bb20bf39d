"""The trajectory type: stamped planar poses with optional covariances.

Shared by the layers that make trajectories (:mod:`visiodometry.fusion`) and those that read
and write them (:mod:`visiodometry.datasets.trajectory`: TUM and CSV files), so it lives in
the core. Poses are ``(x_m, y_m, theta_rad)`` in the conventions of
:mod:`visiodometry.core.se2` (those of ``gtsam.Pose2``); a covariance is ``3 x 3`` in the
pose's tangent space, ordered ``(x, y, theta)`` (perturbations in the pose's own frame:
``pose * Expmap(delta)``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from visiodometry.core.errors import InputError

Array = npt.NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Stamped planar poses ``(x_m, y_m, theta_rad)`` with optional ``(n, 3, 3)`` covariances.

    Attributes
    ----------
    stamps_ns
        ``(n,)`` int64 stamps (ns), strictly increasing.
    poses
        ``(n, 3)`` poses ``(x_m, y_m, theta_rad)`` in the world frame; finite.
    cov
        ``(n, 3, 3)`` covariances in each pose's tangent space (m^2, m rad, rad^2), or
        ``None`` for no covariance.

    The arrays are stored read-only; a malformed trajectory raises
    :class:`visiodometry.core.errors.InputError`.
    """

    stamps_ns: npt.NDArray[np.int64]
    poses: Array
    cov: Array | None = None

    def __post_init__(self) -> None:
        stamps = np.asarray(self.stamps_ns, dtype=np.int64).reshape(-1)
        poses = np.asarray(self.poses, dtype=float).reshape(-1, 3)
        if poses.shape[0] != stamps.size:
            raise InputError(f"trajectory: {stamps.size} stamps but {poses.shape[0]} poses")
        if not np.all(np.isfinite(poses)):
            raise InputError("trajectory: poses hold NaN or infinite values")
        if np.any(np.diff(stamps) <= 0):
            i = int(np.flatnonzero(np.diff(stamps) <= 0)[0]) + 1
            raise InputError(
                f"trajectory: stamps must increase; pose {i} is not after pose {i - 1}"
            )
        cov = None
        if self.cov is not None:
            cov = np.asarray(self.cov, dtype=float)
            if cov.shape != (stamps.size, 3, 3):
                raise InputError(
                    f"trajectory: cov must have shape ({stamps.size}, 3, 3), got {cov.shape}"
                )
            cov.setflags(write=False)
        stamps.setflags(write=False)
        poses.setflags(write=False)
        object.__setattr__(self, "stamps_ns", stamps)
        object.__setattr__(self, "poses", poses)
        object.__setattr__(self, "cov", cov)

    def __len__(self) -> int:
        return int(self.stamps_ns.size)
