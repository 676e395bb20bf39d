"""Per-step results on disk: columns appended in blocks, read back as memory maps.

A run makes a few hundred bytes of results per step (shifts, motions, covariances, the
slip detector's table, poses); kept in memory they grow with the recording, about 5 KB per
step with their copies, 0.4 GB per hour. A :class:`Spool` is a folder that holds them
instead: one raw file per column, ``<table>.<column>.bin`` (native byte order, C order,
rows of a fixed shape), appended a block at a time as the rows are made.

Reading back:

* :meth:`SpoolColumns.get` maps a whole column (``numpy.memmap``, copy-on-write): what an
  API caller gets. It costs no resident memory until read; writes to it stay private to
  the array and never reach the file.
* :func:`read_rows` reads rows of such an array from its file into ordinary memory,
  without mapping them: what the toolkit's own passes over a spooled column use. Pages
  read through a map stay resident as long as the map lives, so a pass through the map
  would make the process as large as the column; a pass in blocks of :data:`BLOCK_ROWS`
  rows keeps it flat. For an array that is not mapped from a file, the rows themselves.

A file is only ever appended to, never truncated or rewritten (a map of a shortened file
faults on its lost pages): each table name is taken once per spool
(:meth:`Spool.columns` adds a suffix to a name already taken).
"""

from __future__ import annotations

import math
import mmap
import os
import re
import shutil
import tempfile
import weakref
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import IO, Any, overload

import numpy as np
import numpy.typing as npt

#: Rows per block of the passes over spooled columns (:func:`row_blocks`): the memory of a
#: pass is a block's, whatever the length of the run (so it is small enough that the short
#: runs fill a block too: a minute of 25 fps is 1,500 steps).
BLOCK_ROWS = 1024

_NAME = re.compile(r"[A-Za-z0-9_.-]+")


class Spool:
    """A folder of per-step tables (module docstring), removed when the spool is collected.

    Parameters
    ----------
    within
        The folder to make the spool's own new folder in (made if missing; a command's
        output temporary, say); by default the system's temporary folder. The spool's
        folder is removed, with everything in it, when this object is garbage-collected or
        the interpreter exits, or with ``within``. Arrays mapped from it stay readable
        after that on POSIX systems (a removed file lives on while it is mapped), and
        :func:`read_rows` reads them through their maps then.
    """

    def __init__(self, within: str | os.PathLike[str] | None = None) -> None:
        if within is not None:
            Path(within).mkdir(parents=True, exist_ok=True)
        self.folder = Path(tempfile.mkdtemp(prefix="visiodometry-spool.", dir=within))
        self._taken: set[str] = set()
        self._remove = weakref.finalize(self, shutil.rmtree, str(self.folder), True)

    def _name(self, table: str) -> str:
        if not _NAME.fullmatch(table):
            raise ValueError(f"spool: table name {table!r} is not a plain file name")
        name, k = table, 1
        while name in self._taken:
            k += 1
            name = f"{table}-{k}"
        self._taken.add(name)
        return name

    def columns(self, table: str) -> SpoolColumns:
        """A new table of columns (``table``, or ``table-2``... if that name is taken)."""
        return SpoolColumns(self.folder, self._name(table))

    def strings(self, table: str) -> SpoolStrings:
        """A new column of strings (see :class:`SpoolStrings`)."""
        return SpoolStrings(self.folder, self._name(table))

    def remove(self) -> None:
        """Remove the folder now (arrays already mapped stay readable on POSIX)."""
        self._remove()


def _mapped(path: Path, dtype: np.dtype[Any], shape: tuple[int, ...]) -> npt.NDArray[Any]:
    if shape[0] == 0:
        return np.zeros(shape, dtype=dtype)
    return np.memmap(path, dtype=dtype, mode="c", shape=shape)


