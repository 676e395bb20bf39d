"""Reading the toolkit's text and YAML files, and naming an output a full disk refused.

One place for what every reader needs: a file that is missing, a folder, not UTF-8 or not
valid YAML gives a one-line error naming the file (and the line and column); a write that
fails because the disk, the quota or the file-size limit is full gives a one-line
:class:`~visiodometry.core.errors.OutputError` naming the output.

Numbers in YAML: PyYAML reads YAML 1.1, whose floats need a dot and a signed exponent, so
``3e-1``, ``1e6`` and ``2.5e3`` are read as text there, while YAML 1.2, JSON and the ROS 2
tools (yaml-cpp) read them as numbers. :func:`load_yaml` reads them as numbers, for every
file of the toolkit (rigs, configurations, recording folders): a value written as a plain
number is a number. A quoted value (``"0.3"``) stays text, as in every YAML version; the
readers of numeric keys refuse it and say to write the number without quotes
(:func:`number_text_hint`).
"""

from __future__ import annotations

import errno
import functools
import os
import re
from pathlib import Path
from typing import Any

from visiodometry.core.errors import ConfigError, OutputError, VisiodometryError

# YAML 1.2 core-schema floats with an exponent, which the YAML 1.1 resolver leaves as text
# (every other float form is read alike by both).
_EXPONENT_FLOAT = re.compile(r"^[-+]?(?:\.[0-9]+|[0-9][0-9_]*(?:\.[0-9_]*)?)[eE][-+]?[0-9]+$")
_PLAIN_NUMBER = re.compile(r"^\s*[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?\s*$")


@functools.cache
def yaml_loader() -> type[Any]:
    """PyYAML's safe loader that also reads ``3e-1``, ``1e6``, ``2.5e3`` as numbers (made
    on first use: the command line starts without importing yaml)."""
    import yaml

    class YamlLoader(yaml.SafeLoader):
        pass

    YamlLoader.add_implicit_resolver(
        "tag:yaml.org,2002:float", _EXPONENT_FLOAT, list("-+.0123456789")
    )
    return YamlLoader


def read_text(
    path: str | os.PathLike[str], what: str, *, error: type[VisiodometryError] = ConfigError
) -> str:
    """The UTF-8 text of the ``what`` file at ``path``.

    Raises
    ------
    error
        One line naming the file: not found, a folder, unreadable (the system's reason),
        or not UTF-8 text (the line and column of the first byte that is not).
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise error(f"{p}: {what} file not found") from None
    except IsADirectoryError:
        raise error(f"{p}: is a folder; expected a {what} file") from None
    except OSError as err:
        raise error(f"{p}: cannot read the {what} file ({err.strerror or err})") from err
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        line = data.count(b"\n", 0, err.start) + 1
        column = err.start - (data.rfind(b"\n", 0, err.start) + 1) + 1
        raise error(
            f"{p}: line {line}, column {column}: byte 0x{data[err.start]:02x} is not UTF-8 "
            f"text; expected a {what} file (is it damaged?)"
        ) from err


def load_yaml(
    path: str | os.PathLike[str], what: str, *, error: type[VisiodometryError] = ConfigError
) -> Any:
    """The YAML document of the ``what`` file at ``path``, read with :func:`yaml_loader`.

    Raises ``error`` as :func:`read_text` does, and for text that is not valid YAML (with
    the line, column and problem).
    """
    import yaml

    text = read_text(path, what, error=error)
    try:
        return yaml.load(text, Loader=yaml_loader())
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(err, "problem", None)
        raise error(
            f"{Path(path)}: not valid YAML{where}" + (f" ({problem})" if problem else "")
        ) from err


def number_text_hint(value: Any) -> str:
    """``"; write the number without quotes"`` when ``value`` is text that reads as a
    number (a quoted ``"0.3"``), else ``""``: for messages refusing a numeric key's value."""
    if isinstance(value, str) and _PLAIN_NUMBER.match(value):
        return f"; write the number without quotes ({value.strip()})"
    return ""


_FULL = {
    errno.ENOSPC: "no space left on device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EFBIG: "file too large for the file-size limit (ulimit -f)",
}


def full_disk_error(target: str | os.PathLike[str], err: BaseException) -> OutputError | None:
    """The one-line error of output ``target`` whose writing failed with ``err`` because the
    disk, the quota or the file-size limit is full; ``None`` for any other failure.

    For atomic writers (their partial output is already removed): the message says so, and
    that an existing ``target`` is kept.
    """
    why = _FULL.get(err.errno) if isinstance(err, OSError) and err.errno is not None else None
    return None if why is None else output_error(target, why)


def output_error(target: str | os.PathLike[str], why: str) -> OutputError:
    """``<target>: cannot write it: <why>; the existing <name> is kept`` (or ``nothing was
    written``): the one line of an atomic writer that failed and removed its partial output."""
    p = Path(target)
    kept = f"the existing {p.name} is kept" if p.exists() else "nothing was written"
    return OutputError(f"{p}: cannot write it: {why}; {kept}")
