"""Calibration from recordings: the glue between recordings, the front end and the solvers.

The solvers in :mod:`calibration` take arrays; this module makes those arrays from
recordings:

* **tape** (paper §3.1): the graduation marks of tape-measure images, found by
  :func:`calibration.tape_detect.detect_marks` from the one reading noted per image (the
  recording's tape notes), or read from a marks CSV, then
  :func:`calibration.tape.calibrate_tape`;
* **joint** (kinematic-extrinsic): a drive through the visiodometry front end with the
  tape-calibrated cameras (V-frame motion per frame step with covariance), the wheel angle
  increments over the same steps, then :func:`calibration.joint.calibrate_joint`; spot
  rotations and straight drives found in it also give the paper's §3.2 estimate of
  ``T_robot_vis`` (:func:`calibration.mounting.calibrate_mounting`) as a cross-check.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from calibration.errors import CalibrationError, CalibrationWarning
from calibration.export import calibrated_rig
from calibration.joint import JointCalibration, calibrate_joint
from calibration.mounting import MountingCalibration, calibrate_mounting
from calibration.rig import Rig
from calibration.tape import TapeCalibration, calibrate_tape
from calibration.tape_detect import detect_marks
from datasets.recording import Recording
from fusion.wheels import WheelOdometry
from visiodometry.pipeline import PipelineOptions, Steps, run_pipeline

Array = npt.NDArray[np.float64]


@dataclass
class TapeResult:
    """The tape calibration and where its marks came from."""

    calibration: TapeCalibration
    rig: Rig
    marks_source: str  # "detected" or the marks file
    notes: tuple[str, ...]  # images without a tape, and other remarks
    warnings: tuple[str, ...]


@dataclass
class JointResult:
    """The joint calibration, the §3.2 cross-check, and the rig they give."""

    joint: JointCalibration
    mounting: MountingCalibration | None
    rig: Rig
    steps: int
    valid_steps: int
    warnings: tuple[str, ...]


def tape_marks_from_recording(rec: Recording, rig: Rig) -> tuple[Any, tuple[str, ...]]:
    """Detect the graduation marks in a recording of tape images.

    Each image must have a tape note (the reading of the graduation nearest the image
    centre, as a person notes it when taking the photographs); images without a note are
    skipped.
    """
    notes = {(n.camera, n.stamp_ns): n for n in rec.tape_notes}
    if not notes:
        raise CalibrationError(
            f"{rec.path}: no tape notes; each tape image needs the reading of the graduation "
            "nearest its centre (tape_notes.csv: placement,camera,stamp_ns,reading_m)"
        )
    images, cameras, readings, placements = [], [], [], []
    for cam in rig.cameras:
        if cam.name not in rec.camera_names:
            continue
        for stamp, frame in rec.frames(cam.name):
            note = notes.get((cam.name, stamp))
            if note is None:
                continue
            images.append(frame)
            cameras.append(cam)
            readings.append(note.reading_m)
            placements.append(note.placement)
    if not images:
        raise CalibrationError(
            f"{rec.path}: none of the tape notes matches an image of cameras "
            f"{[c.name for c in rig.cameras]} (check the stamps and camera names)"
        )
    return detect_marks(images, cameras, readings, placements)


def calibrate_tape_source(
    source: str | Path, nominal: Rig, *, estimate_aspect: bool = True
) -> TapeResult:
    """Tape calibration from a marks CSV or a recording of tape images."""
    from datasets import open_recording, read_marks

    path = Path(source)
    notes: tuple[str, ...] = ()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", CalibrationWarning)
        if path.suffix.lower() == ".csv":
            marks = read_marks(path)
            origin = str(path)
        else:
            with open_recording(path, rig=nominal) as rec:
                marks, notes = tape_marks_from_recording(rec, nominal)
            origin = "detected"
        cal = calibrate_tape(marks, nominal.cameras, estimate_aspect=estimate_aspect)
    said = tuple(str(w.message) for w in caught) + tuple(cal.warnings)
    rig = calibrated_rig(nominal, tape=cal)
    return TapeResult(cal, rig, origin, tuple(notes), tuple(dict.fromkeys(said)))


def joint_inputs(
    rec: Recording, rig: Rig, *, progress: bool = False
) -> tuple[Array, Array, Array, Array, Steps]:
    """Wheel angle increments and V-frame motions (with covariances) per frame step."""
    wheels = rec.wheels
    if wheels is None or len(wheels) < 2:
        raise CalibrationError(
            f"{rec.path}: no wheel data; the joint calibration needs wheel encoders "
            "(give --wheel-topic)"
        )
    steps = run_pipeline(rec, rig, options=PipelineOptions(fuse=False, progress=progress)).steps
    odo = WheelOdometry(rig.wheels)
    left, right = wheels.angles(rig.wheels)
    odo.add_samples(wheels.stamps_ns, left, right)
    ang, _, covered = odo.angles_at(steps.stamps_ns)
    dphi = np.diff(ang, axis=0)
    ok = steps.valid & covered[:-1] & covered[1:]
    # Steps without wheel readings or a visiodometry estimate are skipped by the solver
    # (NaN motion); their wheel increments are set to zero, which it never uses.
    dphi = np.where(ok[:, None], dphi, 0.0)
    vis = np.where(ok[:, None], steps.vis_motion, np.nan)
    cov = np.where(ok[:, None, None], steps.vis_cov, np.nan)
    return dphi[:, 0], dphi[:, 1], vis, cov, steps


def scale_sigma(rig: Rig) -> float:
    """Relative 1-sigma of the camera scale from a tape-calibrated rig's uncertainty."""
    rel = []
    for i, cam in enumerate(rig.cameras):
        sd = rig.uncertainty.get(f"cameras[{i}].scale_m_per_px")
        if sd is not None:
            rel.append(sd / float(cam.parameters()["scale_m_per_px"]))
    return float(max(rel)) if rel else 0.0


def calibrate_joint_recording(rec: Recording, rig: Rig, *, progress: bool = False) -> JointResult:
    """Joint kinematic-extrinsic calibration from a drive (the rig's cameras are kept)."""
    dl, dr, vis, cov, steps = joint_inputs(rec, rig, progress=progress)
    tick = 2.0 * math.pi / rig.wheels.ticks_per_rev
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", CalibrationWarning)
        joint = calibrate_joint(
            dl,
            dr,
            vis,
            vis_covariance=cov,
            wheel_sigma_rad=tick / math.sqrt(12.0),
            nominal=rig.wheels,
            scale_rel_sigma=scale_sigma(rig),
            nominal_T_robot_vis=rig.T_robot_vis,
        )
        mounting: MountingCalibration | None
        try:
            mounting = calibrate_mounting(dl, dr, vis)
        except CalibrationError as err:
            mounting = None
            warnings.warn(f"paper 3.2 cross-check not possible: {err}", CalibrationWarning, 2)
    said = tuple(str(w.message) for w in caught) + tuple(joint.warnings)
    if mounting is not None:
        said += tuple(mounting.warnings)
    # Keep the tape calibration's uncertainty and residuals beside the new ones.
    new = calibrated_rig(rig, mounting=mounting, joint=joint)
    unc = {**rig.uncertainty, **new.uncertainty}
    res = {**rig.residuals, **new.residuals}
    out = new.with_values(uncertainty=unc, residuals=res)
    return JointResult(
        joint,
        mounting,
        out,
        len(steps),
        int(np.count_nonzero(np.isfinite(vis[:, 0]))),
        tuple(dict.fromkeys(said)),
    )
