"""Outputs that appear whole or not at all, and never destroy anything but their own past.

Every file and folder the toolkit writes is first written under a temporary name next to
its target and moved into place only when complete, so a failed or interrupted run never
leaves half a result where a good one was. A command claims its output at its start
(:func:`claim_output`), which decides whether the path may be written at all:

**Replaced without asking**: nothing at the path (its parent folders are made); an earlier
output of the same kind (:class:`OutputKind`): a folder output carries a marker file
(:data:`MARKER`, JSON: the kind, the marker's format version, the command line and the time
it was written), a file output is recognised by its own format header (a rig YAML's
``format: visiodometry-rig/1``); an empty folder, for a folder output (nothing is lost).
A kind may ask for ``overwrite`` even for its own earlier outputs (recordings: they are
other runs' inputs and slow to make again).

**Replaced only with** ``overwrite`` (``--overwrite``): any other file where a file output
goes, any other folder where a folder output goes (an unrelated folder and everything in it,
an earlier output of another kind).

**Never, not even with** ``overwrite``: a folder where a file output goes or a file where a
folder output goes; an input of the same run (the recording, the rig, a configuration, a
survey or ground-truth file; compared by resolved real path), a path that contains an input
or lies inside one (an output inside the input recording); the working directory or a
folder that contains it, the home folder or a folder that contains it, a filesystem root or
mount point; a path another run is writing.

Anything refused is an :class:`visiodometry.core.errors.OutputError` with one line that names the
path as the user gave it, says what is there and what to do, before anything is touched.

**Concurrent and interrupted runs.** A claim holds an advisory lock (``fcntl.flock``) on
``.<name>.lock`` next to the target until the output is in place or given up; the kernel
releases it when the process dies, however it dies. A second run into the same output
refuses at its start, naming the run that holds it (process id, command line, start time).
Temporaries are named ``.<name>.<pid>.<random>.tmp`` after the process that owns them: a
later run into the same target removes those whose process has ended (or whose process id
now belongs to a process started after the temporary was made), and never one still in use.
The moment of replacing is shielded from SIGINT and SIGTERM (:func:`signals_held`: they
are handled right after), so that an old result is never lost half-way; if a process is
killed in that moment, the next run puts the old result back. After a SIGINT or SIGTERM
whose exception Python lost (:func:`cancel_outputs`), nothing more is put in place.

**A full disk** (or quota, or file-size limit) while an output is written is a one-line
:class:`~visiodometry.core.errors.OutputError` naming the output; the partial output is removed
and an earlier one kept.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shlex
import shutil
import signal
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from contextvars import ContextVar
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any

from visiodometry.core.errors import OutputError, option_name
from visiodometry.core.fileio import full_disk_error

try:  # advisory locks: POSIX; elsewhere concurrent runs are not detected
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None  # type: ignore[assignment]

#: Name of the marker file in every folder output.
MARKER = ".visiodometry-output.json"
#: Format of the marker file.
MARKER_FORMAT = "visiodometry-output/1"

_TMP = re.compile(r"\.(?P<pid>\d+)\.(?P<tag>[0-9a-f]{8})\.tmp")
_SIGNATURE_BYTES = 4096


@dataclass(frozen=True)
class OutputKind:
    """One kind of output, and how to recognise an earlier output of that kind.

    Parameters
    ----------
    name
        The kind, as the marker file names it (``smooth``, ``recording``, ``rig``).
    what
        The kind in words, for messages (``"a 'smooth' output folder"``, ``"a rig YAML
        file"``).
    folder
        A folder output (recognised by its :data:`MARKER`), else a file.
    signature
        For a file output: text its first 4 KiB hold (its format header).
    recognise
        For a file whose format a header cannot tell: ``recognise(path) -> bool``.
    replace_own
        Replace an earlier output of this kind without ``overwrite``.
    """

    name: str
    what: str
    folder: bool
    signature: str | None = None
    recognise: Callable[[Path], bool] | None = None
    replace_own: bool = True

    def matches(self, path: Path) -> bool:
        """Whether ``path`` holds an earlier output of this kind."""
        if self.folder:
            if not path.is_dir():
                return False
            marker = read_marker(path)
            return marker is not None and marker.get("kind") == self.name
        if not path.is_file():
            return False
        if self.recognise is not None:
            try:
                return bool(self.recognise(path))
            except Exception:  # an unreadable or foreign file is simply not ours
                return False
        if self.signature is None:
            return False
        try:
            with open(path, "rb") as f:
                head = f.read(_SIGNATURE_BYTES)
        except OSError:
            return False
        return self.signature.encode("utf-8") in head


def read_marker(folder: Path) -> dict[str, Any] | None:
    """The marker of a folder output (:data:`MARKER`), or ``None`` if it has none."""
    try:
        data = json.loads((folder / MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("format") != MARKER_FORMAT:
        return None
    return data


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


# --------------------------------------------------------------------------- what is never


def _absolute(path: str | os.PathLike[str]) -> Path:
    """The absolute path, lexically normalised (``..`` removed, links kept)."""
    return Path(os.path.abspath(os.fspath(path)))


def _within(inner: Path, outer: Path) -> bool:
    return inner == outer or outer in inner.parents


def _home() -> Path | None:
    home = os.path.expanduser("~")
    return None if home.startswith("~") else Path(os.path.realpath(home))


def forbidden_reason(path: str | os.PathLike[str]) -> str | None:
    """Why ``path`` may never be replaced by an output (``None`` if it may be).

    The working directory, a folder that contains it, the home folder or a folder that
    contains it, a filesystem root or a mount point; compared both as written and with
    symbolic links resolved.
    """
    lexical = _absolute(path)
    real = Path(os.path.realpath(lexical))
    try:
        cwd: Path | None = Path(os.path.realpath(os.getcwd()))
    except FileNotFoundError:  # the working directory was removed: nothing to protect there
        cwd = None
    home = _home()
    for p in dict.fromkeys((lexical, real)):
        if p.parent == p:
            return "is a filesystem root"
        if cwd is not None and p == cwd:
            return "is the working directory"
        if cwd is not None and _within(cwd, p):
            return "contains the working directory"
        if home is not None and _within(home, p):
            return "is the home folder" if p == home else "contains the home folder"
    if os.path.ismount(real):
        return "is a mount point"
    return None


def _input_reason(target: Path, inputs: Iterable[str | os.PathLike[str]]) -> str | None:
    spots = dict.fromkeys((target, Path(os.path.realpath(target))))
    for given in inputs:
        inp = Path(os.path.realpath(os.fspath(given)))
        for t in spots:
            if t == inp:
                return "is an input of this run"
            if _within(inp, t):
                return f"contains {os.fspath(given)}, an input of this run"
            if _within(t, inp):
                return f"lies inside {os.fspath(given)}, an input of this run"
    return None


# --------------------------------------------------------------------------- temporaries


def _process_start_s(pid: int) -> float | None:
    """Wall-clock start time of process ``pid`` (Linux ``/proc``), ``None`` if unknown."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        fields = stat[stat.rindex(")") + 2 :].split()
        if fields[0] in ("Z", "X"):
            return float("inf")  # ended, not yet reaped: no owner of anything
        start_ticks = int(fields[19])
        uptime_s = float(Path("/proc/uptime").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None
    boot_s = time.time() - uptime_s
    return boot_s + start_ticks / os.sysconf("SC_CLK_TCK")


def _owner_running(pid: int, temporary: Path) -> bool:
    """Whether the process that made ``temporary`` (pid ``pid``) is still running.

    Process ids are reused: a running process that started after the temporary was last
    changed cannot have made it. (1 s of margin for the clocks' resolution.)
    """
    if pid == os.getpid():
        return str(temporary) in _ACTIVE
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # another user's process
    started = _process_start_s(pid)
    if started is None:
        return True
    try:
        changed = temporary.lstat().st_mtime
    except OSError:
        return False
    return started <= changed + 1.0


def _temporaries(target: Path) -> Iterator[tuple[Path, int]]:
    prefix = f".{target.name}"
    try:
        entries = list(os.scandir(target.parent))
    except OSError:
        return
    for entry in entries:
        if not entry.name.startswith(prefix):
            continue
        m = _TMP.fullmatch(entry.name[len(prefix) :])
        if m is not None:
            yield Path(entry.path), int(m["pid"])


def remove_stale_temporaries(path: str | os.PathLike[str]) -> list[Path]:
    """Remove the temporaries of ``path`` left by processes that have ended.

    Only this module's temporaries of that one target (``.<name>.<pid>.<random>.tmp``
    next to it) are considered, and only those whose process is gone. A temporary killed
    while it held the previous result (between the two renames of a folder's replacement,
    with no result at ``path``) gives that result back first.

    Returns
    -------
    list of Path
        The temporaries removed.
    """
    target = _absolute(path)
    removed = []
    for tmp, pid in _temporaries(target):
        if _owner_running(pid, tmp):
            continue
        old = tmp / _old_name(target)
        if (old.exists() or old.is_symlink()) and not (target.exists() or target.is_symlink()):
            with contextlib.suppress(OSError):
                os.replace(old, target)
        _remove(tmp)
        removed.append(tmp)
    return removed


def _old_name(target: Path) -> str:
    return target.name + ".old"


def _remove(path: Path) -> None:
    if path.is_symlink() or not path.is_dir():
        with contextlib.suppress(OSError):
            path.unlink()
    else:
        shutil.rmtree(path, ignore_errors=True)


_ACTIVE: set[str] = set()  # this process's temporaries in use


def _make_temporary(target: Path) -> Path:
    while True:
        tmp = target.parent / f".{target.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
        try:
            tmp.mkdir()  # the usual permissions (umask), unlike mkdtemp's 0700
        except FileExistsError:
            continue
        except OSError as err:
            if (full := full_disk_error(target, err)) is not None:
                raise full from err
            raise
        _ACTIVE.add(str(tmp))
        return tmp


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


# --------------------------------------------------------------------------- staging


def _describe(path: Path) -> str:
    if path.is_symlink() and not path.exists():
        return "a broken symbolic link"
    if path.is_dir():
        marker = read_marker(path)
        if marker is not None:
            return f"an earlier '{marker.get('kind')}' output"
        n = sum(1 for _ in path.iterdir())
        return f"a folder with {n} entr{'y' if n == 1 else 'ies'}"
    return "a file"


class _Staging:
    """A temporary ``.<name>.<pid>.<random>.tmp`` folder next to ``target``, holding the new
    ``<name>`` until :meth:`commit` moves it into place."""

    def __init__(self, target: Path, shown: str, *, folder: bool) -> None:
        self.target, self.shown, self.folder = target, shown, folder
        self.tmpdir = _make_temporary(target)
        self.path = self.tmpdir / target.name  # made by the writer
        self.done = False

    def commit(self) -> None:
        staged = self.path
        if not (staged.is_dir() if self.folder else staged.is_file()):
            raise RuntimeError(f"{self.shown}: nothing was written to {staged}")
        _check_cancelled()
        target = self.target
        old = self.tmpdir / _old_name(target)
        try:
            if self.folder and (target.exists() or target.is_symlink()):
                # a folder cannot be renamed over a folder: the old one goes aside first,
                # into the temporary (the next run puts it back if this process dies here)
                os.replace(target, old)
            os.replace(staged, target)
        except OSError as err:
            if old.exists() or old.is_symlink():
                with contextlib.suppress(OSError):
                    os.replace(old, target)
            raise OutputError(
                f"{self.shown}: cannot put the output there ({err.strerror})"
            ) from None
        self.discard()

    def discard(self) -> None:
        if not self.done:
            self.done = True
            shutil.rmtree(self.tmpdir, ignore_errors=True)
            _ACTIVE.discard(str(self.tmpdir))


class Output:
    """An output path claimed by a run: checked, locked, and staged next to its target.

    Made by :func:`claim_output` (see its rules). Write the output to :attr:`staging` (a
    path in a temporary folder next to the target, not yet made: the writer makes the file,
    or the folder, there), then :meth:`commit`; as a context manager it commits when the
    block ends normally and discards otherwise. Either way the lock is released at the end.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        kind: OutputKind,
        *,
        overwrite: bool = False,
        inputs: Iterable[str | os.PathLike[str]] = (),
        option: str = "output",
    ) -> None:
        self.shown = os.fspath(path)
        self.path = _absolute(path)
        self.kind = kind
        self.overwrite = overwrite
        self.option = option
        self.inputs = [os.fspath(p) for p in inputs if p]
        reason = forbidden_reason(self.path) or _input_reason(self.path, self.inputs)
        if reason is not None:
            raise OutputError(
                f"{self.shown}: {reason}; an output never replaces it, choose another "
                f"{option_name(option, 'path')}"
            )
        self._check_existing()  # before anything is touched; again once the path is locked
        # the folders made for it, deepest first: removed again when nothing is written
        self._made = [p for p in (self.path.parent, *self.path.parent.parents) if not p.exists()]
        self.committed = False
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            self._remove_made()
            raise OutputError(f"{self.shown}: cannot make its folder ({err.strerror})") from None
        self._lock = _lock(self.path, self.shown, option)
        try:
            remove_stale_temporaries(self.path)
            self._check_existing()
            self._staging = _Staging(self.path, self.shown, folder=kind.folder)
        except BaseException:
            _unlock(self.path, self._lock)
            self._remove_made()
            raise
        self.staging = self._staging.path
        self.closed = False

    def _remove_made(self) -> None:
        """Remove the folders made for the output, where they are still empty."""
        for folder in self._made:
            try:
                folder.rmdir()
            except OSError:
                return

    def _check_existing(self) -> None:
        """Refuse what is at the path now unless the rules allow replacing it."""
        path, kind = self.path, self.kind
        if not (path.exists() or path.is_symlink()):
            return
        choose = f"choose another {option_name(self.option, 'path')}"
        overwrite = option_name("overwrite", "overwrite=True")
        broken = path.is_symlink() and not path.exists()
        if not broken and path.is_dir() != kind.folder:
            raise OutputError(
                f"{self.shown}: is {_describe(path)}, and {kind.what} goes there; {choose}"
            )
        if kind.matches(path):
            if kind.replace_own or self.overwrite:
                return
            raise OutputError(
                f"{self.shown}: already exists ({kind.what}); {choose}, or replace it "
                f"with {overwrite}"
            )
        if kind.folder and path.is_dir() and not path.is_symlink() and not any(path.iterdir()):
            return  # an empty folder: nothing to lose
        if self.overwrite:
            return
        raise OutputError(
            f"{self.shown}: exists and is not {kind.what} ({_describe(path)}); {choose}, or "
            f"replace it with {overwrite}"
        )

    def marker(self) -> dict[str, Any]:
        """What the marker of a folder output says."""
        return {
            "format": MARKER_FORMAT,
            "kind": self.kind.name,
            "command": command_line(),
            "written": _now(),
        }

    def commit(self) -> Path:
        """Move the staged output into place (checking the path again); returns it."""
        if self.closed:
            raise RuntimeError(f"{self.shown}: output already closed")
        with signals_held():
            try:
                staged = self.staging
                if not (staged.is_dir() if self.kind.folder else staged.is_file()):
                    raise RuntimeError(f"{self.shown}: nothing was written to {staged}")
                if self.kind.folder:
                    (self.staging / MARKER).write_text(
                        json.dumps(self.marker(), indent=2) + "\n", encoding="utf-8"
                    )
                self._check_existing()  # something may have appeared since the start
                self._staging.commit()
                self.committed = True
            finally:
                self.close()
        return self.path

    def discard(self) -> None:
        """Give the output up: the staged files are removed, the path stays as it was."""
        self.close()

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._staging.discard()
            _unlock(self.path, self._lock)
            if not self.committed:
                self._remove_made()

    def __enter__(self) -> Output:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None and not self.closed:
            self.commit()
            return
        self.discard()
        if exc is not None and (full := full_disk_error(self.shown, exc)) is not None:
            raise full from exc


def claim_output(
    path: str | os.PathLike[str],
    kind: OutputKind,
    *,
    overwrite: bool = False,
    inputs: Iterable[str | os.PathLike[str]] = (),
    option: str = "output",
) -> Output:
    """Claim ``path`` for an output of ``kind`` at the start of a run (module docstring).

    Parameters
    ----------
    path
        The target, as the user gave it (messages name it so).
    kind
        What is written there, and how an earlier output of that kind is recognised.
    overwrite
        Also replace what is not an earlier output of ``kind`` (within the rules).
    inputs
        The run's input files and folders: never replaced, contained or written into.
    option
        The parameter that named the path (messages name its flag, ``--output``).

    Raises
    ------
    OutputError
        The rules forbid writing there, or another run holds the path.
    """
    return Output(path, kind, overwrite=overwrite, inputs=inputs, option=option)


# --------------------------------------------------------------------------- plain files


def _plain(path: str | os.PathLike[str], *, folder: bool) -> _Staging:
    target = _absolute(path)
    shown = os.fspath(path)
    reason = forbidden_reason(target)
    if reason is not None:
        raise OutputError(f"{shown}: {reason}; an output never replaces it")
    if target.exists() and target.is_dir() != folder:
        raise OutputError(
            f"{shown}: is {_describe(target)}; expected {'a folder' if folder else 'a file'} path"
        )
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(target)
    return _Staging(target, shown, folder=folder)


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike[str], *, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path for the file ``path``; on success it replaces ``path``.

    The library's plain writer (:func:`~visiodometry.core.rig.save_rig`,
    :func:`~visiodometry.datasets.trajectory.write_tum`, ...): an existing file
    is replaced, a folder or a path :func:`forbidden_reason` names is refused. Commands
    claim their outputs with :func:`claim_output` instead. ``suffix`` is appended to the
    temporary's name (some writers choose their format by it). On error nothing changes.
    """
    staging = _plain(path, folder=False)
    tmp = staging.path.with_name(staging.path.name + suffix)
    try:
        yield tmp
        with signals_held():
            if suffix:
                os.replace(tmp, staging.path)
            if staging.target.is_dir():
                raise OutputError(f"{staging.shown}: is a folder now; expected a file path")
            staging.commit()
    except OSError as err:
        staging.discard()
        if (full := full_disk_error(staging.shown, err)) is not None:
            raise full from err
        raise
    finally:
        staging.discard()


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a fresh temporary folder for ``path``; on success it replaces ``path``.

    An existing folder is moved aside first and deleted only after the new one is in place,
    so at every moment either the old or the new result is complete. A file, or a path
    :func:`forbidden_reason` names, is refused. Commands claim their outputs with
    :func:`claim_output` instead.
    """
    staging = _plain(path, folder=True)
    try:
        staging.path.mkdir()
        yield staging.path
        with signals_held():
            staging.commit()
    except OSError as err:
        staging.discard()
        if (full := full_disk_error(staging.shown, err)) is not None:
            raise full from err
        raise
    finally:
        staging.discard()


def write_text_atomic(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_file(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_file(path) as tmp:
        tmp.write_bytes(data)
