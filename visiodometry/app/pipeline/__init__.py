"""The streaming pipeline: recording -> shifts -> motion steps -> fusion -> results.

One pass over the recording: frame sets are decoded, tracked and released one at a time
(each camera tracked in a process of its own); the per-step results (a few numbers per
step) are collected in blocks, solved for the V-frame motion in a vectorised batch
(:func:`visiodometry.vision.motion.solve_vis_motion_batch`, the midpoint model), carried to the
robot frame through ``T_robot_vis`` (paper eq. 5) and handed to the fusion layer
(:class:`visiodometry.fusion.fuse.Fuser`: wheel odometry, slip detection, iSAM2). Memory stays flat
however long the run: no frame outlives its step, and the per-step results go to disk as
they are made, a block at a time (a :class:`visiodometry.core.spool.Spool`, in a temporary
folder or the one :func:`run_pipeline` is given). What a run returns are arrays mapped
from those files, which cost no memory until read; the trajectories, their covariances
and the metrics are computed from them a block at a time (the same numbers as in one
piece).

Three trajectories come out, all starting at the same pose (the ground truth's first pose
when the recording has one, else the origin):

* ``vis``: visiodometry alone, the paper's method (improved): robot motions integrated with
  ``p' = p * M`` (paper eq. 5);
* ``wheels``: wheel odometry alone (exact arcs from the calibrated wheels);
* ``fused``: the smoother's estimate from both.

The modules, one job each: :mod:`.options` (:class:`PipelineOptions`), :mod:`.results`
(:class:`Steps`, :class:`PipelineResult`, the metrics computed a block at a time),
:mod:`.estimates` (the shift estimates between tracking and solving), :mod:`.workers` (the
cameras' tracking processes), :mod:`.solve` (the step solve), :mod:`.trajectories` (the
trajectories and the calibration covariance) and :mod:`.run` (:func:`run_pipeline`). Every
name is imported from here, ``from visiodometry.app.pipeline import run_pipeline``.
"""

from visiodometry.app.pipeline.options import PipelineOptions as PipelineOptions
from visiodometry.app.pipeline.results import METHODS as METHODS
from visiodometry.app.pipeline.results import PipelineResult as PipelineResult
from visiodometry.app.pipeline.results import Steps as Steps
from visiodometry.app.pipeline.results import streamed_metrics as streamed_metrics
from visiodometry.app.pipeline.results import streamed_nees as streamed_nees
from visiodometry.app.pipeline.run import max_shift_px as max_shift_px
from visiodometry.app.pipeline.run import run_pipeline as run_pipeline
from visiodometry.app.pipeline.trajectories import _Path as _Path
from visiodometry.app.pipeline.trajectories import (
    calibration_covariance as calibration_covariance,
)
