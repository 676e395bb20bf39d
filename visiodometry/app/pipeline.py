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
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import sys
import threading
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from visiodometry.core import se2
from visiodometry.core.atomic import signals_held
from visiodometry.core.errors import (
    ConfigError,
    InputError,
    VisiodometryError,
    WorkerError,
    option_name,
)
from visiodometry.core.rig import Rig, perturbed
from visiodometry.core.spool import Spool, SpoolColumns, SpoolStrings, read_rows, row_blocks
from visiodometry.datasets.errors import DataError
from visiodometry.datasets.model import Frame, PoseSeries
from visiodometry.datasets.recording import FramePlan, Recording, RecordingSummary
from visiodometry.fusion.metrics import TrajectoryMetrics, nees, trajectory_metrics
from visiodometry.fusion.stats import chi2_isf
from visiodometry.fusion.steps import MotionSteps
from visiodometry.vision.motion import (
    robot_motion_batch,
    solve_one_camera_batch,
    solve_vis_motion_batch,
)
from visiodometry.vision.shifts import FROZEN, WINDOWS, ShiftBatch, ShiftBatcher, ShiftTracker

if TYPE_CHECKING:  # visiodometry.fusion.fuse imports gtsam: loaded once the trackers are running
    from visiodometry.fusion.fuse import Fuser, FusionResult

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

#: The trajectories a run produces: visiodometry alone, wheel odometry alone, fused.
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
    mode: str = "fixed_lag"
    threads: int = 2
    windows: str = "aligned"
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
        if self.mode not in ("fixed_lag", "full"):
            raise InputError(f"mode: expected 'fixed_lag' or 'full', got {self.mode!r}")
        if self.windows not in WINDOWS:
            raise InputError(
                f"{option_name('windows')}: expected 'aligned' or 'fixed', got {self.windows!r}"
            )
        if self.threads < 1:
            raise InputError(
                f"{option_name('threads')}: expected at least 1 process, got {self.threads}"
            )
        if self.block_steps < 1:
            raise InputError(f"block_steps: expected at least 1 step, got {self.block_steps}")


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


def max_shift_px(rig: Rig, frame_period_s: float, max_speed_m_s: float) -> float:
    """The shift search bound for a speed: metres per frame over the coarsest scale, capped
    at 40% of the smallest image side (phase correlation needs overlap)."""
    scales = [float(np.sqrt(abs(np.linalg.det(c.pixel_to_ground)))) for c in rig.cameras]
    side = min(min(c.width_px, c.height_px) for c in rig.cameras)
    bound = max_speed_m_s * frame_period_s / min(scales)
    return float(min(max(bound, 4.0), 0.4 * side))


class _Estimates:
    """Shift estimates of every camera (a few numbers per set, never frames) for the frame
    sets not yet solved: rows from set ``first`` on, grown as estimates arrive and dropped
    once their steps are solved (:meth:`drop_before`). So it holds the sets between the
    slowest camera and the fastest (at most :data:`_AHEAD_SETS`, see :class:`_Workers`)
    and the block being solved, however long the run."""

    def __init__(self, n_cameras: int) -> None:
        self.n_cameras = n_cameras
        self.first = 0
        self.reasons: dict[tuple[int, int], str] = {}  # (set, camera): why invalid
        self.filled = np.zeros(n_cameras, dtype=np.int64)  # sets done, per camera
        self._fresh(256)

    def _fresh(self, rows: int) -> None:
        nc = self.n_cameras
        self.shift_px = np.full((rows, nc, 2), np.nan)
        self.cov_px2 = np.tile(np.eye(2), (rows, nc, 1, 1))
        self.valid = np.zeros((rows, nc), dtype=bool)
        self.quality = np.full((rows, nc), np.nan)
        self.point_px = np.zeros((rows, nc, 2))

    def _arrays(self) -> tuple[npt.NDArray[Any], ...]:
        return self.shift_px, self.cov_px2, self.valid, self.quality, self.point_px

    def _move(self, first: int, rows: int) -> None:
        """Hold rows from set ``first`` on in arrays of ``rows`` rows."""
        old, held = self._arrays(), int(self.filled.max()) - first
        self._fresh(rows)
        if held > 0:
            for new, a in zip(self._arrays(), old):
                new[:held] = a[first - self.first : first - self.first + held]
        self.first = first

    def rows(self, k0: int, k1: int) -> slice:
        """Where sets ``k0 .. k1 - 1`` are held."""
        return slice(k0 - self.first, k1 - self.first)

    def put(self, c: int, batch: ShiftBatch) -> None:
        """Store camera ``c``'s estimates of ``batch`` (rows by its frame-set index)."""
        k = batch.index
        if not len(k):
            return
        end = int(k[-1]) + 1
        if end - self.first > self.shift_px.shape[0]:
            self._move(self.first, 2 * (end - self.first))
        i = k - self.first
        self.shift_px[i, c] = batch.shift_px
        self.cov_px2[i, c] = batch.cov_px2
        self.valid[i, c] = batch.valid
        self.quality[i, c] = batch.quality
        self.point_px[i, c] = batch.point_px
        for j, r in batch.reasons.items():
            self.reasons[(j, c)] = r
        self.filled[c] = max(int(self.filled[c]), end)

    def drop_before(self, k: int) -> None:
        """Sets before ``k`` are no longer needed (moved out in bulk: O(1) per set)."""
        if k - self.first >= self.shift_px.shape[0] // 2:
            self._move(k, self.shift_px.shape[0])
            self.reasons = {key: r for key, r in self.reasons.items() if key[0] >= k}


