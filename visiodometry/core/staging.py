"""Where outputs are staged before they appear: the paths never replaced, the temporaries
``.<name>.<pid>.<random>.tmp`` next to a target (and the removal of those whose process has
ended), and :class:`_Staging`, which moves a finished output into place (the rules are those of
:mod:`visiodometry.core.atomic`)."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

from visiodometry.core.errors import OutputError
from visiodometry.core.fileio import full_disk_error
from visiodometry.core.locks import _check_cancelled

_TMP = re.compile(r"\.(?P<pid>\d+)\.(?P<tag>[0-9a-f]{8})\.tmp")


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


# --------------------------------------------------------------------------- staging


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
