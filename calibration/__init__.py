"""Calibration: the least-squares solvers that estimate the rig (layer 1, above
:mod:`visiodometry.core`, which holds the rig model itself).

The solvers take arrays and return rig parameters with uncertainties:
:mod:`~visiodometry.calibration.tape` (cameras from tape marks, paper §3.1),
:mod:`~visiodometry.calibration.tape_detect` (the marks found in tape images),
:mod:`~visiodometry.calibration.manoeuvres` and :mod:`~visiodometry.calibration.mounting`
(``T_robot_vis`` from spot rotations and straight drives, paper §3.2),
:mod:`~visiodometry.calibration.joint` (wheel radii, wheelbase and ``T_robot_vis`` jointly,
after Censi et al. 2013) and :mod:`~visiodometry.calibration.export` (the calibrated rig, ROS
diff_drive_controller values). Calibration drives with known truth to try them on are the
simulator's (:mod:`visiodometry.datasets.simulator.calibration_drive`). Imports only
:mod:`visiodometry.core`; the rig model and the errors are re-exported here for convenience.
"""

from visiodometry.core.errors import (
    CalibrationError,
    CalibrationWarning,
    ConfigError,
    InputError,
    VisiodometryError,
)
from visiodometry.core.rig import PAL_ASPECT, Camera, Rig, Wheels, default_rig, load_rig, save_rig

__all__ = [
    "PAL_ASPECT",
    "CalibrationError",
    "CalibrationWarning",
    "Camera",
    "ConfigError",
    "InputError",
    "Rig",
    "VisiodometryError",
    "Wheels",
    "default_rig",
    "load_rig",
    "save_rig",
]
