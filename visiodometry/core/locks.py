"""Who is writing an output, and what may interrupt it: the command line a run is known by,
SIGINT and SIGTERM held while an output is put in place, and the advisory lock a run holds on
its output (the rules are those of :mod:`visiodometry.core.atomic`)."""

from __future__ import annotations

import contextlib
import json
import os
import shlex
import signal
import sys
import threading
from collections.abc import Iterator
from contextvars import ContextVar
from datetime import datetime
from pathlib import Path
from types import FrameType

from visiodometry.core.errors import OutputError, option_name
from visiodometry.core.fileio import full_disk_error

try:  # advisory locks: POSIX; elsewhere concurrent runs are not detected
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None  # type: ignore[assignment]

# --------------------------------------------------------------------------- the command

_COMMAND: ContextVar[str | None] = ContextVar("visiodometry_command", default=None)


def command_line() -> str:
    """The command being run, as a user would type it: what :func:`running_command`
    installed (``visiodometry smooth run1 -o run1.smooth``), else this process's own."""
    given = _COMMAND.get()
    if given is not None:
        return given
    argv = list(sys.argv) or ["python"]
    argv[0] = Path(argv[0]).name or "python"
    return shlex.join(argv)


@contextlib.contextmanager
def running_command(text: str) -> Iterator[None]:
    """Within the block, markers and locks name the command ``text`` (the command line
    installs the line the user typed, also when it is called in-process)."""
    token = _COMMAND.set(text)
    try:
        yield
    finally:
        _COMMAND.reset(token)


def _now() -> str:
    return datetime.now().astimezone().isoformat(timespec="seconds")


# --------------------------------------------------------------------------- signals

_CANCELLED: list[BaseException] = []


def cancel_outputs(exc: BaseException | None) -> None:
    """From now on no output of this process is put in place: committing raises ``exc``
    instead (``None``: they are again). For a SIGINT or SIGTERM handler: the exception it
    raises can be swallowed (raised inside an at-fork hook or a ``__del__``, turned into
    another error by compiled code), and a run that goes on must still not replace its
    outputs."""
    _CANCELLED.clear()
    if exc is not None:
        _CANCELLED.append(exc)


def _check_cancelled() -> None:
    if _CANCELLED:
        raise _CANCELLED[0]


@contextlib.contextmanager
def signals_held() -> Iterator[None]:
    """SIGINT and SIGTERM wait until the block is done (in the main thread, where Python
    handles signals), then take effect as they would have.

    For moments an exception must not interrupt (replacing an output) or where Python
    would swallow it (forking: the at-fork hooks run in the parent after the fork)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []

    def hold(signum: int, frame: FrameType | None) -> None:
        pending.append(signum)

    saved = {s: signal.signal(s, hold) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in saved.items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)
        for signum in dict.fromkeys(pending):
            signal.raise_signal(signum)


# --------------------------------------------------------------------------- locks

_HELD_LOCKS: set[int] = set()


def _close_locks_in_child() -> None:
    # A forked child (a camera tracker) must not keep a run's lock alive after the run.
    for fd in list(_HELD_LOCKS):
        with contextlib.suppress(OSError):
            os.close(fd)
    _HELD_LOCKS.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_close_locks_in_child)


def _lock_path(target: Path) -> Path:
    return target.parent / f".{target.name}.lock"


def _holder_text(lock: Path) -> str:
    try:
        info = json.loads(lock.read_text(encoding="utf-8"))
        return f"process {info['pid']}, `{info['command']}`, started {info['started']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "details not yet written"


def _lock(target: Path, shown: str, option: str) -> int | None:
    """Hold the advisory lock of ``target`` (its file descriptor), or refuse."""
    if fcntl is None:  # pragma: no cover - not POSIX
        return None
    lock = _lock_path(target)
    for _ in range(20):
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as err:
            if (full := full_disk_error(shown, err)) is not None:
                raise full from err
            raise OutputError(f"{shown}: cannot write next to it ({err.strerror})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise OutputError(
                f"{shown}: another run is writing it ({_holder_text(lock)}); wait until it "
                f"ends or choose another {option_name(option, 'path')}"
            ) from None
        # its last holder may have removed the file between our open and our lock
        try:
            st = os.stat(lock)
            mine = os.fstat(fd)
            same = (st.st_ino, st.st_dev) == (mine.st_ino, mine.st_dev)
        except FileNotFoundError:
            same = False
        if same:
            info = {"pid": os.getpid(), "command": command_line(), "started": _now()}
            # who holds it, for a second run's message: best effort (on a full disk the lock
            # holds all the same, and writing the output itself reports the disk)
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
                os.pwrite(fd, (json.dumps(info) + "\n").encode("utf-8"), 0)
            _HELD_LOCKS.add(fd)
            return fd
        os.close(fd)
    raise OutputError(f"{shown}: its lock file {lock} keeps changing; is another run starting?")


def _unlock(target: Path, fd: int | None) -> None:
    if fd is None:
        return
    lock = _lock_path(target)
    with contextlib.suppress(OSError):
        st, mine = os.stat(lock), os.fstat(fd)
        if (st.st_ino, st.st_dev) == (mine.st_ino, mine.st_dev):
            lock.unlink()
    _HELD_LOCKS.discard(fd)
    with contextlib.suppress(OSError):
        os.close(fd)
