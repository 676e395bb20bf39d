"""The streaming pipeline: recording -> shifts -> motion steps -> fusion -> results.

One pass over the recording: frame sets are decoded, tracked and released one at a time
(the two cameras' trackers run in two threads); the per-step results (a few numbers per
step) are collected in blocks, solved for the V-frame motion in a vectorised batch
(:func:`visiodometry.motion.solve_vis_motion_batch`, the midpoint model), carried to the
robot frame through ``T_robot_vis`` (paper eq. 5) and handed to the fusion layer
(:class:`fusion.fuse.Fuser`: wheel odometry, slip detection, iSAM2). Memory stays flat
however long the run: no frame outlives its step.

Three trajectories come out, all starting at the same pose (the ground truth's first pose
when the recording has one, else the origin):

* ``vis``: visiodometry alone, the paper's method (improved): robot motions integrated with
  ``p' = p * M`` (paper eq. 5);
* ``wheels``: wheel odometry alone (exact arcs from the calibrated wheels);
* ``fused``: the smoother's estimate from both.
"""

from __future__ import annotations

import math
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from calibration import se2
from calibration.errors import InputError
from calibration.rig import Rig
from datasets.model import FrameSet, PoseSeries
from datasets.recording import Recording, RecordingSummary
from fusion.fuse import Fuser, FusionResult
from fusion.metrics import TrajectoryMetrics, trajectory_metrics
from fusion.steps import MotionSteps
from visiodometry.motion import robot_motion_batch, solve_vis_motion_batch
from visiodometry.shifts import ShiftEstimate, ShiftTracker

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

