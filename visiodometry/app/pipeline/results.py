"""What :func:`visiodometry.app.pipeline.run_pipeline` returns: the per-step results, the
trajectories, and their metrics computed a block at a time."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from visiodometry.core.rig import Rig
from visiodometry.core.spool import Spool, read_rows, row_blocks
from visiodometry.fusion.metrics import TrajectoryMetrics, nees, trajectory_metrics
from visiodometry.fusion.stats import chi2_isf

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

if TYPE_CHECKING:  # visiodometry.fusion.fuse imports gtsam
    from visiodometry.fusion.fuse import FusionResult


#: The trajectories a run produces: visiodometry alone, wheel odometry alone, fused.
METHODS = ("vis", "wheels", "fused")


@dataclass
class Steps:
    """Per-step results of the visiodometry front end (``n`` steps, ``n + 1`` stamps).

    Step ``k`` goes from ``stamps_ns[k]`` to ``stamps_ns[k + 1]``. Shift arrays have a camera
    axis in the rig's camera order. ``robot_motion``/``robot_cov`` are NaN where
    ``valid`` is False; ``reason`` says why (``camera frozen: <cameras> ...`` where a
    camera repeated its image; empty for valid steps). ``one_camera`` marks invalid steps
    the fusion got a one-camera step for (:attr:`PipelineOptions.one_camera_steps`).

    From :func:`run_pipeline`, the arrays are mapped from its spool (``numpy.memmap``) and
    ``reason`` is a :class:`visiodometry.core.spool.Strings`: nothing is resident until read.
    """

    stamps_ns: IntArray
    shift_px: Array  # (n, c, 2)
    shift_cov_px2: Array  # (n, c, 2, 2)
    shift_valid: BoolArray  # (n, c)
    shift_point_px: Array  # (n, c, 2) where each shift was measured (ShiftEstimate.point_px)
    quality: Array  # (n, c)
    vis_motion: Array  # (n, 3) V frame
    vis_cov: Array  # (n, 3, 3) V frame, GTSAM tangent convention
    robot_motion: Array  # (n, 3)
    robot_cov: Array  # (n, 3, 3)
    rigidity_residual_m: Array  # (n,)
    rigidity_std_m: Array  # (n,)
    valid: BoolArray  # (n,)
    reason: Sequence[str]
    skipped_frames: IntArray  # (n,) camera periods missing inside the step
    one_camera: BoolArray  # (n,)

    def __len__(self) -> int:
        return int(self.valid.size)

    def since(self, first: int) -> Steps:
        """Steps ``first`` onwards (stamps ``first`` onwards)."""
        out: dict[str, Any] = {}
        for name, value in vars(self).items():
            out[name] = value[first:]
        return Steps(**out)


@dataclass
class PipelineResult:
    """Everything one run of :func:`run_pipeline` produced.

    The per-step arrays (``steps``, ``poses``, ``covariances``, ``truth``, the fusion's) are
    mapped from ``spool``, which holds their files (removed with it, when the result is
    garbage-collected).
    """

    rig: Rig
    steps: Steps
    poses: dict[str, Array]  # method -> (n + 1, 3)
    covariances: dict[str, Array]  # method -> (n + 1, 3, 3) (fused only)
    truth: Array | None  # (n + 1, 3) ground truth at the pose stamps
    fusion: FusionResult | None
    counts: dict[str, int]
    timings_s: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    spool: Spool | None = field(default=None, repr=False)

    @property
    def stamps_ns(self) -> IntArray:
        return self.steps.stamps_ns

    def metrics(self) -> dict[str, TrajectoryMetrics]:
        """Metrics of each trajectory against the ground truth (empty without it), one
        trajectory in memory at a time (:func:`streamed_metrics`)."""
        if self.truth is None:
            return {}
        gt = read_rows(self.truth)
        return {
            name: streamed_metrics(poses, gt, covariances=self.covariances.get(name))
            for name, poses in self.poses.items()
        }


def streamed_metrics(
    est: Array, gt: Array, *, covariances: Array | None = None
) -> TrajectoryMetrics:
    """:func:`visiodometry.fusion.metrics.trajectory_metrics`, the same numbers, for arrays that
    may be
    mapped from a spool: the poses are read into memory (not through their maps), the
    covariances a block at a time for the NEES (:func:`streamed_nees`)."""
    e, g = read_rows(est), read_rows(gt)
    m = trajectory_metrics(e, g)
    if covariances is None:
        return m
    mean_nees, within = streamed_nees(e, g, covariances)
    return replace(m, mean_nees=mean_nees, nees_within_95=within)


def streamed_nees(
    est: Array, gt: Array, covariances: Array, *, skip_first: int = 1
) -> tuple[float, float]:
    """``(mean_nees, nees_within_95)`` of :func:`visiodometry.fusion.metrics.trajectory_metrics`
    (its
    ``skip_first_nees``), from :func:`visiodometry.fusion.metrics.nees` a block of poses at a
    time."""
    n = len(est)
    bounds = list(row_blocks(n))
    if len(bounds) > 1 and bounds[-1][1] - bounds[-1][0] < 2:
        # nees() takes two poses or more: the last lone pose joins the block before it
        bounds[-2:] = [(bounds[-2][0], n)]
    parts = [
        nees(read_rows(est, a, b), read_rows(gt, a, b), read_rows(covariances, a, b))
        for a, b in bounds
    ]
    v = np.concatenate(parts)[skip_first:] if parts else np.zeros(0)
    return float(np.mean(v)), float(np.mean(v <= chi2_isf(0.05, 3)))