class SpoolColumns:
    """Named per-step columns of one table, appended in blocks: the on-disk twin of
    :class:`visiodometry.core.columns.Columns` (same :meth:`add` and :meth:`get`).

    The first block of a column fixes its dtype and row shape; later blocks are cast to
    that dtype and must have that row shape.
    """

    def __init__(self, folder: Path, table: str) -> None:
        self.folder = folder
        self.table = table
        self._files: dict[str, IO[bytes]] = {}
        self._specs: dict[str, tuple[np.dtype[Any], tuple[int, ...]]] = {}
        self._rows: dict[str, int] = {}

    def path(self, key: str) -> Path:
        """The file of column ``key``."""
        return self.folder / f"{self.table}.{key}.bin"

    def add(self, **cols: npt.ArrayLike) -> None:
        """Append one block of rows to each named column."""
        for key, value in cols.items():
            a = np.asarray(value)
            spec = self._specs.get(key)
            if spec is None:
                if not _NAME.fullmatch(key):
                    raise ValueError(f"spool: column name {key!r} is not a plain file name")
                spec = self._specs[key] = (a.dtype, a.shape[1:])
                self._files[key] = open(self.path(key), "wb")  # noqa: SIM115 - kept open
                self._rows[key] = 0
            dtype, tail = spec
            if a.shape[1:] != tail:
                raise ValueError(
                    f"spool: column {self.table}.{key} has rows of shape {tail}, got {a.shape[1:]}"
                )
            self._files[key].write(np.ascontiguousarray(a, dtype=dtype).tobytes())
            self._rows[key] += a.shape[0]

    def rows(self, key: str) -> int:
        """Rows of column ``key`` so far (0 if never added)."""
        return self._rows.get(key, 0)

    def flush(self) -> None:
        """Write what is buffered to the files."""
        for f in self._files.values():
            f.flush()

    def get(self, key: str, tail: tuple[int, ...] = (), dtype: Any = float) -> npt.NDArray[Any]:
        """Column ``key`` as ``(rows, *tail)``, mapped from its file (empty if never added).

        ``tail`` and ``dtype`` must be the column's own (they give the empty column's).
        """
        spec = self._specs.get(key)
        if spec is None:
            return np.zeros((0, *tail), dtype=dtype)
        if spec != (np.dtype(dtype), tuple(tail)):
            raise TypeError(
                f"spool: column {self.table}.{key} holds {spec[0]} rows of shape {spec[1]}, "
                f"not {np.dtype(dtype)} of {tuple(tail)}"
            )
        self._files[key].flush()
        return _mapped(self.path(key), spec[0], (self._rows[key], *spec[1]))

    def read(self, key: str, start: int, stop: int) -> npt.NDArray[Any]:
        """Rows ``start .. stop - 1`` of column ``key`` in ordinary memory (from the file)."""
        dtype, tail = self._specs[key]
        stop = min(stop, self._rows[key])
        start = min(max(start, 0), stop)
        per_row = math.prod(tail)
        if stop == start:
            return np.zeros((0, *tail), dtype=dtype)
        self._files[key].flush()
        out = np.fromfile(
            self.path(key),
            dtype=dtype,
            count=(stop - start) * per_row,
            offset=start * per_row * dtype.itemsize,
        )
        return out.reshape((stop - start, *tail))

    def close(self) -> None:
        """Close the files (what was added stays readable with :meth:`get`)."""
        for f in self._files.values():
            f.close()


def _file_position(arr: npt.NDArray[Any]) -> tuple[str, int] | None:
    """The file and byte offset of the first element of a C-contiguous array mapped from
    a file by ``numpy.memmap`` (a view of one too); ``None`` for any other array."""
    root: Any = arr
    while isinstance(root, np.ndarray) and isinstance(root.base, np.ndarray):
        root = root.base
    if not isinstance(root, np.memmap) or not isinstance(root.base, mmap.mmap):
        return None
    filename = getattr(root, "filename", None)
    if filename is None or not arr.flags.c_contiguous:
        return None
    start = int(arr.__array_interface__["data"][0]) - int(root.__array_interface__["data"][0])
    return str(filename), int(root.offset) + start


def is_mapped(arr: npt.ArrayLike) -> bool:
    """Whether ``arr`` is mapped from a file (a :class:`SpoolColumns` array or a view of one)."""
    return isinstance(arr, np.ndarray) and _file_position(arr) is not None


def read_rows(arr: npt.NDArray[Any], start: int = 0, stop: int | None = None) -> npt.NDArray[Any]:
    """Rows ``start .. stop - 1`` of ``arr`` in ordinary memory (module docstring).

    For an array mapped from a file, read from the file without touching the map; for
    any other array, ``arr[start:stop]`` itself (a view).
    """
    n = arr.shape[0]
    stop = n if stop is None else min(stop, n)
    start = min(max(start, 0), stop)
    where = _file_position(arr)
    if where is None:
        return np.asarray(arr[start:stop])
    tail = arr.shape[1:]
    per_row = math.prod(tail)
    path, offset = where
    count = (stop - start) * per_row
    if count == 0:
        return np.zeros((stop - start, *tail), dtype=arr.dtype)
    try:
        out = np.fromfile(
            path, dtype=arr.dtype, count=count, offset=offset + start * per_row * arr.itemsize
        )
    except FileNotFoundError:  # the spool is gone: its maps still hold the data
        return np.array(arr[start:stop])
    return out.reshape((stop - start, *tail))