METHODS = ("vis", "wheels", "fused")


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
        shift is wrong.
    fuse
        Run the fusion layer (needs wheel data); ``False`` for visiodometry alone.
    mode
        ``fixed_lag`` (bounded memory, any length) or ``full`` (the whole graph; needed for
        absolute factors such as a surveyed end pose).
    threads
        Shift trackers run in this many threads (one per camera at most).
    block_steps
        Steps solved and fused together (vectorised); memory is bounded by it.
    progress
        Progress bar on stderr.
    """

    max_speed_m_s: float = 0.6
    rigidity_sigma: float = 6.0
    fuse: bool = True
    mode: str = "fixed_lag"
    threads: int = 2
    block_steps: int = 128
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
        if self.mode not in ("fixed_lag", "full"):
            raise InputError(f"mode: expected 'fixed_lag' or 'full', got {self.mode!r}")
        if self.threads < 1 or self.block_steps < 1:
            raise InputError("threads and block_steps must be at least 1")


@dataclass
class Steps:
    """Per-step results of the visiodometry front end (``n`` steps, ``n + 1`` stamps).

    Step ``k`` goes from ``stamps_ns[k]`` to ``stamps_ns[k + 1]``. Shift arrays have a camera
    axis in the rig's camera order. ``robot_motion``/``robot_cov`` are NaN where
    ``valid`` is False; ``reason`` says why.
    """

    stamps_ns: IntArray
    shift_px: Array  # (n, c, 2)
    shift_cov_px2: Array  # (n, c, 2, 2)
    shift_valid: BoolArray  # (n, c)
    quality: Array  # (n, c)
    vis_motion: Array  # (n, 3) V frame
    robot_motion: Array  # (n, 3)
    robot_cov: Array  # (n, 3, 3)
    rigidity_residual_m: Array  # (n,)
    rigidity_std_m: Array  # (n,)
    valid: BoolArray  # (n,)
    reason: list[str]
    skipped_frames: IntArray  # (n,) camera periods missing inside the step

    def __len__(self) -> int:
        return int(self.valid.size)


@dataclass
class PipelineResult:
    """Everything one run of :func:`run_pipeline` produced."""

    rig: Rig
    steps: Steps
    poses: dict[str, Array]  # method -> (n + 1, 3)
    covariances: dict[str, Array]  # method -> (n + 1, 3, 3) (fused only)
    truth: Array | None  # (n + 1, 3) ground truth at the pose stamps
    fusion: FusionResult | None
    counts: dict[str, int]
    timings_s: dict[str, float] = field(default_factory=dict)

    @property
    def stamps_ns(self) -> IntArray:
        return self.steps.stamps_ns

    def metrics(self) -> dict[str, TrajectoryMetrics]:
        """Metrics of each trajectory against the ground truth (empty without it)."""
        if self.truth is None:
            return {}
        return {
            name: trajectory_metrics(poses, self.truth, covariances=self.covariances.get(name))
            for name, poses in self.poses.items()
        }


class _Columns:
    """Per-step rows collected in blocks and concatenated at the end."""

    def __init__(self) -> None:
        self.parts: dict[str, list[npt.NDArray[Any]]] = {}

    def add(self, **cols: npt.NDArray[Any]) -> None:
        for key, value in cols.items():
            self.parts.setdefault(key, []).append(value)

    def get(self, key: str, tail: tuple[int, ...], dtype: Any = float) -> npt.NDArray[Any]:
        parts = self.parts.get(key)
        if not parts:
            return np.zeros((0, *tail), dtype=dtype)
        return np.concatenate(parts).astype(dtype, copy=False)


def max_shift_px(rig: Rig, frame_period_s: float, max_speed_m_s: float) -> float:
    """The shift search bound for a speed: metres per frame over the coarsest scale, capped
    at 40% of the smallest image side (phase correlation needs overlap)."""
    scales = [float(np.sqrt(abs(np.linalg.det(c.pixel_to_ground)))) for c in rig.cameras]
    side = min(min(c.width_px, c.height_px) for c in rig.cameras)
    bound = max_speed_m_s * frame_period_s / min(scales)
    return float(min(max(bound, 4.0), 0.4 * side))


def _track_sets(
    sets: Iterator[FrameSet], trackers: list[ShiftTracker], threads: int
) -> Iterator[tuple[FrameSet, list[ShiftEstimate | None]]]:
    """Push every set's frames into the cameras' trackers (in parallel threads)."""
    if threads > 1 and len(trackers) > 1:
        with ThreadPoolExecutor(max_workers=min(threads, len(trackers))) as pool:
            for fs in sets:
                yield fs, list(pool.map(ShiftTracker.push, trackers, fs.frames))
    else:
        for fs in sets:
            yield fs, [t.push(f) for t, f in zip(trackers, fs.frames)]


def run_pipeline(
    recording: Recording,
    rig: Rig,
    *,
    options: PipelineOptions | None = None,
    absolute: Callable[[Fuser], None] | None = None,
) -> PipelineResult:
    """Process a recording end to end (module docstring).

    Parameters
    ----------
    recording
        An open :class:`datasets.recording.Recording` with two or more cameras.
    rig
        The calibrated rig; its camera names must match the recording's cameras.
    options
        :class:`PipelineOptions`.
    absolute
        Called with the :class:`fusion.fuse.Fuser` after the last step, to add absolute
        factors (a surveyed end pose, a return-to-start constraint); needs ``mode="full"``.
    """
    opts = options or PipelineOptions()
    t_start = time.perf_counter()
    names = [c.name for c in rig.cameras]
    if len(names) < 2:
        raise InputError("rig: visiodometry needs two or more cameras to measure rotation")
    missing = [n for n in names if n not in recording.camera_names]
    if missing:
        raise InputError(
            f"{recording.path}: no camera stream for rig camera(s) {missing}; the recording "
            f"has {list(recording.camera_names)} (rename the cameras in the rig file or "
            "choose the camera topics)"
        )
    order = [list(recording.camera_names).index(n) for n in names]
    summary = recording.summary()
    period_s = _frame_period_s(summary, recording.camera_topics[names[0]])
    bound = max_shift_px(rig, period_s, opts.max_speed_m_s)
    trackers = [ShiftTracker(max_shift_px=bound) for _ in names]

    wheels = recording.wheels if opts.fuse else None
    fuser: Fuser | None = None
    if wheels is not None and len(wheels) > 0:
        left, right = wheels.angles(rig.wheels)
        fuser = Fuser(rig.wheels, mode=opts.mode, progress=False)
        fuser.add_wheel_samples(wheels.stamps_ns, left, right)
    elif opts.fuse:
        print(
            f"visiodometry: {recording.path}: no wheel data; visiodometry alone",
            file=sys.stderr,
        )

    cols = _Columns()
    reasons: list[str] = []
    stamps: list[int] = []
    pending: list[tuple[int, int, list[ShiftEstimate | None], int]] = []
    counts: Counter[str] = Counter()

    def flush() -> None:
        if not pending:
            return
        _solve_block(rig, pending, opts, cols, reasons, fuser, counts)
        pending.clear()

    bar = _progress(opts.progress, summary.frame_sets)
    prev: int | None = None
    try:
        for fs, ests in _track_sets(_reordered(recording, order), trackers, opts.threads):
            counts["frame sets"] += 1
            if bar is not None:
                bar.update(1)
            if prev is None:
                prev = fs.stamp_ns
                stamps.append(prev)
                continue
            pending.append((prev, fs.stamp_ns, ests, fs.skipped))
            stamps.append(fs.stamp_ns)
            prev = fs.stamp_ns
            if len(pending) >= opts.block_steps:
                flush()
        flush()
    finally:
        if bar is not None:
            bar.close()
    t_tracked = time.perf_counter()
    if len(stamps) < 2:
        raise InputError(
            f"{recording.path}: {len(stamps)} synchronised frame set(s); at least two are "
            "needed for one motion step"
        )
    steps = Steps(
        stamps_ns=np.asarray(stamps, dtype=np.int64),
        shift_px=cols.get("shift_px", (len(names), 2)),
        shift_cov_px2=cols.get("shift_cov_px2", (len(names), 2, 2)),
        shift_valid=cols.get("shift_valid", (len(names),), bool),
        quality=cols.get("quality", (len(names),)),
        vis_motion=cols.get("vis_motion", (3,)),
        robot_motion=cols.get("robot_motion", (3,)),
        robot_cov=cols.get("robot_cov", (3, 3)),
        rigidity_residual_m=cols.get("rigidity_residual_m", ()),
        rigidity_std_m=cols.get("rigidity_std_m", ()),
        valid=cols.get("valid", (), bool),
        reason=reasons,
        skipped_frames=cols.get("skipped", (), np.int64),
    )

    truth = _truth_at(recording.ground_truth, steps.stamps_ns)
    start = truth[0] if truth is not None else np.zeros(3)
    poses: dict[str, Array] = {"vis": _integrate_vis(start, steps, counts)}
    covs: dict[str, Array] = {}
    fused: FusionResult | None = None
    if fuser is not None:
        if absolute is not None:
            absolute(fuser)
        fused = fuser.result()
        poses["wheels"] = _integrate_wheels(start, fused.wheel_motion)
        poses["fused"] = _rebase(start, fused.trajectory.poses)
        if fused.trajectory.cov is not None:
            covs["fused"] = fused.trajectory.cov
        if len(poses["fused"]) != len(steps.stamps_ns):
            raise InputError(
                "fusion produced a different number of poses than steps; "
                f"{len(poses['fused'])} vs {len(steps.stamps_ns)}"
            )
    t_end = time.perf_counter()
    return PipelineResult(
        rig=rig,
        steps=steps,
        poses=poses,
        covariances=covs,
        truth=truth,
        fusion=fused,
        counts=dict(counts),
        timings_s={"tracking": t_tracked - t_start, "total": t_end - t_start},
    )


def _reordered(recording: Recording, order: list[int]) -> Iterator[FrameSet]:
    """Frame sets with the frames in the rig's camera order."""
    identity = order == list(range(len(order)))
    for fs in recording.frame_sets():
        if identity:
            yield fs
        else:
            yield FrameSet(
                index=fs.index,
                stamp_ns=fs.stamp_ns,
                cameras=tuple(fs.cameras[i] for i in order),
                stamps_ns=tuple(fs.stamps_ns[i] for i in order),
                frames=tuple(fs.frames[i] for i in order),
                wheels=fs.wheels,
                skipped=fs.skipped,
            )


