"""Claiming an output at the start of a run: the kinds of output and the marker that
recognises an earlier one, the checks of what is at the path, and :class:`Output`, which holds
the path locked and staged until it is committed (the rules are those of
:mod:`visiodometry.core.atomic`)."""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from visiodometry.core.errors import OutputError, option_name
from visiodometry.core.fileio import full_disk_error
from visiodometry.core.locks import _lock, _now, _unlock, command_line, signals_held
from visiodometry.core.staging import (
    _absolute,
    _Staging,
    _within,
    forbidden_reason,
    remove_stale_temporaries,
)

#: Name of the marker file in every folder output.
MARKER = ".visiodometry-output.json"
#: Format of the marker file.
MARKER_FORMAT = "visiodometry-output/1"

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
