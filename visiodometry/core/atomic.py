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

The module is the public face of four: :mod:`visiodometry.core.claim` (claims, kinds, the
marker), :mod:`visiodometry.core.staging` (temporaries, the paths never replaced),
:mod:`visiodometry.core.locks` (the run's command line, signals held, advisory locks) and the
plain writers here (:func:`atomic_file`, :func:`atomic_dir`, :func:`write_text_atomic`).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

from visiodometry.core.claim import (
    MARKER,
    MARKER_FORMAT,
    Output,
    OutputKind,
    _describe,
    claim_output,
    read_marker,
)
from visiodometry.core.errors import OutputError
from visiodometry.core.fileio import full_disk_error
from visiodometry.core.locks import cancel_outputs, command_line, running_command, signals_held
from visiodometry.core.staging import (
    _absolute,
    _Staging,
    forbidden_reason,
    remove_stale_temporaries,
)

__all__ = [
    "MARKER",
    "MARKER_FORMAT",
    "Output",
    "OutputKind",
    "atomic_dir",
    "atomic_file",
    "cancel_outputs",
    "claim_output",
    "command_line",
    "forbidden_reason",
    "read_marker",
    "remove_stale_temporaries",
    "running_command",
    "signals_held",
    "write_text_atomic",
]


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
def _staged(staging: _Staging) -> Iterator[None]:
    """Discard ``staging`` unless the block commits it; an ``OSError`` of a full disk or a
    size limit becomes the one-line :class:`OutputError` naming the output."""
    try:
        yield
    except OSError as err:
        staging.discard()
        if (full := full_disk_error(staging.shown, err)) is not None:
            raise full from err
        raise
    finally:
        staging.discard()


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
    with _staged(staging):
        yield tmp
        with signals_held():
            if suffix:
                os.replace(tmp, staging.path)
            if staging.target.is_dir():
                raise OutputError(f"{staging.shown}: is a folder now; expected a file path")
            staging.commit()


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a fresh temporary folder for ``path``; on success it replaces ``path``.

    An existing folder is moved aside first and deleted only after the new one is in place,
    so at every moment either the old or the new result is complete. A file, or a path
    :func:`forbidden_reason` names, is refused. Commands claim their outputs with
    :func:`claim_output` instead.
    """
    staging = _plain(path, folder=True)
    with _staged(staging):
        staging.path.mkdir()
        yield staging.path
        with signals_held():
            staging.commit()


def write_text_atomic(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_file(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
