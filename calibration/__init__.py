"""The rig model and the least-squares calibration solvers (bottom layer).

``calibration.rig`` holds the camera and wheel model and the geometry every other layer
shares; ``calibration.kinematics`` and ``calibration.se2`` the differential-drive and SE(2)
maths. The solvers take arrays and return rig parameters with uncertainties:
``calibration.tape`` (cameras from tape marks, paper §3.1), ``calibration.tape_detect``
(the marks found in tape images), ``calibration.manoeuvres``
and ``calibration.mounting`` (``T_robot_vis`` from spot rotations and straight drives,
paper §3.2),
``calibration.joint`` (wheel radii, wheelbase and ``T_robot_vis`` jointly), and
``calibration.export`` (the calibrated rig, ROS diff_drive_controller values);
``calibration.synthetic`` generates calibration data with known truth. This package
imports no other package of the toolkit.
"""

from calibration.errors import (
    CalibrationError,
    CalibrationWarning,
    ConfigError,
    InputError,
    VisiodometryError,
)
from calibration.rig import PAL_ASPECT, Camera, Rig, Wheels, default_rig, load_rig, save_rig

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