#: How many sets a camera's tracker may run ahead of the slowest one before its estimates
#: are left in its pipe (it then waits): the bound of :class:`_Estimates`.
_AHEAD_SETS = 1024


def _camera_worker(
    path: str,
    camera_topics: dict[str, str],
    plan: FramePlan,
    camera: str,
    tracker: dict[str, Any],
    conn: Any,
    batch: int,
    parent_pid: int,
    inherited_fds: tuple[int, ...] = (),
) -> None:
    """Track one camera's frames of every set in a process of its own; send estimates.

    ``inherited_fds``: the parent's ends of the trackers' pipes, which a forked child holds
    too; closed here, so that a write to a pipe whose reader died fails instead of blocking.
    """
    _die_with_parent(parent_pid)
    for fd in inherited_fds:
        with contextlib.suppress(OSError):
            os.close(fd)
    try:
        from visiodometry.datasets import open_recording

        # (No cv2.setNumThreads here: in a child forked while OpenCV's thread pool is up, it
        # waits forever for the pool's threads, which the child does not have.)
        with open_recording(path, camera_topics=camera_topics) as rec:
            frames = ((k, frame) for k, _, frame in rec.set_frames(camera, plan=plan))
            for block in ShiftTracker(**tracker).track(frames, block=batch):
                conn.send(("data", block))
            conn.send(("done", None))
    except (BrokenPipeError, ConnectionResetError):
        return  # the run has ended (or ended this tracker's pipe): nobody to tell
    except VisiodometryError as err:
        _send_quietly(conn, ("error", type(err).__name__, str(err)))
    except BaseException:
        _send_quietly(conn, ("bug", traceback.format_exc()))
    finally:
        conn.close()


def _send_quietly(conn: Any, msg: tuple[Any, ...]) -> None:
    with contextlib.suppress(OSError):
        conn.send(msg)


