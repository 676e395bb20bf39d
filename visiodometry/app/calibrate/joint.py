"""Joint kinematic-extrinsic calibration from a drive: the visiodometry front end with the
tape-calibrated cameras (V-frame motion per frame step with covariance), the wheel angle
increments over the same steps, then :func:`visiodometry.calibration.joint.calibrate_joint`;
spot rotations and straight drives in it also give the paper's §3.2 estimate of
``T_robot_vis`` (:func:`visiodometry.calibration.mounting.calibrate_mounting`) as a
cross-check."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from visiodometry.app.pipeline import PipelineOptions, Steps, run_pipeline
from visiodometry.calibration.export import calibrated_rig
from visiodometry.calibration.joint import JointCalibration, calibrate_joint
from visiodometry.calibration.mounting import MountingCalibration, calibrate_mounting
from visiodometry.core.errors import CalibrationError, CalibrationWarning, option_name
from visiodometry.core.rig import Rig, Wheels
from visiodometry.datasets.recording import Recording
from visiodometry.fusion.wheels import WheelAngles, WheelOdometry

Array = npt.NDArray[np.float64]


@dataclass
class JointResult:
    """The joint calibration, the §3.2 cross-check, and the rig they give."""

    joint: JointCalibration
    mounting: MountingCalibration | None
    rig: Rig
    steps: int
    valid_steps: int
    warnings: tuple[str, ...]


def joint_inputs(
    rec: Recording, rig: Rig, *, progress: bool = False
) -> tuple[Array, Array, Array, Array, Steps]:
    """Wheel angle increments and V-frame motions (with covariances) per frame step.

    The steps are those the wheel readings reach (:func:`wheel_increments`): steps at the
    start or end of the drive with stamps just outside the readings are left out. Steps
    inside without wheel readings or without a visiodometry estimate are passed with NaN
    motions, and the solver reports them as skipped. The returned ``Steps`` are all the
    front end's steps.
    """
    wheels = rec.wheels
    if wheels is None or len(wheels) < 2:
        raise CalibrationError(
            f"{rec.path}: no wheel data; the joint calibration needs wheel encoders "
            f"(give {option_name('wheel_topic')})"
        )
    steps = run_pipeline(rec, rig, options=PipelineOptions(fuse=False, progress=progress)).steps
    left, right = wheels.angles(rig.wheels)
    dphi, covered, use = wheel_increments(
        WheelAngles(wheels.stamps_ns, left, right), rig.wheels, steps.stamps_ns
    )
    ok = steps.valid & covered
    # Steps without wheel readings or a visiodometry estimate are skipped by the solver
    # (NaN motion); their wheel increments are set to zero, which it never uses.
    dphi = np.where(ok[:, None], dphi, 0.0)
    vis = np.where(ok[:, None], steps.vis_motion, np.nan)
    cov = np.where(ok[:, None, None], steps.vis_cov, np.nan)
    return dphi[use, 0], dphi[use, 1], vis[use], cov[use], steps


def wheel_increments(
    samples: WheelAngles, wheels: Wheels, stamps_ns: npt.ArrayLike
) -> tuple[Array, npt.NDArray[np.bool_], slice]:
    """Wheel angle increments between consecutive stamps, and which steps readings reach.

    Parameters
    ----------
    samples
        Encoder readings as unwrapped wheel angles (rad).
    wheels
        The rig's wheels (encoder resolution).
    stamps_ns
        ``n + 1`` frame-set stamps: step ``k`` goes from stamp ``k`` to ``k + 1``.

    Returns
    -------
    dphi_rad
        ``(n, 2)`` left and right wheel angle increments (NaN where not covered).
    covered
        ``(n,)`` whether readings cover both stamps of each step.
    use
        The steps from the first to the last that readings cover, when the stamps before
        and after those lie just outside the readings
        (:meth:`visiodometry.fusion.wheels.WheelOdometry.just_outside`: the encoders started a
        moment
        after the first frame or stopped a moment before the last, as the fusion counts
        them too); on a side with a longer stretch outside the readings, every step (the
        solver then reports those it skips).
    """
    odo = WheelOdometry(wheels)
    odo.add_samples(samples.stamps_ns, samples.left_rad, samples.right_rad)
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    ang, _, at = odo.angles_at(stamps)
    outside = odo.just_outside(stamps)
    n = max(stamps.size - 1, 0)
    reached = np.flatnonzero(at)
    lo, hi = 0, n
    if n and reached.size:
        first, last = int(reached[0]), int(reached[-1])
        lo = first if outside[:first].all() else 0
        hi = max(last if outside[last + 1 :].all() else n, lo)
    return np.diff(ang, axis=0), at[:-1] & at[1:], slice(lo, hi)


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
