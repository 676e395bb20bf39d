"""Calibration from recordings: the glue between recordings, the front end and the solvers.

The solvers in :mod:`visiodometry.calibration` take arrays; this package makes those
arrays from recordings:

* **tape** (paper §3.1): the graduation marks of tape-measure images, found by
  :func:`visiodometry.calibration.tape_detect.detect_marks` from the one reading noted per
  image (the recording's tape notes), or read from a marks CSV, then
  :func:`visiodometry.calibration.tape.calibrate_tape`;
* **joint** (kinematic-extrinsic): a drive through the visiodometry front end with the
  tape-calibrated cameras (V-frame motion per frame step with covariance), the wheel angle
  increments over the same steps, then
  :func:`visiodometry.calibration.joint.calibrate_joint`; spot rotations and straight
  drives found in it also give the paper's §3.2 estimate of ``T_robot_vis``
  (:func:`visiodometry.calibration.mounting.calibrate_mounting`) as a cross-check.

The modules: :mod:`.tape` (:func:`calibrate_tape_source`) and :mod:`.joint`
(:func:`calibrate_joint_recording`).
"""

from visiodometry.app.calibrate.joint import JointResult as JointResult
from visiodometry.app.calibrate.joint import calibrate_joint_recording as calibrate_joint_recording
from visiodometry.app.calibrate.joint import joint_inputs as joint_inputs
from visiodometry.app.calibrate.joint import scale_sigma as scale_sigma
from visiodometry.app.calibrate.joint import wheel_increments as wheel_increments
from visiodometry.app.calibrate.tape import TapeResult as TapeResult
from visiodometry.app.calibrate.tape import calibrate_tape_source as calibrate_tape_source
from visiodometry.app.calibrate.tape import (
    tape_marks_from_recording as tape_marks_from_recording,
)