def _die_with_parent(parent_pid: int) -> None:
    """Make this tracker end when the process that started it ends, however that ends.

    On Linux the kernel sends SIGKILL when the parent dies (``prctl(PR_SET_PDEATHSIG)``;
    strictly, when the thread that forked this process ends, and the trackers are started
    and closed by the same call); a parent that died before the call is seen by its pid.
    Elsewhere a watchdog thread polls the parent's pid. Ctrl-C reaches the whole process
    group: the tracker leaves it to the parent, which ends the run and this process.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_pdeathsig = 1
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(pr_set_pdeathsig, int(signal.SIGKILL), 0, 0, 0) == 0:
            if os.getppid() != parent_pid:
                os._exit(1)
            return

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watchdog", daemon=True).start()


def _raise_from_worker(msg: tuple[Any, ...], camera: str) -> None:
    if msg[0] == "error":
        classes: dict[str, type[VisiodometryError]] = {
            c.__name__: c for c in (DataError, InputError, ConfigError)
        }
        raise classes.get(msg[1], InputError)(msg[2])
    raise RuntimeError(f"shift tracking of camera {camera!r} failed:\n{msg[1]}")


class _Workers:
    """Processes tracking one camera each; their estimates go into ``est``.

    The trackers die with this process, however it ends (:func:`_die_with_parent`), and
    :meth:`close` ends those still running when the run stops early. A tracker that ends
    before sending all its estimates (killed, out of memory) is a
    :class:`visiodometry.core.errors.WorkerError` naming its camera. The estimates of a tracker
    more than :data:`_AHEAD_SETS` sets ahead of the slowest camera are left in its pipe
    until that one catches up (the tracker waits once the pipe is full), so that the sets
    waiting for the other cameras stay few.
    """

    def __init__(
        self,
        recording: Recording,
        plan: FramePlan,
        names: list[str],
        tracker: dict[str, Any],
        count: int,
        batch: int,
    ) -> None:
        import multiprocessing as mp

        fork = "fork" in mp.get_all_start_methods()
        ctx: Any = mp.get_context("fork" if fork else "spawn")
        topics = {n: recording.camera_topics[n] for n in names}
        self.procs: list[tuple[Any, Any, int, str]] = []
        self.open: set[int] = set()
        try:
            for c in range(len(names) - count, len(names)):  # the last ``count`` cameras
                parent, child = ctx.Pipe(duplex=False)
                ours = (*[p.fileno() for _, p, _, _ in self.procs], parent.fileno())
                proc = ctx.Process(
                    target=_camera_worker,
                    args=(str(recording.path), topics, plan, names[c], tracker, child, batch),
                    kwargs={"parent_pid": os.getpid(), "inherited_fds": ours if fork else ()},
                    daemon=True,
                )
                # a signal's exception raised in the parent's at-fork hooks would be lost
                with signals_held():
                    proc.start()
                child.close()
                self.procs.append((proc, parent, c, names[c]))
                self.open.add(len(self.procs) - 1)
        except BaseException:
            self.close()
            raise

    def cameras(self) -> set[int]:
        return {c for _, _, c, _ in self.procs}

    def _behind(self, est: _Estimates) -> list[int]:
        """The open trackers not too far ahead of the slowest camera (all open ones if
        none is: a camera that ended early)."""
        slowest = int(est.filled.min())
        near = [i for i in self.open if est.filled[self.procs[i][2]] - slowest < _AHEAD_SETS]
        return near or sorted(self.open)

    def poll(self, est: _Estimates, *, block_once: bool = False) -> None:
        """Take what the trackers sent (those not too far ahead): with ``block_once`` at
        least one message (waiting for it), else what is there."""
        if block_once and self.open:
            from multiprocessing.connection import wait as wait_any

            conns = {self.procs[i][1]: i for i in self._behind(est)}
            for conn in wait_any(list(conns)):
                self._take(conns[conn], est)  # type: ignore[index]
        for i in sorted(self._behind(est)):
            while i in self.open and i in self._behind(est) and self.procs[i][1].poll():
                self._take(i, est)

    def _take(self, i: int, est: _Estimates) -> None:
        _, conn, c, name = self.procs[i]
        try:
            msg = conn.recv()
        except EOFError:
            raise self._stopped(i) from None
        if msg[0] == "data":
            est.put(c, msg[1])
        elif msg[0] == "done":
            self.open.discard(i)
        else:
            _raise_from_worker(msg, name)

    def _stopped(self, i: int) -> WorkerError:
        proc, _, _, name = self.procs[i]
        proc.join(timeout=2.0)
        code = proc.exitcode
        if code is None:
            how = "closed its pipe"
        elif code < 0:
            try:
                how = f"was killed by {signal.Signals(-code).name}"
            except ValueError:
                how = f"was killed by signal {-code}"
            if -code == signal.SIGKILL:
                how += " (out of memory, or killed by hand)"
        else:
            how = f"exited with status {code}"
        return WorkerError(
            f"shift tracking of camera {name!r} stopped before the end of the recording: its "
            f"process (pid {proc.pid}) {how}; run again, or with {option_name('threads')} 1 "
            "to track in one process"
        )

    def close(self) -> None:
        """End the trackers: wait for those that finished, stop those still running."""
        unfinished = bool(self.open)
        for proc, conn, _, _ in self.procs:
            conn.close()
            if unfinished and proc.is_alive():
                proc.terminate()
        for proc, _, _, _ in self.procs:
            # (a tracker stopped a moment after its fork may not handle SIGTERM yet)
            proc.join(timeout=1 if unfinished else 5)
            if proc.is_alive():
                proc.kill()
                proc.join()


def _track(
    recording: Recording,
    plan: FramePlan,
    names: list[str],
    tracker: dict[str, Any],
    opts: PipelineOptions,
    workers: _Workers | None,
) -> Iterator[_Estimates]:
    """Track every camera; yields the shared estimates each time more sets are complete.

    ``workers`` are the tracking processes the caller started (and closes). With
    ``opts.threads > 1`` the cameras are tracked in processes of their own, each
    reading only its own camera's frames (no frame crosses a process boundary), while this
    process solves and fuses what they send; with fewer processes than cameras, this
    process tracks the first cameras itself. Python threads would not help: the Python
    between the tracker's transforms and compiled kernels holds the interpreter lock
    (measured here: two threads ran at the speed of one).
    """
    est = _Estimates(len(names))
    remote = workers.cameras() if workers else set()
    local = [c for c in range(len(names)) if c not in remote]
    if not local:
        assert workers is not None
        while workers.open:
            workers.poll(est, block_once=True)
            yield est
        return
    trackers = {c: ShiftTracker(**tracker) for c in local}
    bufs = {c: ShiftBatcher() for c in local}
    if len(local) == 1:
        source: Iterator[tuple[int, list[Frame]]] = (
            (k, [f]) for k, _, f in recording.set_frames(names[local[0]], plan=plan)
        )
    else:
        source = _sets_in_rig_order(recording, plan, names, local)
    for k, frames in source:
        for c, frame in zip(local, frames):
            bufs[c].add(k, trackers[c].push(frame))
        if len(bufs[local[0]]) >= opts.block_steps:
            for c in local:
                est.put(c, bufs[c].take())
            if workers:
                workers.poll(est)
            yield est
            # this process's trackers wait for the others rather than hold ever more sets
            while workers and workers.open and _ahead(est, local) >= _AHEAD_SETS:
                workers.poll(est, block_once=True)
                yield est
    for c in local:
        est.put(c, bufs[c].take())
    yield est
    while workers and workers.open:
        workers.poll(est, block_once=True)
        yield est


def _ahead(est: _Estimates, cameras: list[int]) -> int:
    """How many sets the slowest of ``cameras`` is ahead of the slowest camera."""
    return int(est.filled[cameras].min() - est.filled.min())


def _sets_in_rig_order(
    recording: Recording, plan: FramePlan, names: list[str], cams: list[int]
) -> Iterator[tuple[int, list[Frame]]]:
    """Frame sets (index, frames of cameras ``cams`` in rig order) from one reader."""
    order = [list(recording.camera_names).index(names[c]) for c in cams]
    for fs in recording.frame_sets(plan=plan):
        yield fs.index, [fs.frames[i] for i in order]


def run_pipeline(
    recording: Recording,
    rig: Rig,
    *,
    options: PipelineOptions | None = None,
    absolute: Callable[[Fuser], None] | None = None,
    rig_source: str | None = None,
    spool_dir: str | os.PathLike[str] | None = None,
) -> PipelineResult:
    """Process a recording end to end (module docstring).

    Parameters
    ----------
    recording
        An open :class:`visiodometry.datasets.recording.Recording` with two or more cameras.
    rig
        The calibrated rig; its camera names must match the recording's cameras.
    options
        :class:`PipelineOptions`.
    absolute
        Called with the :class:`visiodometry.fusion.fuse.Fuser` after the last step, to add absolute
        factors (a surveyed end pose, a return-to-start constraint); needs ``mode="full"``.
    rig_source
        Where the rig came from, as messages say it (``"--rig rig.yaml"``, ``"stored in
        the recording"``): each camera's first frame must have the size the rig gives it
        (``width_px``, ``height_px``), else a :class:`visiodometry.datasets.errors.DataError` names
        the
        camera, the topic, both sizes and this.
    spool_dir
        Where the per-step results go: a :class:`visiodometry.core.spool.Spool` of its own is
        made in this folder (removed with the result); by default in the system's
        temporary folder. A command gives its output's temporary folder.
    """
    opts = options or PipelineOptions()
    t_start = time.perf_counter()
    names = [c.name for c in rig.cameras]
    if len(names) < 2:
        raise InputError(
            f"{option_name('rig')}: the rig has {len(names)} camera(s); visiodometry needs two "
            "or more to measure rotation"
        )
    missing = [n for n in names if n not in recording.camera_names]
    if missing:
        raise InputError(
            f"{recording.path}: no camera stream for rig camera(s) {missing}; the recording "
            f"has {list(recording.camera_names)} (rename the rig's cameras, or give their "
            f"topics with {option_name('camera_topics')})"
        )
    summary = recording.summary()
    # a ground-truth topic that cannot be chosen fails now, not after tracking the whole run
    _ = recording.ground_truth_topic
    warnings = _coverage_warnings(summary, names, opts)
    period_s = _frame_period_s(summary, recording.camera_topics[names[0]])
    bound = max_shift_px(rig, period_s, opts.max_speed_m_s)

    spool = Spool(spool_dir)
    cols = spool.columns("steps")
    reasons = spool.strings("steps_reason")
    counts: Counter[str] = Counter()
    plan = recording.frame_plan().expecting(
        {c.name: (c.width_px, c.height_px) for c in rig.cameras},
        f"the rig ({rig_source})" if rig_source else "the rig",
    )
    if len(plan) < 2:
        raise InputError(
            f"{recording.path}: {len(plan)} synchronised frame set(s); at least two are "
            "needed for one motion step"
        )
    stamps = plan.set_stamps
    skipped = plan.skipped()
    counts["frame sets"] = len(plan)
    if int(skipped.sum()):
        counts["frame periods skipped"] = int(skipped.sum())
    tracker = {"max_shift_px": bound, "windows": opts.windows}
    # The trackers start first (forked before fusion and GTSAM are loaded, which happens
    # here while they run).
    count = min(opts.threads, len(names)) if opts.threads > 1 else 0
    if count:
        # The compiled kernels load here, once, rather than in each tracking process.
        pass
    workers = _Workers(recording, plan, names, tracker, count, opts.block_steps) if count else None
    bar = None
    try:
        fuser = _fuser(recording, rig, opts, spool)
        bar = _progress(opts.progress, len(plan))
        solved = 0  # steps solved so far; step k ends at set k + 1
        last = len(plan) - 1
        for est in _track(recording, plan, names, tracker, opts, workers):
            ready = int(est.filled.min()) - 1
            if bar is not None:
                bar.update(max(ready + 1 - bar.n, 0))
            while ready - solved >= opts.block_steps or (ready == last and ready > solved):
                k1 = min(ready, solved + opts.block_steps)
                _solve_steps(
                    rig, est, solved, k1, stamps, skipped, opts, cols, reasons, fuser, counts
                )
                solved = k1
                est.drop_before(solved + 1)
    finally:
        if workers is not None:
            workers.close()
        if bar is not None:
            bar.close()
    t_tracked = time.perf_counter()
    nc = len(names)
    cols.add(stamps_ns=np.asarray(stamps, dtype=np.int64))
    steps = Steps(
        stamps_ns=cols.get("stamps_ns", (), np.int64),
        shift_px=cols.get("shift_px", (nc, 2)),
        shift_cov_px2=cols.get("shift_cov_px2", (nc, 2, 2)),
        shift_valid=cols.get("shift_valid", (nc,), bool),
        shift_point_px=cols.get("shift_point_px", (nc, 2)),
        quality=cols.get("quality", (nc,)),
        vis_motion=cols.get("vis_motion", (3,)),
        vis_cov=cols.get("vis_cov", (3, 3)),
        robot_motion=cols.get("robot_motion", (3,)),
        robot_cov=cols.get("robot_cov", (3, 3)),
        rigidity_residual_m=cols.get("rigidity_residual_m", ()),
        rigidity_std_m=cols.get("rigidity_std_m", ()),
        valid=cols.get("valid", (), bool),
        reason=reasons.get(),
        skipped_frames=cols.get("skipped", (), np.int64),
        one_camera=cols.get("one_camera", (), bool),
    )
    cols.close()
    reasons.close()
    if len(steps) != last:
        raise RuntimeError(f"pipeline: {len(steps)} steps for {len(plan)} frame sets")

    fused: FusionResult | None = None
    if fuser is not None:
        if absolute is not None:
            absolute(fuser)
        fused = fuser.result()
        if fused.start_skipped:
            # the run starts where it can: every trajectory from the first usable step
            steps = steps.since(fused.start_skipped)
            counts["steps before the start (no usable motion)"] = fused.start_skipped
        if fused.edge_steps:
            counts["steps before the first or after the last wheel reading"] = fused.edge_steps
        for stretch in fused.input_stretches:
            counts[f"steps with input problem: {stretch.problem}"] += stretch.steps
    # the trajectories and their covariances, a block of steps at a time into the spool
    out = spool.columns("trajectories")
    truth = _truth_at(recording.ground_truth, steps.stamps_ns, out)
    start = read_rows(truth, 0, 1)[0] if truth is not None else np.zeros(3)
    poses: dict[str, Array] = {"vis": _integrate_vis(start, steps, counts, out)}
    covs: dict[str, Array] = {}
    if fused is not None:
        poses["wheels"] = _integrate_wheels(start, fused.wheel_motion, out)
        poses["fused"] = _rebase(start, fused.trajectory.poses, out)
        if fused.trajectory.cov is not None:
            # Absolute factors (a surveyed end pose, a return to the start) pin the drift a
            # calibration error causes, which the propagation cannot know: left out then.
            propagate = opts.calibration_uncertainty and absolute is None
            calib = _calibration_covariance_blocks(rig, steps, start) if propagate else None
            covs["fused"] = _fused_covariances(fused.trajectory.cov, calib, poses["fused"], out)
            if calib is not None:
                counts["calibration parameters propagated"] = len(_propagated_keys(rig))
        if len(poses["fused"]) != len(steps.stamps_ns):
            raise InputError(
                "fusion produced a different number of poses than steps; "
                f"{len(poses['fused'])} vs {len(steps.stamps_ns)}"
            )
    out.close()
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
        warnings=warnings,
        spool=spool,
    )


def _coverage_warnings(
    summary: RecordingSummary, names: list[str], opts: PipelineOptions
) -> list[str]:
    """The coverage problems of the streams the run uses: an error with ``opts.strict``,
    else printed on stderr (one line each) and returned."""
    roles = [f"camera {n}" for n in names] + ["ground truth"]
    if opts.fuse:
        roles.append("wheels")
    found = summary.coverage_problems(roles)
    if found and opts.strict:
        raise InputError(
            f"{summary.path}: {found[0]} ({option_name('strict')}: a stream that covers much "
            "less of the recording than the others is an error)"
        )
    for w in found:
        print(f"visiodometry: warning: {summary.path}: {w}", file=sys.stderr)
    return [f"{summary.path}: {w}" for w in found]


def _fuser(recording: Recording, rig: Rig, opts: PipelineOptions, spool: Spool) -> Fuser | None:
    """The fusion layer with the recording's wheel samples (None for visiodometry alone)."""
    wheels = recording.wheels if opts.fuse else None
    if wheels is not None and len(wheels) > 0:
        from visiodometry.fusion.fuse import Fuser

        left, right = wheels.angles(rig.wheels)
        fuser = Fuser(rig.wheels, mode=opts.mode, spool=spool)
        fuser.add_wheel_samples(wheels.stamps_ns, left, right)
        return fuser
    if opts.fuse:
        print(
            f"visiodometry: {recording.path}: no wheel data; visiodometry alone",
            file=sys.stderr,
        )
    return None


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
            why.append(cams[0] if cams else batch.reason[j] or "not solvable")
        else:
            why.append("")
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
    single = ~ok & ~bad_rigid & (valid.sum(axis=1) == 1)
    if fuser is not None and opts.one_camera_steps and single.any():
        js = np.flatnonzero(single)
        wheel = fuser.odometry.steps(stamps[k0 + js], stamps[k0 + js + 1])
        js = js[wheel.has_data]
        if js.size:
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
            use = js[one.valid]
            fuse_motion[use], fuse_cov[use] = m1[one.valid], c1[one.valid]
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
