"""The step solve: a block of frame sets' shift estimates to motion steps (V frame, robot
frame), the rigidity check, the one-camera steps, and the steps handed to the fusion."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from visiodometry.app.pipeline.estimates import _Estimates
from visiodometry.app.pipeline.options import PipelineOptions
from visiodometry.core.rig import Rig
from visiodometry.core.spool import SpoolColumns, SpoolStrings
from visiodometry.fusion.steps import MotionSteps
from visiodometry.vision.motion import (
    robot_motion_batch,
    solve_one_camera_batch,
    solve_vis_motion_batch,
)
from visiodometry.vision.shifts import FROZEN

if TYPE_CHECKING:  # visiodometry.fusion.fuse imports gtsam: loaded once the trackers are running
    from visiodometry.fusion.fuse import Fuser

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


def _solve_steps(
    rig: Rig,
    est: _Estimates,
    k0: int,
    k1: int,
    stamps: IntArray,
    skipped: IntArray,
    opts: PipelineOptions,
    cols: SpoolColumns,
    reasons: SpoolStrings,
    fuser: Fuser | None,
    counts: Counter[str],
) -> None:
    """Steps ``k0 .. k1 - 1`` (step k: from set k to set k + 1), vectorised; their rows go
    to ``cols`` and ``reasons``."""
    sl = est.rows(k0 + 1, k1 + 1)  # the estimate of step k is stored with its end set k + 1
    shift, cov, valid, point = est.shift_px[sl], est.cov_px2[sl], est.valid[sl], est.point_px[sl]
    batch = solve_vis_motion_batch(rig, shift, cov, valid=valid, points_px=point)
    motion, mcov = robot_motion_batch(rig, batch)
    ok = batch.valid.copy()
    rig_res = batch.rigidity_residual_m
    # Calibration errors of the cameras' scales leave a residual proportional to the motion.
    metric = np.stack([cam.shift_to_metric(shift[:, c]) for c, cam in enumerate(rig.cameras)], 1)
    norms = np.linalg.norm(metric, axis=2)
    seen = np.isfinite(norms)
    motion_m = np.where(seen, norms, 0.0).sum(axis=1) / np.maximum(seen.sum(axis=1), 1)
    rig_std = np.hypot(batch.rigidity_std_m, opts.rigidity_rel * motion_m)
    bad_rigid = ok & np.isfinite(rig_res) & (np.abs(rig_res) > opts.rigidity_sigma * rig_std)
    names = [c.name for c in rig.cameras]
    n = k1 - k0
    why, frozen = _step_reasons(names, est, k0, ok, bad_rigid, rig_res, rig_std, batch.reason)
    for r in why:
        if r:
            counts["invalid steps"] += 1
            counts["invalid: " + r.split(":")[0]] += 1
    motion = np.where(ok[:, None], motion, np.nan)
    mcov = np.where(ok[:, None, None], mcov, np.nan)
    # what the fusion gets: the steps solved, and one-camera steps where only one camera
    # has a valid shift and the wheels give the rotation
    fuse_ok = ok.copy()
    fuse_motion = np.where(ok[:, None], motion, 0.0)
    fuse_cov = np.where(ok[:, None, None], mcov, np.eye(3))
    one_camera = np.zeros(n, dtype=bool)
    if fuser is not None and opts.one_camera_steps:
        single = ~ok & ~bad_rigid & (valid.sum(axis=1) == 1)
        fused = _one_camera_steps(rig, fuser, single, shift, cov, valid, point, stamps, k0)
        if fused is not None:
            use, m1, c1 = fused
            fuse_motion[use], fuse_cov[use] = m1, c1
            fuse_ok[use] = one_camera[use] = True
            counts["one-camera steps fused"] += int(use.size)
    cols.add(
        shift_px=shift,
        shift_cov_px2=cov,
        shift_valid=valid,
        shift_point_px=point,
        quality=est.quality[sl],
        vis_motion=np.where(ok[:, None], batch.motion, np.nan),
        vis_cov=np.where(ok[:, None, None], batch.cov, np.nan),
        robot_motion=motion,
        robot_cov=mcov,
        rigidity_residual_m=rig_res,
        rigidity_std_m=rig_std,
        valid=ok,
        skipped=np.asarray(skipped[k0 + 1 : k1 + 1], dtype=np.int64),
        one_camera=one_camera,
    )
    reasons.add(why)
    if fuser is not None:
        problem = tuple(
            f"{FROZEN}: " + ", ".join(names[c] for c in np.flatnonzero(frozen[j]))
            if frozen[j].any()
            else "camera frames missing"
            if skipped[k0 + 1 + j]
            else ""
            for j in range(n)
        )
        fuser.add_steps(
            MotionSteps(
                stamps[k0:k1], stamps[k0 + 1 : k1 + 1], fuse_motion, fuse_cov, fuse_ok, problem
            )
        )


def _step_reasons(
    names: list[str],
    est: _Estimates,
    k0: int,
    ok: BoolArray,
    bad_rigid: BoolArray,
    rig_res: Array,
    rig_std: Array,
    solve_reason: Sequence[str],
) -> tuple[list[str], BoolArray]:
    """Why each step of a block from step ``k0`` is invalid (empty where valid), and which
    cameras were frozen in it (``(n, cameras)``); a step that fails the rigidity check is
    made invalid in ``ok``."""
    n = len(ok)
    frozen = np.zeros((n, len(names)), dtype=bool)
    why = []
    for j in range(n):
        cam_reasons = {
            c: est.reasons[(k0 + j + 1, c)]
            for c in range(len(names))
            if (k0 + j + 1, c) in est.reasons
        }
        for c, r in cam_reasons.items():
            frozen[j, c] = r.startswith(FROZEN)
        if bad_rigid[j]:
            ok[j] = False
            why.append(
                f"rigidity: camera points moved {abs(rig_res[j]) * 1e6:.1f} um apart "
                f"({abs(rig_res[j]) / rig_std[j]:.0f} sigma)"
            )
        elif not ok[j] and frozen[j].any():
            which = ", ".join(names[c] for c in np.flatnonzero(frozen[j]))
            detail = cam_reasons[int(np.flatnonzero(frozen[j])[0])][len(FROZEN) + 2 :]
            why.append(f"{FROZEN}: {which} ({detail})")
        elif not ok[j]:
            cams = [f"{names[c]}: {r}" for c, r in sorted(cam_reasons.items())]
            why.append(cams[0] if cams else solve_reason[j] or "not solvable")
        else:
            why.append("")
    return why, frozen


def _one_camera_steps(
    rig: Rig,
    fuser: Fuser,
    single: BoolArray,
    shift: Array,
    cov: Array,
    valid: BoolArray,
    point: Array,
    stamps: IntArray,
    k0: int,
) -> tuple[IntArray, Array, Array] | None:
    """One-camera steps (:attr:`PipelineOptions.one_camera_steps`) for the steps of a block
    from step ``k0`` where only one camera has a valid shift (``single``) and the wheels
    have data: ``(steps, robot motions, covariances)``, ``None`` where there are none."""
    if not single.any():
        return None
    js = np.flatnonzero(single)
    wheel = fuser.odometry.steps(stamps[k0 + js], stamps[k0 + js + 1])
    js = js[wheel.has_data]
    if not js.size:
        return None
    cam = np.argmax(valid[js], axis=1)
    one = solve_one_camera_batch(
        rig,
        cam,
        shift[js, cam],
        cov[js, cam],
        wheel.motion[wheel.has_data, 2],
        points_px=point[js, cam],
    )
    m1, c1 = robot_motion_batch(rig, one)
    return js[one.valid], m1[one.valid], c1[one.valid]