def _solve_block(
    rig: Rig,
    pending: list[tuple[int, int, list[ShiftEstimate | None], int]],
    opts: PipelineOptions,
    cols: _Columns,
    reasons: list[str],
    fuser: Fuser | None,
    counts: Counter[str],
) -> None:
    n, nc = len(pending), len(rig.cameras)
    shift = np.full((n, nc, 2), np.nan)
    cov = np.tile(np.eye(2), (n, nc, 1, 1))
    valid = np.zeros((n, nc), dtype=bool)
    point = np.zeros((n, nc, 2))
    quality = np.full((n, nc), np.nan)
    cam_reason: list[str] = [""] * n
    for k, (_, _, ests, _) in enumerate(pending):
        for c, est in enumerate(ests):
            if est is None:
                continue
            quality[k, c] = est.quality
            if est.valid:
                shift[k, c], cov[k, c], valid[k, c], point[k, c] = (
                    est.shift_px,
                    est.cov_px2,
                    True,
                    est.point_px,
                )
            elif not cam_reason[k]:
                cam_reason[k] = f"{rig.cameras[c].name}: {est.reason}"
    batch = solve_vis_motion_batch(rig, shift, cov, valid=valid, points_px=point)
    motion, mcov = robot_motion_batch(rig, batch)
    ok = batch.valid.copy()
    rig_res = batch.rigidity_residual_m
    rig_std = batch.rigidity_std_m
    bad_rigid = ok & np.isfinite(rig_res) & (np.abs(rig_res) > opts.rigidity_sigma * rig_std)
    why = []
    for k in range(n):
        if bad_rigid[k]:
            ok[k] = False
            why.append(
                f"rigidity: camera points moved {abs(rig_res[k]) * 1e6:.1f} um apart "
                f"({abs(rig_res[k]) / rig_std[k]:.0f} sigma)"
            )
        elif not ok[k]:
            why.append(cam_reason[k] or batch.reason[k] or "not solvable")
        else:
            why.append("")
    for r in why:
        if r:
            counts["invalid steps"] += 1
            counts["invalid: " + r.split(":")[0]] += 1
    motion = np.where(ok[:, None], motion, np.nan)
    mcov = np.where(ok[:, None, None], mcov, np.nan)
    starts = np.array([p[0] for p in pending], dtype=np.int64)
    ends = np.array([p[1] for p in pending], dtype=np.int64)
    cols.add(
        shift_px=shift,
        shift_cov_px2=cov,
        shift_valid=valid,
        quality=quality,
        vis_motion=np.where(ok[:, None], batch.motion, np.nan),
        robot_motion=motion,
        robot_cov=mcov,
        rigidity_residual_m=rig_res,
        rigidity_std_m=rig_std,
        valid=ok,
        skipped=np.array([p[3] for p in pending], dtype=np.int64),
    )
    reasons.extend(why)
    if fuser is not None:
        safe_cov = np.where(ok[:, None, None], mcov, np.eye(3))
        safe_motion = np.where(ok[:, None], motion, 0.0)
        fuser.add_steps(MotionSteps(starts, ends, safe_motion, safe_cov, ok))


