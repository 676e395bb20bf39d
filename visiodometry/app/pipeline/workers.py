"""Tracking the cameras: each camera's shift tracker in a process of its own (or in this one),
their estimates gathered into :class:`visiodometry.app.pipeline.estimates._Estimates`."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Iterator
from typing import Any

from visiodometry.app.pipeline.estimates import _AHEAD_SETS, _Estimates
from visiodometry.app.pipeline.options import PipelineOptions
from visiodometry.core.atomic import signals_held
from visiodometry.core.errors import (
    ConfigError,
    InputError,
    VisiodometryError,
    WorkerError,
    option_name,
)
from visiodometry.datasets.errors import DataError
from visiodometry.datasets.model import Frame
from visiodometry.datasets.recording import FramePlan, Recording
from visiodometry.vision.shifts import ShiftBatcher, ShiftTracker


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