def release(arr: npt.NDArray[Any]) -> None:
    """Drop the pages of the map ``arr`` is read from out of this process's resident set
    (they are read from the file again when next used); nothing for other arrays.

    For a map that has not been written to (a write would be lost): after a pass through
    a fresh map that cannot be made with :func:`read_rows` (a check in a constructor).
    """
    root: Any = arr
    while isinstance(root, np.ndarray) and isinstance(root.base, np.ndarray):
        root = root.base
    mapping = getattr(root, "_mmap", None) if isinstance(root, np.memmap) else None
    advice = getattr(mmap, "MADV_DONTNEED", None)
    if isinstance(mapping, mmap.mmap) and advice is not None:
        mapping.madvise(advice)


def count_nonzero(arr: npt.NDArray[Any]) -> int:
    """``numpy.count_nonzero(arr)``, a block of rows at a time with :func:`read_rows`."""
    return sum(int(np.count_nonzero(read_rows(arr, a, b))) for a, b in row_blocks(len(arr)))


def row_blocks(n: int, rows: int | None = None) -> Iterator[tuple[int, int]]:
    """``(start, stop)`` of consecutive blocks of ``rows`` (default :data:`BLOCK_ROWS`)
    covering ``0 .. n - 1``."""
    size = BLOCK_ROWS if rows is None else max(1, int(rows))
    for a in range(0, n, size):
        yield a, min(n, a + size)


class SpoolStrings:
    """A column of strings: UTF-8 text in ``<table>.text.bin``, the end offset of each
    string in ``<table>.ends.bin``; read back as :class:`Strings`."""

    def __init__(self, folder: Path, table: str) -> None:
        self._cols = SpoolColumns(folder, table)
        self._end = 0

    def add(self, strings: Iterable[str]) -> None:
        """Append strings."""
        data = [s.encode("utf-8") for s in strings]
        ends = self._end + np.cumsum([len(d) for d in data], dtype=np.int64)
        self._cols.add(ends=ends.reshape(-1), text=np.frombuffer(b"".join(data), dtype=np.uint8))
        if ends.size:
            self._end = int(ends[-1])

    def get(self) -> Strings:
        """The strings so far, mapped from the files."""
        return Strings(self._cols.get("ends", (), np.int64), self._cols.get("text", (), np.uint8))

    def close(self) -> None:
        """Close the files."""
        self._cols.close()


class Strings(Sequence[str]):
    """A read-only sequence of strings held as UTF-8 ``text`` and end offsets ``ends``
    (string ``k`` is ``text[ends[k - 1]:ends[k]]``, the first from ``begin``)."""

    def __init__(self, ends: npt.NDArray[np.int64], text: npt.NDArray[np.uint8], begin: int = 0):
        self.ends = ends
        self.text = text
        self.begin = int(begin)

    def __len__(self) -> int:
        return int(self.ends.shape[0])

    @overload
    def __getitem__(self, index: int) -> str: ...

    @overload
    def __getitem__(self, index: slice) -> Strings: ...

    def __getitem__(self, index: int | slice) -> str | Strings:
        n = len(self)
        if isinstance(index, slice):
            a, b, step = index.indices(n)
            if step != 1:
                raise ValueError("Strings: only slices with step 1")
            b = max(a, b)
            begin = self.begin if a == 0 else int(self.ends[a - 1])
            return Strings(self.ends[a:b], self.text, begin)
        k = index + n if index < 0 else index
        if not 0 <= k < n:
            raise IndexError("Strings index out of range")
        lo = self.begin if k == 0 else int(self.ends[k - 1])
        return bytes(self.text[lo : int(self.ends[k])]).decode("utf-8")

    def read(self, start: int, stop: int) -> list[str]:
        """Strings ``start .. stop - 1``, read with :func:`read_rows` (not through a map)."""
        stop = min(stop, len(self))
        start = min(max(start, 0), stop)
        if start == stop:
            return []
        lo = self.begin if start == 0 else int(read_rows(self.ends, start - 1, start)[0])
        ends = read_rows(self.ends, start, stop) - lo
        data = bytes(read_rows(self.text, lo, int(lo + ends[-1])))
        bounds = [0, *ends.tolist()]
        return [data[bounds[i] : bounds[i + 1]].decode("utf-8") for i in range(len(ends))]

    def __iter__(self) -> Iterator[str]:
        for a, b in row_blocks(len(self)):
            yield from self.read(a, b)


def read_strings(strings: Sequence[str], start: int, stop: int) -> list[str]:
    """Strings ``start .. stop - 1`` of a :class:`Strings` (without its maps) or a list."""
    if isinstance(strings, Strings):
        return strings.read(start, stop)
    return list(strings[start:stop])
