"""The streaming pipeline: recording -> shifts -> motion steps -> fusion -> results.

One pass over the recording: frame sets are decoded, tracked and released one at a time
(each camera tracked in a process of its own); the per-step results (a few numbers per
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

import contextlib
import math
import os
import signal
import sys
import threading
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from calibration import se2
from calibration.atomic import signals_held
from calibration.columns import Columns
from calibration.errors import (
    ConfigError,
    InputError,
    VisiodometryError,
    WorkerError,
    option_name,
)
from calibration.rig import Rig, perturbed
from datasets.errors import DataError
from datasets.model import Frame, PoseSeries
from datasets.recording import FramePlan, Recording, RecordingSummary
from fusion.metrics import TrajectoryMetrics, trajectory_metrics
from fusion.steps import MotionSteps
from visiodometry.motion import (
    robot_motion_batch,
    solve_one_camera_batch,
    solve_vis_motion_batch,
)
from visiodometry.shifts import FROZEN, WINDOWS, ShiftEstimate, ShiftTracker

if TYPE_CHECKING:  # fusion.fuse imports gtsam: loaded once the trackers are running
    from fusion.fuse import Fuser, FusionResult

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
        Shift tracker windows (:class:`visiodometry.shifts.ShiftTracker`): ``aligned``
        (most accurate) or ``fixed`` (fastest).
    block_steps
        Steps solved and fused together (vectorised); memory is bounded by it.
    one_camera_steps
        Where only one camera has a valid shift (the other frozen, say) and the wheels
        have data, give the fusion a one-camera step: the camera's shift fixes the motion
        of its ground point, the wheels' rotation is the linearisation point, and the
        step says nothing of the rotation (:func:`visiodometry.motion.solve_one_camera_batch`).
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
        (:attr:`datasets.recording.StreamCoverage.problem`) is an error before anything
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
    camera repeated its image). ``one_camera`` marks invalid steps the fusion got a
    one-camera step for (:attr:`PipelineOptions.one_camera_steps`).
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
    reason: list[str]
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
    """Everything one run of :func:`run_pipeline` produced."""

    rig: Rig
    steps: Steps
    poses: dict[str, Array]  # method -> (n + 1, 3)
    covariances: dict[str, Array]  # method -> (n + 1, 3, 3) (fused only)
    truth: Array | None  # (n + 1, 3) ground truth at the pose stamps
    fusion: FusionResult | None
    counts: dict[str, int]
    timings_s: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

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


def max_shift_px(rig: Rig, frame_period_s: float, max_speed_m_s: float) -> float:
    """The shift search bound for a speed: metres per frame over the coarsest scale, capped
    at 40% of the smallest image side (phase correlation needs overlap)."""
    scales = [float(np.sqrt(abs(np.linalg.det(c.pixel_to_ground)))) for c in rig.cameras]
    side = min(min(c.width_px, c.height_px) for c in rig.cameras)
    bound = max_speed_m_s * frame_period_s / min(scales)
    return float(min(max(bound, 4.0), 0.4 * side))


class _Estimates:
    """Per-set shift estimates of every camera (a few numbers per set, never frames)."""

    def __init__(self, n_sets: int, n_cameras: int) -> None:
        self.shift = np.full((n_sets, n_cameras, 2), np.nan)
        self.cov = np.tile(np.eye(2), (n_sets, n_cameras, 1, 1))
        self.valid = np.zeros((n_sets, n_cameras), dtype=bool)
        self.quality = np.full((n_sets, n_cameras), np.nan)
        self.point = np.zeros((n_sets, n_cameras, 2))
        self.reason: dict[tuple[int, int], str] = {}
        self.filled = np.zeros(n_cameras, dtype=np.int64)  # sets done, per camera

    def put(self, c: int, batch: dict[str, Any]) -> None:
        k = batch["index"]
        self.shift[k, c] = batch["shift"]
        self.cov[k, c] = batch["cov"]
        self.valid[k, c] = batch["valid"]
        self.quality[k, c] = batch["quality"]
        self.point[k, c] = batch["point"]
        for i, r in batch["reason"].items():
            self.reason[(i, c)] = r
        if len(k):
            self.filled[c] = max(int(self.filled[c]), int(k[-1]) + 1)


class _Batch:
    """One camera's estimates, collected to be stored or sent together."""

    def __init__(self) -> None:
        self.rows: list[tuple[int, ShiftEstimate | None]] = []

    def add(self, k: int, est: ShiftEstimate | None) -> None:
        self.rows.append((k, est))

    def take(self) -> dict[str, Any]:
        rows, self.rows = self.rows, []
        n = len(rows)
        out: dict[str, Any] = {
            "index": np.array([k for k, _ in rows], dtype=np.int64),
            "shift": np.full((n, 2), np.nan),
            "cov": np.tile(np.eye(2), (n, 1, 1)),
            "valid": np.zeros(n, dtype=bool),
            "quality": np.full(n, np.nan),
            "point": np.zeros((n, 2)),
            "reason": {},
        }
        for i, (k, est) in enumerate(rows):
            if est is None:
                continue
            out["quality"][i] = est.quality
            if est.valid:
                out["shift"][i] = est.shift_px
                out["cov"][i] = est.cov_px2
                out["valid"][i] = True
                out["point"][i] = est.point_px
            else:
                out["reason"][k] = est.reason
        return out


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
        from datasets import open_recording

        # (No cv2.setNumThreads here: in a child forked while OpenCV's thread pool is up, it
        # waits forever for the pool's threads, which the child does not have.)
        with open_recording(path, camera_topics=camera_topics) as rec:
            t = ShiftTracker(**tracker)
            buf = _Batch()
            for k, _, frame in rec.set_frames(camera, plan=plan):
                buf.add(k, t.push(frame))
                if len(buf.rows) >= batch:
                    conn.send(("data", buf.take()))
            conn.send(("data", buf.take()))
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
    :class:`calibration.errors.WorkerError` naming its camera.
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

    def poll(self, est: _Estimates, *, wait: bool, block_once: bool = False) -> None:
        """Take what the workers sent: with ``wait`` until all are done, with
        ``block_once`` at least one message (waiting for it), else what is there."""
        if block_once and self.open:
            from multiprocessing.connection import wait as wait_any

            conns = {self.procs[i][1]: i for i in self.open}
            for conn in wait_any(list(conns)):
                self._take(conns[conn], est)  # type: ignore[index]
        for i in sorted(self.open):
            while i in self.open and (wait or self.procs[i][1].poll()):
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
    est = _Estimates(len(plan), len(names))
    remote = workers.cameras() if workers else set()
    local = [c for c in range(len(names)) if c not in remote]
    if not local:
        assert workers is not None
        while workers.open:
            workers.poll(est, wait=False, block_once=True)
            yield est
        return
    trackers = {c: ShiftTracker(**tracker) for c in local}
    bufs = {c: _Batch() for c in local}
    if len(local) == 1:
        source: Iterator[tuple[int, list[Frame]]] = (
            (k, [f]) for k, _, f in recording.set_frames(names[local[0]], plan=plan)
        )
    else:
        source = _sets_in_rig_order(recording, plan, names, local)
    for k, frames in source:
        for c, frame in zip(local, frames):
            bufs[c].add(k, trackers[c].push(frame))
        if len(bufs[local[0]].rows) >= opts.block_steps:
            for c in local:
                est.put(c, bufs[c].take())
            if workers:
                workers.poll(est, wait=False)
            yield est
    for c in local:
        est.put(c, bufs[c].take())
    if workers:
        workers.poll(est, wait=True)
    yield est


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
    rig_source
        Where the rig came from, as messages say it (``"--rig rig.yaml"``, ``"stored in
        the recording"``): each camera's first frame must have the size the rig gives it
        (``width_px``, ``height_px``), else a :class:`datasets.errors.DataError` names the
        camera, the topic, both sizes and this.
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

    cols = Columns()
    reasons: list[str] = []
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
        from visiodometry import _kernels  # noqa: F401
    workers = _Workers(recording, plan, names, tracker, count, opts.block_steps) if count else None
    bar = None
    try:
        fuser = _fuser(recording, rig, opts)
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
    finally:
        if workers is not None:
            workers.close()
        if bar is not None:
            bar.close()
    t_tracked = time.perf_counter()
    nc = len(names)
    steps = Steps(
        stamps_ns=np.asarray(stamps, dtype=np.int64),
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
        reason=reasons,
        skipped_frames=cols.get("skipped", (), np.int64),
        one_camera=cols.get("one_camera", (), bool),
    )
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
    truth = _truth_at(recording.ground_truth, steps.stamps_ns)
    start = truth[0] if truth is not None else np.zeros(3)
    poses: dict[str, Array] = {"vis": _integrate_vis(start, steps, counts)}
    covs: dict[str, Array] = {}
    if fused is not None:
        poses["wheels"] = _integrate_wheels(start, fused.wheel_motion)
        poses["fused"] = _rebase(start, fused.trajectory.poses)
        if fused.trajectory.cov is not None:
            covs["fused"] = fused.trajectory.cov
            # Absolute factors (a surveyed end pose, a return to the start) pin the drift a
            # calibration error causes, which the propagation cannot know: left out then.
            propagate = opts.calibration_uncertainty and absolute is None
            calib = calibration_covariance(rig, steps, start) if propagate else None
            if calib is not None:
                covs["fused"] = covs["fused"] + _to_local(calib, poses["fused"])
                counts["calibration parameters propagated"] = len(_propagated_keys(rig))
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
        warnings=warnings,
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


def _fuser(recording: Recording, rig: Rig, opts: PipelineOptions) -> Fuser | None:
    """The fusion layer with the recording's wheel samples (None for visiodometry alone)."""
    wheels = recording.wheels if opts.fuse else None
    if wheels is not None and len(wheels) > 0:
        from fusion.fuse import Fuser

        left, right = wheels.angles(rig.wheels)
        fuser = Fuser(rig.wheels, mode=opts.mode, progress=False)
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
    cols: Columns,
    reasons: list[str],
    fuser: Fuser | None,
    counts: Counter[str],
) -> None:
    """Steps ``k0 .. k1 - 1`` (step k: from set k to set k + 1), vectorised."""
    sl = slice(k0 + 1, k1 + 1)  # the estimate of step k is stored with its end set k + 1
    shift, cov, valid, point = est.shift[sl], est.cov[sl], est.valid[sl], est.point[sl]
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
            c: est.reason[(k0 + j + 1, c)]
            for c in range(len(names))
            if (k0 + j + 1, c) in est.reason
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
        skipped=skipped[sl],
        one_camera=one_camera,
    )
    reasons.extend(why)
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
    (:func:`calibration.rig.perturbed`), every step's motion solved again from the same
    shifts, and the trajectories integrated; the covariance is the sum over parameters of
    the outer products of the trajectory differences (parameters taken as independent:
    the rig file holds no correlations, so effects that would cancel, such as equal scale
    errors of two cameras on the heading, are counted in full). Wheel parameters are left
    out: the fused trajectory follows the cameras.
    """
    keys = _propagated_keys(rig)
    if not keys or len(steps) == 0:
        return None
    ok = steps.valid & np.all(np.isfinite(steps.robot_motion), axis=1)
    use = steps.shift_valid & ok[:, None]
    # a step left invalid repeats the previous valid motion, as in the trajectory itself
    last_valid = np.maximum.accumulate(np.where(ok, np.arange(len(ok)), -1))

    def trajectory(r: Rig) -> Array:
        # The closed-form solve is enough for differences (the same NEES on the demo's
        # runs as with the Gauss-Newton refinements, at half the cost).
        batch = solve_vis_motion_batch(
            r,
            steps.shift_px,
            steps.shift_cov_px2,
            valid=use,
            points_px=steps.shift_point_px,
            iterations=0,
        )
        motion = r.vis_to_robot_motion(batch.motion)
        motion = np.where(last_valid[:, None] >= 0, motion[np.maximum(last_valid, 0)], 0.0)
        return se2.accumulate(start, np.where(np.isfinite(motion), motion, 0.0))

    base = trajectory(rig)
    cov = np.zeros((len(base), 3, 3))
    for key in keys:
        d = trajectory(perturbed(rig, key, float(rig.uncertainty[key]))) - base
        d[:, 2] = se2.wrap_angle(d[:, 2])
        cov += d[:, :, None] * d[:, None, :]
    return cov


def _to_local(cov_world: Array, poses: Array) -> Array:
    """World-frame pose covariances in each pose's own (GTSAM tangent) coordinates."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    R = np.zeros((len(poses), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, s, -s, c, 1.0
    return np.asarray(R @ cov_world @ np.transpose(R, (0, 2, 1)))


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
