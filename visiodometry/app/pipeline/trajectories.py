"""The trajectories of a run, integrated a block of steps at a time (the same poses as in
one piece), and the covariance due to the rig's calibration uncertainty."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator

import numpy as np
import numpy.typing as npt

from visiodometry.app.pipeline.results import Steps
from visiodometry.core import se2
from visiodometry.core.rig import Rig, perturbed
from visiodometry.core.spool import SpoolColumns, read_rows, row_blocks
from visiodometry.datasets.model import PoseSeries
from visiodometry.vision.motion import solve_vis_motion_batch

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


def _propagated_keys(rig: Rig) -> list[str]:
    """The rig uncertainty keys :func:`calibration_covariance` uses (cameras, mounting)."""
    return [
        k
        for k, sigma in rig.uncertainty.items()
        if (k.startswith("cameras[") or k.startswith("T_robot_vis.")) and sigma > 0
    ]


def calibration_covariance(
    rig: Rig, steps: Steps, start: npt.ArrayLike = (0.0, 0.0, 0.0)
) -> Array | None:
    """Covariance ``(n + 1, 3, 3)`` of the visiodometry trajectory from ``start`` (world
    frame; zero at the start) due to the rig's calibration uncertainty; ``None`` if the rig
    states none for its cameras or ``T_robot_vis``.

    Each parameter with a 1-sigma value in ``rig.uncertainty`` is moved by that sigma
    (:func:`visiodometry.core.rig.perturbed`), every step's motion solved again from the same
    shifts, and the trajectories integrated; the covariance is the sum over parameters of
    the outer products of the trajectory differences (parameters taken as independent:
    the rig file holds no correlations, so effects that would cancel, such as equal scale
    errors of two cameras on the heading, are counted in full). Wheel parameters are left
    out: the fused trajectory follows the cameras. (Computed a block of steps at a time,
    :func:`_calibration_covariance_blocks`; the run keeps the blocks on disk.)
    """
    blocks = _calibration_covariance_blocks(rig, steps, start)
    return None if blocks is None else np.concatenate(list(blocks))


def _calibration_covariance_blocks(
    rig: Rig, steps: Steps, start: npt.ArrayLike
) -> Iterator[Array] | None:
    """:func:`calibration_covariance` a block of poses at a time (the first block starts
    with the start pose's zero), the same numbers; ``None`` where it gives ``None``."""
    keys = _propagated_keys(rig)
    if not keys or len(steps) == 0:
        return None
    rigs = [rig, *(perturbed(rig, key, float(rig.uncertainty[key])) for key in keys)]

    def blocks() -> Iterator[Array]:
        paths = [_Path(start) for _ in rigs]
        for a, b in row_blocks(len(steps)):
            valid = read_rows(steps.valid, a, b)
            ok = valid & np.all(np.isfinite(read_rows(steps.robot_motion, a, b)), axis=1)
            use = read_rows(steps.shift_valid, a, b) & ok[:, None]
            shift = read_rows(steps.shift_px, a, b)
            cov_px2 = read_rows(steps.shift_cov_px2, a, b)
            point = read_rows(steps.shift_point_px, a, b)
            trajectories = []
            for r, path in zip(rigs, paths):
                # The closed-form solve is enough for differences (the same NEES on the
                # demo's runs as with the Gauss-Newton refinements, at half the cost).
                batch = solve_vis_motion_batch(
                    r, shift, cov_px2, valid=use, points_px=point, iterations=0
                )
                # a step left invalid repeats the previous valid motion, as in the
                # trajectory itself
                motion = path.repeat_valid(r.vis_to_robot_motion(batch.motion), ok)
                trajectories.append(path.add(np.where(np.isfinite(motion), motion, 0.0)))
            base = trajectories[0]
            cov = np.zeros((len(base), 3, 3))
            for traj in trajectories[1:]:
                d = traj - base
                d[:, 2] = se2.wrap_angle(d[:, 2])
                cov += d[:, :, None] * d[:, None, :]
            yield cov

    return blocks()


class _Path:
    """:func:`visiodometry.core.se2.accumulate` a block of steps at a time: the same poses, digit
    for digit, as one call over all the steps (the same running sums, in the same order).

    :meth:`add` returns the poses after the block's steps (the first block's begin with
    the start pose); :meth:`repeat_valid` fills the motions of invalid steps with the
    previous valid one (zero before any), across blocks.
    """

    def __init__(self, start: npt.ArrayLike) -> None:
        self.start = np.asarray(start, dtype=float).reshape(3)
        self.sums = np.zeros(3)  # running sums of the heading steps and of the x, y moves
        self.first = True
        self.last_valid: Array | None = None

    def repeat_valid(self, motion: Array, valid: BoolArray) -> Array:
        last = np.maximum.accumulate(np.where(valid, np.arange(len(valid)), -1))
        before = self.last_valid if self.last_valid is not None else np.zeros(3)
        out = np.where(last[:, None] >= 0, motion[np.maximum(last, 0)], before)
        if valid.any():
            self.last_valid = motion[int(last[-1])].copy()
        return out

    def add(self, steps: Array) -> Array:
        # se2.accumulate's arithmetic, its cumulative sums continued from the last block's
        x0, y0, th0 = self.start
        if self.first:
            heading = np.cumsum(steps[:, 2])
            theta = th0 + np.concatenate([[0.0], heading])
            before, after = theta[:-1], theta
        else:
            heading = np.cumsum(np.concatenate([self.sums[2:], steps[:, 2]]))
            theta = th0 + heading
            before, after = theta[:-1], theta[1:]
            heading = heading[1:]
        c, s = np.cos(before), np.sin(before)
        dx = c * steps[:, 0] - s * steps[:, 1]
        dy = s * steps[:, 0] + c * steps[:, 1]
        if self.first:
            x, y = np.cumsum(dx), np.cumsum(dy)
        else:
            x = np.cumsum(np.concatenate([self.sums[:1], dx]))[1:]
            y = np.cumsum(np.concatenate([self.sums[1:2], dy]))[1:]
        out = np.empty((len(after), 3))
        rows = out[1:] if self.first else out
        if self.first:
            out[0, :2] = x0, y0
        rows[:, 0], rows[:, 1] = x0 + x, y0 + y
        out[:, 2] = se2.wrap_angle(after)
        if len(steps):
            self.sums = np.array([x[-1], y[-1], heading[-1]])
        self.first = False
        return out


def _fused_covariances(
    cov: Array, calib: Iterator[Array] | None, fused: Array, out: SpoolColumns
) -> Array:
    """The fused covariances (local coordinates) plus the calibration part (world frame,
    carried into each pose's coordinates), a block at a time into ``out``."""
    world = None if calib is None else _reblocked(calib, len(cov))
    for a, b in row_blocks(len(cov)):
        c = read_rows(cov, a, b)
        if world is not None:
            c = c + _to_local(next(world), read_rows(fused, a, b))
        out.add(cov_fused=c)
    return out.get("cov_fused", (3, 3))


def _reblocked(blocks: Iterator[Array], n: int) -> Iterator[Array]:
    """The ``n`` rows of ``blocks`` again, in the blocks of :func:`row_blocks` ``(n)``."""
    held: list[Array] = []
    count = 0
    for a, b in row_blocks(n):
        while count < b - a:
            held.append(next(blocks))
            count += len(held[-1])
        rows = np.concatenate(held)
        yield rows[: b - a]
        held, count = [rows[b - a :]], len(rows) - (b - a)


def _to_local(cov_world: Array, poses: Array) -> Array:
    """World-frame pose covariances in each pose's own (GTSAM tangent) coordinates."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    R = np.zeros((len(poses), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, s, -s, c, 1.0
    return np.asarray(R @ cov_world @ np.transpose(R, (0, 2, 1)))


def _integrate_vis(start: Array, steps: Steps, counts: Counter[str], out: SpoolColumns) -> Array:
    """Visiodometry alone: integrate robot motions; an invalid step repeats the previous
    valid motion (constant velocity), counted as bridged."""
    path = _Path(start)
    for a, b in row_blocks(len(steps)):
        valid = read_rows(steps.valid, a, b)
        motion = path.repeat_valid(read_rows(steps.robot_motion, a, b), valid)
        if not valid.all():
            counts["vis steps bridged"] += int(np.count_nonzero(~valid))
        out.add(poses_vis=path.add(motion))
    if len(steps) == 0:
        out.add(poses_vis=path.add(np.zeros((0, 3))))
    return out.get("poses_vis", (3,))


def _integrate_wheels(start: Array, wheel_motion: Array, out: SpoolColumns) -> Array:
    path = _Path(start)
    for a, b in row_blocks(len(wheel_motion)):
        m = read_rows(wheel_motion, a, b)
        out.add(poses_wheels=path.add(np.where(np.isfinite(m), m, 0.0)))
    if len(wheel_motion) == 0:
        out.add(poses_wheels=path.add(np.zeros((0, 3))))
    return out.get("poses_wheels", (3,))


def _rebase(start: Array, poses: Array, out: SpoolColumns) -> Array:
    """Poses that start at the origin, carried to start at ``start``."""
    first = read_rows(poses, 0, 1)
    for a, b in row_blocks(len(poses)):
        rel = se2.between(first, read_rows(poses, a, b))
        out.add(poses_fused=se2.compose(np.broadcast_to(start, rel.shape), rel))
    return out.get("poses_fused", (3,))


def _truth_at(gt: PoseSeries | None, stamps_ns: IntArray, out: SpoolColumns) -> Array | None:
    if gt is None or len(gt) < 2:
        return None
    for a, b in row_blocks(len(stamps_ns)):
        t = np.clip(read_rows(stamps_ns, a, b), gt.stamps_ns[0], gt.stamps_ns[-1])
        out.add(truth=gt.at(t))
    return out.get("truth", (3,))