def _integrate_vis(start: Array, steps: Steps, counts: Counter[str]) -> Array:
    """Visiodometry alone: integrate robot motions; an invalid step repeats the previous
    valid motion (constant velocity), counted as bridged."""
    motion = steps.robot_motion.copy()
    last = np.zeros(3)
    for k in range(len(motion)):
        if steps.valid[k]:
            last = motion[k]
        else:
            motion[k] = last
            counts["vis steps bridged"] += 1
    return se2.accumulate(start, motion)


def _integrate_wheels(start: Array, wheel_motion: Array) -> Array:
    m = np.where(np.isfinite(wheel_motion), wheel_motion, 0.0)
    return se2.accumulate(start, m)


def _rebase(start: Array, poses: Array) -> Array:
    """Poses that start at the origin, carried to start at ``start``."""
    rel = se2.between(poses[:1], poses)
    return se2.compose(np.broadcast_to(start, rel.shape), rel)


def _truth_at(gt: PoseSeries | None, stamps_ns: IntArray) -> Array | None:
    if gt is None or len(gt) < 2:
        return None
    t = np.clip(stamps_ns, gt.stamps_ns[0], gt.stamps_ns[-1])
    return gt.at(t)


def _frame_period_s(summary: RecordingSummary, topic: str) -> float:
    for t in summary.topics:
        if t.topic == topic and t.stamps.rate_hz:
            return 1.0 / float(t.stamps.rate_hz)
    return 0.04


def _progress(enabled: bool, total: int | None) -> Any:
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc="frames", unit="set", file=sys.stderr, mininterval=0.5)
