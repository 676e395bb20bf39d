"""The options of :func:`visiodometry.app.pipeline.run_pipeline`."""

from __future__ import annotations

import math
from dataclasses import dataclass

from visiodometry.core.errors import InputError, option_name
from visiodometry.core.options import ShiftWindows, SmootherMode, check_choice


@dataclass(frozen=True)
class PipelineOptions:
    """Options of :func:`run_pipeline` (all have defaults for a Pioneer-like robot).

    Attributes
    ----------
    max_speed_m_s
        Fastest plausible ground speed under a camera; bounds the shift search
        (``max_speed * frame period / scale``, at most 40% of the image).
    rigidity_sigma
        Steps whose rigidity residual (change of the distance between the cameras' ground
        points) exceeds this many of its standard deviations are invalid: one camera's
        shift is wrong. The standard deviation is the one propagated from the shift
        covariances plus ``rigidity_rel`` of the step's ground motion (what calibration
        errors of the camera scales leave) in quadrature.
    rigidity_rel
        Relative model error of the rigidity residual (see ``rigidity_sigma``).
    fuse
        Run the fusion layer (needs wheel data); ``False`` for visiodometry alone.
    mode
        ``fixed_lag`` (bounded memory, any length) or ``full`` (the whole graph; needed for
        absolute factors such as a surveyed end pose).
    threads
        Cameras tracked in parallel, each in a process of its own (1: all in this one).
    windows
        Shift tracker windows (:class:`visiodometry.vision.shifts.ShiftTracker`): ``aligned``
        (most accurate) or ``fixed`` (fastest).
    block_steps
        Steps solved and fused together (vectorised); memory is bounded by it.
    one_camera_steps
        Where only one camera has a valid shift (the other frozen, say) and the wheels
        have data, give the fusion a one-camera step: the camera's shift fixes the motion
        of its ground point, the wheels' rotation is the linearisation point, and the
        step says nothing of the rotation
        (:func:`visiodometry.vision.motion.solve_one_camera_batch`).
        The visiodometry-only trajectory does not use them (their rotation is the wheels').
    calibration_uncertainty
        Add the rig's stated calibration uncertainty (its ``uncertainty`` 1-sigma values of
        the cameras and of ``T_robot_vis``) to the fused covariances, propagated through
        the visiodometry solve (:func:`calibration_covariance`). Calibration errors are the
        same at every step, so they grow with the distance and turning, which the per-step
        covariances cannot express; without this the fused covariances of a calibrated rig
        are too small over long runs. Not with absolute factors (``absolute``), which pin
        that drift.
    strict
        A stream the run uses (its cameras, the wheels when fusing, the ground truth) that
        covers much less of the recording than the others
        (:attr:`visiodometry.datasets.recording.StreamCoverage.problem`) is an error before anything
        is tracked; otherwise a warning on stderr, kept in :attr:`PipelineResult.warnings`.
    progress
        Progress bar on stderr.
    """

    max_speed_m_s: float = 0.6
    rigidity_sigma: float = 6.0
    rigidity_rel: float = 1e-3
    fuse: bool = True
    mode: SmootherMode = "fixed_lag"
    threads: int = 2
    windows: ShiftWindows = "aligned"
    block_steps: int = 128
    one_camera_steps: bool = True
    calibration_uncertainty: bool = True
    strict: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_speed_m_s) and self.max_speed_m_s > 0):
            raise InputError(
                f"max_speed_m_s: expected a positive speed, got {self.max_speed_m_s!r}"
            )
        if not self.rigidity_sigma > 0:
            raise InputError(
                f"rigidity_sigma: expected a positive number, got {self.rigidity_sigma}"
            )
        check_choice("mode", self.mode, SmootherMode)
        check_choice("windows", self.windows, ShiftWindows)
        if self.threads < 1:
            raise InputError(
                f"{option_name('threads')}: expected at least 1 process, got {self.threads}"
            )
        if self.block_steps < 1:
            raise InputError(f"block_steps: expected at least 1 step, got {self.block_steps}")
