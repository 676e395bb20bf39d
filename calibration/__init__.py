"""The rig model and the least-squares calibration solvers (bottom layer).

``calibration.rig`` holds the camera and wheel model and the geometry every other layer
shares; ``calibration.kinematics`` and ``calibration.se2`` the differential-drive and SE(2)
maths. This package imports no other package of the toolkit.
"""

from calibration.errors import CalibrationError, ConfigError, InputError, VisiodometryError
from calibration.rig import PAL_ASPECT, Camera, Rig, Wheels, default_rig, load_rig, save_rig

__all__ = [
    "PAL_ASPECT",
    "CalibrationError",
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
