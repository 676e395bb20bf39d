"""Direct reading of rosbag1 and rosbag2 (mcap, sqlite3) storage through its own indexes.

What :mod:`visiodometry.datasets.recording` reads for its index pass and its frames, without a pass
over
the data: where each message of some topics is, with its log time and its first
:data:`HEAD` bytes (where a header stamp is), as a :class:`MessageTable` of small arrays in
the order the ``rosbags`` reader yields the messages; and single payloads read straight
into arrays. Built from the storage's indexes: mcap chunk and message indexes, rosbag1
chunk-info and index-data records, the sqlite3 ``messages`` table. Image payloads are never
read to index a recording (a 388 MB recording is indexed by reading about 1 MB).

Only uncompressed storage is read here: :func:`open_storage` raises
:class:`UnsupportedStorageError` for compressed chunks, files or messages and for unindexed
files, and the recording reads those through ``rosbags`` instead. Damage to the structure
(an index pointing at something that is not the message it names, a record running past
its chunk or the file) raises :class:`StorageError`. mcap chunk checksums are not
verified: checksumming costs more than reading the whole file (0.2 s for 388 MB), and a
damaged payload byte changes a value, not the structure; ``rosbags`` verifies them where a
recording is read through it.
"""

from __future__ import annotations

import os
import struct
from array import array
from collections.abc import Collection, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePath
from typing import Any, cast

import numpy as np
import numpy.typing as npt

from visiodometry.core.fileio import load_yaml

HEAD = 12  # payload bytes kept per message: a ROS 1 or CDR header stamp ends at byte 12
BLOCK = 1024  # messages handled at a time where a pass would otherwise hold all of them

IntArray = npt.NDArray[np.int64]
ByteArray = npt.NDArray[np.uint8]
AnyInt = npt.NDArray[np.integer[Any]]


class StorageError(Exception):
    """The storage's structure is damaged (the text says what and where)."""


class UnsupportedStorageError(Exception):
    """Storage this module does not read (the text says why): read it through rosbags."""


def narrow(values: AnyInt, *dtypes: type[np.integer[Any]]) -> AnyInt:
    """``values`` in the first of ``dtypes`` (else int64) that holds each of them exactly:
    an index of a long recording in as few bytes a message as its numbers need."""
    lo = int(values.min()) if values.size else 0
    hi = int(values.max()) if values.size else 0
    for dt in dtypes:
        info = np.iinfo(dt)
        if info.min <= lo and hi <= info.max:
            return values.astype(dt, copy=False)
    return values.astype(np.int64, copy=False)


@dataclass(frozen=True)
class MessageTable:
    """Where the messages of some topics are, in the order ``rosbags`` yields them.

    Row ``r``: topic ``topics[topic[r]]``, log time ``log_ns[r]``, payload of ``size[r]``
    bytes at ``offset[r]`` of storage file ``source[r]`` (sqlite3: the row id), and
    ``head[r]`` its first :data:`HEAD` bytes (zero past the payload's end). Columns are as
    narrow as their values allow (:func:`narrow`): about 35 bytes a message.
    """

    topics: tuple[str, ...]
    topic: AnyInt
    log_ns: IntArray
    source: AnyInt
    offset: IntArray
    size: AnyInt
    head: ByteArray

    def __len__(self) -> int:
        return int(self.topic.size)

    def rows(self, topic: str) -> IntArray:
        """Rows of ``topic``, in order."""
        if topic not in self.topics:
            return np.zeros(0, dtype=np.int64)
        return np.flatnonzero(self.topic == self.topics.index(topic))

    def take(self, rows: AnyInt) -> MessageTable:
        """The table of ``rows`` alone, without their first bytes (what reading their
        payloads needs: a wheel topic's rows, say, once the stamps are known)."""
        return MessageTable(
            self.topics,
            self.topic[rows],
            self.log_ns[rows],
            self.source[rows],
            self.offset[rows],
            self.size[rows],
            np.zeros((len(rows), 0), dtype=np.uint8),
        )


@dataclass
class _Part:
    """Rows of a table, made a block at a time (see :func:`_table`)."""

    topic: AnyInt
    log_ns: IntArray
    source: AnyInt
    offset: IntArray
    size: AnyInt
    head: ByteArray


def _part(
    topic: AnyInt, log_ns: AnyInt, source: int, offset: AnyInt, size: AnyInt, head: ByteArray
) -> _Part:
    head = np.array(head, dtype=np.uint8)  # its own (compact) array, not a view of a block
    head[np.arange(HEAD)[None, :] >= size[:, None]] = 0
    return _Part(
        narrow(topic, np.uint8, np.uint16),
        np.asarray(log_ns, dtype=np.int64),
        np.full(topic.size, source, dtype=np.uint16),
        np.asarray(offset, dtype=np.int64),
        narrow(size, np.uint32),
        head,
    )


_COLUMNS = ("topic", "log_ns", "source", "offset", "size", "head")


def _concat(parts: list[_Part]) -> _Part:
    """The rows of ``parts`` in one, joined a column at a time and emptying ``parts`` (so
    that a long recording's rows are held about once, not twice, while they are joined)."""
    if len(parts) == 1:
        return parts.pop()
    cols: dict[str, Any] = {}
    for f in _COLUMNS:
        cols[f] = np.concatenate([getattr(p, f) for p in parts])
        for p in parts:
            setattr(p, f, None)
    parts.clear()
    return _Part(
        narrow(cols["topic"], np.uint8, np.uint16),
        cols["log_ns"],
        narrow(cols["source"], np.uint16),
        cols["offset"],
        narrow(cols["size"], np.uint32),
        cols["head"],
    )


def _sort(part: _Part, order: IntArray) -> _Part:
    """``part``'s rows put in ``order``, a column at a time."""
    for f in _COLUMNS:
        setattr(part, f, getattr(part, f)[order])
    return part


def _table(topics: Sequence[str], parts: list[_Part]) -> MessageTable:
    """The table of ``parts`` (one per storage file, in file order)."""
    if not parts:
        z = np.zeros(0, dtype=np.int64)
        return MessageTable(
            tuple(topics),
            z.astype(np.uint8),
            z,
            z.astype(np.uint16),
            z,
            z.astype(np.uint32),
            np.zeros((0, HEAD), dtype=np.uint8),
        )
    p = _concat(parts)
    return MessageTable(tuple(topics), p.topic, p.log_ns, p.source, p.offset, p.size, p.head)


class Storage:
    """Direct access to the messages of a recording's storage files (see the module)."""

    paths: list[Path]

    seekable = True  # single payloads are cheap to read apart (not so in sqlite3: stream them)

    def table(self, topics: Sequence[str]) -> MessageTable:
        """The messages of ``topics`` (their payloads are read apart: :meth:`blocks`)."""
        raise NotImplementedError

    def blocks(self, table: MessageTable, rows: IntArray) -> Iterator[tuple[int, list[bytes]]]:
        """Whole payloads of ``rows``, :data:`BLOCK` at a time: ``(position in rows of the
        block's first, their payloads)``, so that a pass over a long recording's messages
        holds a block of them at once, not all."""
        for k in range(0, rows.size, BLOCK):
            yield k, self.read_many(table, rows[k : k + BLOCK])

    def read_at(self, source: int, offset: int, size: int) -> bytes:
        """The payload of ``size`` bytes at ``offset`` of storage file ``source`` (as in a
        :class:`MessageTable`)."""
        raise NotImplementedError

    def read_into_at(self, source: int, offset: int, out: ByteArray) -> None:
        """The payload at ``offset`` of file ``source`` into ``out`` (exactly its size)."""
        out[:] = np.frombuffer(self.read_at(source, offset, out.size), dtype=np.uint8)

    def read(self, table: MessageTable, row: int) -> bytes:
        """The payload of row ``row``."""
        return self.read_at(int(table.source[row]), int(table.offset[row]), int(table.size[row]))

    def read_many(self, table: MessageTable, rows: IntArray) -> list[bytes]:
        """Whole payloads of ``rows``."""
        return [self.read(table, int(r)) for r in rows]

    def identity(self) -> tuple[tuple[str, int, int], ...]:
        """``(path, size, modification time in ns)`` of each storage file."""
        out = []
        for p in self.paths:
            st = os.stat(p)
            out.append((str(p), int(st.st_size), int(st.st_mtime_ns)))
        return tuple(out)

    def close(self) -> None:
        """Release the files."""


def open_storage(format: str, path: Path, connections: Sequence[tuple[int, str, str]]) -> Storage:
    """Direct access to a recording opened by ``rosbags`` as ``format`` (``rosbag1``,
    ``rosbag2-mcap``, ``rosbag2-sqlite3``) at ``path`` (the ``.bag`` file or the rosbag2
    folder); ``connections`` are the reader's ``(id, topic, msgtype)``.

    Raises :class:`UnsupportedStorageError` for storage to read through ``rosbags`` and
    :class:`StorageError` for damaged storage.
    """
    if format == "rosbag1":
        return Bag1Storage(path, connections)
    files = _rosbag2_files(path)
    if format == "rosbag2-mcap":
        return McapStorage(files, connections)
    if format == "rosbag2-sqlite3":
        return Sqlite3Storage(files, connections)
    raise UnsupportedStorageError(f"storage {format!r}")


ROSBAG2_STORAGES = ("mcap", "sqlite3")
# the keys every rosbag2 metadata version has (and the rosbags reader needs)
ROSBAG2_KEYS = (
    "version",
    "duration",
    "starting_time",
    "message_count",
    "topics_with_message_count",
)


@dataclass(frozen=True)
class Rosbag2Metadata:
    """What the toolkit needs of a rosbag2 folder's ``metadata.yaml``."""

    storage: str  # one of ROSBAG2_STORAGES
    files: tuple[Path, ...]  # the storage files, in the folder
    compression_mode: str  # "" or "none" when uncompressed


def read_rosbag2_metadata(path: Path) -> Rosbag2Metadata:
    """The ``metadata.yaml`` of the rosbag2 folder ``path``, checked: one place for every
    reader of it.

    Raises
    ------
    visiodometry.datasets.errors.DataError
        One line naming the file and the key (as written in it) that is missing or
        malformed: an empty file, no ``rosbag2_bagfile_information``, a storage other than
        mcap or sqlite3, storage files that are not listed or not in the folder.
    """
    from visiodometry.datasets.errors import DataError

    meta = path / "metadata.yaml"
    doc = load_yaml(meta, "rosbag2 metadata", error=DataError)
    repair = "rebuild it with `ros2 bag reindex`"
    if doc is None:
        raise DataError(f"{meta}: empty; expected a rosbag2 bag's metadata ({repair})")
    info = doc.get("rosbag2_bagfile_information") if isinstance(doc, dict) else None
    if not isinstance(info, dict):
        raise DataError(
            f"{meta}: rosbag2_bagfile_information: missing or not a mapping; expected a "
            f"rosbag2 bag's metadata ({repair})"
        )
    for key in ROSBAG2_KEYS:
        if key not in info:
            raise DataError(f"{meta}: rosbag2_bagfile_information.{key}: missing ({repair})")
    key = "rosbag2_bagfile_information.storage_identifier"
    storage = info.get("storage_identifier")
    if storage not in ROSBAG2_STORAGES:
        got = "missing" if storage is None else f"got {storage!r}"
        raise DataError(f"{meta}: {key}: {got}; expected one of {list(ROSBAG2_STORAGES)}")
    key = "rosbag2_bagfile_information.relative_file_paths"
    names = info.get("relative_file_paths")
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise DataError(
            f"{meta}: {key}: expected the list of the bag's storage files, got {names!r}"
        )
    files = tuple(path / PurePath(n).name for n in names)
    for name, file in zip(names, files):
        if not file.is_file():
            raise DataError(f"{meta}: {key}: {name!r} is not in {path}")
    _check_counts(meta, info)
    mode = info.get("compression_mode") or ""
    if not isinstance(mode, str):
        raise DataError(
            f"{meta}: rosbag2_bagfile_information.compression_mode: expected text, got {mode!r}"
        )
    return Rosbag2Metadata(str(storage), files, mode.lower())


def _check_counts(meta: Path, info: dict[str, Any]) -> None:
    """The numbers and topics of ``rosbag2_bagfile_information`` that the readers use:
    counts and nanoseconds are integers, each topic has a name and a type."""
    from visiodometry.datasets.errors import DataError

    def integer(value: Any, key: str, what: str) -> None:
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise DataError(
                f"{meta}: rosbag2_bagfile_information.{key}: expected {what} (an integer "
                f">= 0), got {value!r} (rebuild it with `ros2 bag reindex`)"
            )

    integer(info.get("message_count"), "message_count", "the number of messages")
    for key, inner in (("duration", "nanoseconds"), ("starting_time", "nanoseconds_since_epoch")):
        node = info.get(key)
        integer(
            node.get(inner) if isinstance(node, dict) else node, f"{key}.{inner}", "nanoseconds"
        )
    topics = info.get("topics_with_message_count")
    if not isinstance(topics, list):
        raise DataError(
            f"{meta}: rosbag2_bagfile_information.topics_with_message_count: expected a list "
            f"of topics, got {topics!r}"
        )
    for i, entry in enumerate(topics):
        key = f"topics_with_message_count[{i}]"
        node = entry.get("topic_metadata") if isinstance(entry, dict) else None
        if not isinstance(node, dict) or not all(
            isinstance(node.get(k), str) for k in ("name", "type", "serialization_format")
        ):
            raise DataError(
                f"{meta}: rosbag2_bagfile_information.{key}.topic_metadata: expected a "
                f"mapping with the topic's name, type and serialization_format, got {node!r}"
            )
        integer(entry.get("message_count"), f"{key}.message_count", "the number of messages")


def _check_rows(rows: Sequence[tuple[Any, ...]]) -> None:
    """Rows of the sqlite3 ``messages`` table as the writers make them: the row id, the topic
    id, the timestamp and the size integers, the data (where selected) a BLOB; a damaged
    database can hold a NULL or a text there."""
    for r in rows:
        if not all(isinstance(v, int) for v in r[:4]) or not isinstance(r[4], (bytes, type(None))):
            raise StorageError(
                f"message row {r[0]!r}: expected integer id, topic_id, timestamp and size and "
                f"BLOB data, got {tuple(type(v).__name__ for v in r)}"
            )


def _rosbag2_files(path: Path) -> list[Path]:
    info = read_rosbag2_metadata(path)
    if info.compression_mode not in ("", "none"):
        raise UnsupportedStorageError(f"compression mode {info.compression_mode!r}")
    return list(info.files)


def _wanted(
    connections: Sequence[tuple[int, str, str]], topics: Collection[str]
) -> dict[str, set[str]]:
    want: dict[str, set[str]] = {}
    for _, topic, msgtype in connections:
        if topic in topics:
            want.setdefault(topic, set()).add(msgtype)
    return want


# =========================================================================== files


class _FileStorage(Storage):
    """Storage in plain files, read with ``pread`` (no mapping: a mapped file's touched
    pages would count in the resident set, and readahead maps whole neighbourhoods)."""

    def __init__(self, paths: Sequence[Path]) -> None:
        self.paths = list(paths)
        self._files = []
        try:
            for p in self.paths:
                self._files.append(open(p, "rb", buffering=0))  # noqa: SIM115 (closed in close)
        except OSError as err:
            self.close()
            raise StorageError(f"cannot open {err.filename}: {err.strerror}") from err
        self._fds = [f.fileno() for f in self._files]
        self.sizes = [os.fstat(fd).st_size for fd in self._fds]

    def close(self) -> None:
        for f in self._files:
            f.close()
        self._files = []

    def _pread(self, src: int, n: int, offset: int) -> bytes:
        if hasattr(os, "pread"):
            return os.pread(self._fds[src], n, offset)
        f = self._files[src]  # pragma: no cover (platforms without pread)
        f.seek(offset)
        return f.read(n) or b""

    def _exact(self, src: int, n: int, offset: int, what: str) -> bytes:
        data = self._pread(src, n, offset) if n > 0 else b""
        if len(data) != n:
            raise StorageError(
                f"{what}: expected {n} bytes at byte {offset}, the file ends at {self.sizes[src]}"
            )
        return data

    def _gather(self, src: int, offsets: AnyInt, width: int) -> ByteArray:
        """``width`` bytes at each of ``offsets`` (zero past the end of the file)."""
        fd = self._fds[src]
        pread = os.pread if hasattr(os, "pread") else None
        if pread is None:  # pragma: no cover
            parts = [self._pread(src, width, o) for o in offsets.tolist()]
        else:
            parts = [pread(fd, width, o) for o in offsets.tolist()]
        blob = b"".join(parts)
        if len(blob) != width * len(parts):
            blob = b"".join(p.ljust(width, b"\0") for p in parts)
        return np.frombuffer(blob, dtype=np.uint8).reshape(len(parts), width)

    def read_at(self, source: int, offset: int, size: int) -> bytes:
        return self._exact(source, size, offset, "message payload")

    def read_into_at(self, source: int, offset: int, out: ByteArray) -> None:
        src, size = source, out.size
        if hasattr(os, "preadv"):
            got = os.preadv(self._fds[src], [cast(Any, out)], offset) if size else 0
            if got != size:
                raise StorageError(
                    f"message payload: expected {size} bytes at byte {offset}, "
                    f"the file ends at {self.sizes[src]}"
                )
        else:  # pragma: no cover
            out[:] = np.frombuffer(self.read_at(source, offset, size), dtype=np.uint8)


def _u32(data: bytes, pos: int) -> int:
    value: int = struct.unpack_from("<I", data, pos)[0]
    return value


def _u64(data: bytes, pos: int) -> int:
    value: int = struct.unpack_from("<Q", data, pos)[0]
    return value


def _column(rows: ByteArray, start: int, dtype: str) -> IntArray:
    width = np.dtype(dtype).itemsize
    return (
        np.ascontiguousarray(rows[:, start : start + width])
        .view(dtype)
        .reshape(-1)
        .astype(np.int64)
    )


# =========================================================================== mcap

_MCAP_MAGIC = b"\x89MCAP0\r\n"
_CHUNK_INDEX = np.dtype([("channel", "<u2"), ("offset", "<u8")])  # a chunk index's map


@dataclass(frozen=True)
class _McapChunks:
    """The chunk indexes of an mcap file's summary, as arrays: one row per chunk, in file
    order (``start_ns``, ``end_ns``, ``offset``, ``length``, ``index_length``,
    ``uncompressed``), and one row per message index of a chunk (``index_chunk``, the
    chunk's row; ``index_channel``; ``index_offset``, where it is in the file), in the order
    the chunk indexes list them. About 60 bytes a chunk (a chunk holds a few images)."""

    start_ns: IntArray
    end_ns: IntArray
    offset: IntArray
    length: IntArray
    index_length: IntArray
    uncompressed: IntArray
    index_chunk: AnyInt
    index_channel: AnyInt
    index_offset: IntArray

    def __len__(self) -> int:
        return int(self.offset.size)

    def index_offsets(self, chunk: int) -> dict[int, int]:
        """Channel -> file offset of chunk ``chunk``'s message indexes, in index order."""
        sel = np.flatnonzero(self.index_chunk == chunk)
        return dict(zip(self.index_channel[sel].tolist(), self.index_offset[sel].tolist()))


class McapStorage(_FileStorage):
    """rosbag2 mcap files: the summary's chunk indexes, then each chunk's message indexes."""

    def __init__(self, paths: Sequence[Path], connections: Sequence[tuple[int, str, str]]) -> None:
        super().__init__(paths)
        self.connections = list(connections)
        try:
            self._summaries = [self._summary(i) for i in range(len(self.paths))]
        except (StorageError, UnsupportedStorageError):
            self.close()
            raise
        except (struct.error, ValueError, IndexError, UnicodeDecodeError) as err:
            self.close()
            raise StorageError(f"unreadable mcap summary: {err}") from err

    def _summary(self, src: int) -> tuple[dict[int, tuple[str, str]], _McapChunks]:
        size = self.sizes[src]
        if size < 8 + 37:
            raise StorageError(f"{self.paths[src].name}: too short for an mcap file")
        tail = self._exact(src, 37, size - 37, "mcap footer")
        if tail[-8:] != _MCAP_MAGIC or tail[0] != 0x02:
            raise StorageError(f"{self.paths[src].name}: invalid mcap footer")
        start, offsets = struct.unpack_from("<QQ", tail, 9)
        if not start:
            raise UnsupportedStorageError("mcap file without a summary")
        end = offsets or size - 37
        if not 8 <= start <= end <= size - 37:
            raise StorageError(f"{self.paths[src].name}: summary offsets out of the file")
        data = self._exact(src, end - start, start, "mcap summary")
        schemas: dict[int, str] = {}
        channels: dict[int, tuple[str, int]] = {}
        fields = array("q")  # per chunk: t0, t1, offset, length, index length, uncompressed
        maps = bytearray()  # the chunks' message index maps (channel u16, offset u64 each)
        owner = array("i")  # the chunk of each map entry
        packed: set[str] = set()
        pos = 0
        while pos + 9 <= len(data):
            op, n = data[pos], _u64(data, pos + 1)
            body = data[pos + 9 : pos + 9 + n]
            if len(body) != n:
                raise StorageError(f"{self.paths[src].name}: summary record runs past its end")
            pos += 9 + n
            if op == 0x03:
                sid, name = struct.unpack_from("<H", body, 0)[0], _string(body, 2)[0]
                schemas[sid] = name
            elif op == 0x04:
                cid, sid = struct.unpack_from("<HH", body, 0)
                channels[cid] = (_string(body, 4)[0], sid)
            elif op == 0x08:
                t0, t1, offset, length = struct.unpack_from("<QQQQ", body, 0)
                nmap = _u32(body, 32)
                entries = body[36 : 36 + nmap]
                if len(entries) % _CHUNK_INDEX.itemsize:
                    raise struct.error(
                        "iterative unpacking requires a buffer of a multiple of 10 bytes"
                    )
                p = 36 + nmap
                index_length = _u64(body, p)
                compression, p = _string(body, p + 8)
                _, uncompressed = struct.unpack_from("<QQ", body, p)
                owner.extend([len(fields) // 6] * (len(entries) // _CHUNK_INDEX.itemsize))
                maps += entries
                fields.extend((t0, t1, offset, length, index_length, uncompressed))
                if compression:
                    packed.add(compression)
        if not fields and channels:
            raise UnsupportedStorageError("mcap file without chunk indexes")
        if packed:
            raise UnsupportedStorageError(f"compressed ({', '.join(sorted(packed))}) mcap chunks")
        named = {cid: (topic, schemas.get(sid, "")) for cid, (topic, sid) in channels.items()}
        cols = np.frombuffer(fields, dtype=np.int64).reshape(-1, 6)
        order = np.argsort(cols[:, 2], kind="stable")  # by file position
        rank = np.empty(order.size, dtype=np.int64)
        rank[order] = np.arange(order.size)
        index = np.frombuffer(bytes(maps), dtype=_CHUNK_INDEX)
        chunk_of = rank[np.frombuffer(owner, dtype=np.int32)] if index.size else rank[:0]
        by_chunk = np.argsort(chunk_of, kind="stable")  # each chunk's maps in their order
        c = [np.ascontiguousarray(cols[order, k]) for k in range(6)]
        return named, _McapChunks(
            c[0],
            c[1],
            c[2],
            c[3],
            c[4],
            c[5],
            narrow(chunk_of[by_chunk], np.int32),
            index["channel"][by_chunk].astype(np.uint16),
            index["offset"][by_chunk].astype(np.int64),
        )

    def table(self, topics: Sequence[str]) -> MessageTable:
        want = _wanted(self.connections, topics)
        order = {t: k for k, t in enumerate(topics)}
        parts = []
        for src, (channels, chunks) in enumerate(self._summaries):
            mine = {cid: order[t] for cid, (t, ty) in channels.items() if ty in want.get(t, ())}
            if mine:
                part = self._file_table(src, mine, chunks)
                if part is not None:
                    parts.append(part)
        return _table(topics, parts)

    def _file_table(self, src: int, mine: dict[int, int], chunks: _McapChunks) -> _Part | None:
        """The rows of file ``src``'s channels ``mine`` (channel -> topic), read a block of
        chunks at a time; the first message (in table order) whose record is not what its
        index says is the error."""
        name = self.paths[src].name
        used = np.flatnonzero(np.isin(chunks.index_channel, list(mine)))
        if not used.size:
            return None
        blobs: list[bytes] = []  # message index entries (log time, offset in the chunk)
        meta: list[tuple[int, ...]] = []  # count, topic, channel, data start, end, t0, t1
        pending = 0
        parts: list[_Part] = []
        worst: list[tuple[int, int, int]] = []  # (log time, position, channel) of a bad one
        bounds = np.flatnonzero(np.diff(chunks.index_chunk[used])) + 1
        for group in np.split(used, bounds):
            c = int(chunks.index_chunk[group[0]])
            offset, length = int(chunks.offset[c]), int(chunks.length[c])
            uncompressed = int(chunks.uncompressed[c])
            record = self._exact(src, 9 + 40, offset, f"{name}: chunk")
            if record[0] != 0x06 or _u64(record, 41) != uncompressed:
                raise StorageError(
                    f"{name}: the chunk index points at byte {offset}, "
                    "which is not an uncompressed chunk"
                )
            data_at = offset + 9 + 40  # the chunk record's fields, then its records
            region_at = offset + length
            region = self._exact(
                src, int(chunks.index_length[c]), region_at, f"{name}: message index"
            )
            for cid, off in zip(
                chunks.index_channel[group].tolist(), chunks.index_offset[group].tolist()
            ):
                rel = off - region_at
                if not 0 <= rel <= len(region) - 15 or region[rel] != 0x07:
                    raise StorageError(f"{name}: message index at byte {off} is not one")
                if struct.unpack_from("<H", region, rel + 9)[0] != cid:
                    raise StorageError(f"{name}: message index at byte {off} names another channel")
                nbytes = _u32(region, rel + 11)
                if rel + 15 + nbytes > len(region) or nbytes % 16:
                    raise StorageError(f"{name}: message index at byte {off} runs past its end")
                end = data_at + uncompressed
                t0, t1 = int(chunks.start_ns[c]), int(chunks.end_ns[c])
                # a block at a time, however many messages a chunk holds
                for a in range(rel + 15, rel + 15 + nbytes, 16 * BLOCK):
                    b = min(a + 16 * BLOCK, rel + 15 + nbytes)
                    blobs.append(region[a:b])
                    meta.append(((b - a) // 16, mine[cid], cid, data_at, end, t0, t1))
                    pending += (b - a) // 16
                    if pending >= BLOCK:
                        parts.append(self._records(src, blobs, meta, worst))
                        blobs, meta, pending = [], [], 0
        if meta:
            parts.append(self._records(src, blobs, meta, worst))
        if worst:
            log, at, chan = min(worst)
            raise StorageError(
                f"{name}: the message index points at byte {at}, which is not a "
                f"message of channel {chan} at log time {log}"
            )
        part = _concat(parts)
        # log time, then file position: rosbags' merge of the chunks
        return _sort(part, np.lexsort((part.offset, part.log_ns)))

    def _records(
        self,
        src: int,
        blobs: list[bytes],
        meta: list[tuple[int, ...]],
        worst: list[tuple[int, int, int]],
    ) -> _Part:
        """The rows of a block of message index entries, their records read and checked
        (the earliest bad one goes to ``worst``)."""
        m = np.array(meta, dtype=np.int64)
        m = np.repeat(m, m[:, 0], axis=0)
        entries = np.frombuffer(b"".join(blobs), dtype="<u8").reshape(-1, 2).astype(np.int64)
        keep = (entries[:, 0] >= m[:, 5]) & (entries[:, 0] <= m[:, 6])  # as rosbags reads chunks
        entries, m = entries[keep], m[keep]
        log, at, topic, chan, stop = (
            entries[:, 0],
            m[:, 3] + entries[:, 1],
            m[:, 1],
            m[:, 2],
            m[:, 4],
        )
        rec = self._gather(src, at, 31 + HEAD)
        length = _column(rec, 1, "<u8")
        ok = (
            (rec[:, 0] == 0x05)
            & (_column(rec, 9, "<u2") == chan)
            & (_column(rec, 15, "<u8") == log)
            & (length >= 22)
            & (at + 9 + length <= stop)
        )
        if not ok.all():
            bad = np.flatnonzero(~ok)
            first = bad[np.lexsort((at[bad], log[bad]))[0]]
            worst.append((int(log[first]), int(at[first]), int(chan[first])))
            length = np.where(ok, length, 22)
        return _part(topic, log, src, at + 31, length - 22, rec[:, 31:])


def _string(data: bytes, pos: int) -> tuple[str, int]:
    n = _u32(data, pos)
    end = pos + 4 + n
    if end > len(data):
        raise StorageError(f"string at byte {pos} runs past its record")
    return data[pos + 4 : end].decode(), end


# =========================================================================== rosbag1

_BAG_MAGIC = b"#ROSBAG V2.0\n"
_OP_MSGDATA, _OP_INDEX, _OP_CHUNK, _OP_CHUNK_INFO, _OP_CONNECTION = 2, 4, 5, 6, 7


def _header(data: bytes, pos: int, what: str) -> tuple[dict[str, bytes], int]:
    """A rosbag1 record header at ``pos``: its fields and where the header ends."""
    if pos + 4 > len(data):
        raise StorageError(f"{what}: record header runs past the end")
    n = _u32(data, pos)
    end = pos + 4 + n
    if end > len(data):
        raise StorageError(f"{what}: record header runs past the end")
    fields: dict[str, bytes] = {}
    p = pos + 4
    while p < end:
        size = _u32(data, p)
        name, sep, value = data[p + 4 : p + 4 + size].partition(b"=")
        if not sep or p + 4 + size > end:
            raise StorageError(f"{what}: malformed record header field")
        fields[name.decode(errors="replace")] = value
        p += 4 + size
    return fields, end


def _field_int(fields: dict[str, bytes], key: str, fmt: str, what: str) -> int:
    try:
        value: int = struct.unpack(fmt, fields[key])[0]
    except (KeyError, struct.error) as err:
        raise StorageError(f"{what}: no valid {key!r} field") from err
    return value


class Bag1Storage(_FileStorage):
    """A rosbag1 v2.0 file: chunk-info records, then each chunk's index-data records."""

    _WIDTH = 96  # bytes read at each message record: its header, data length, first bytes

    def __init__(self, path: Path, connections: Sequence[tuple[int, str, str]]) -> None:
        super().__init__([path])
        self.connections = list(connections)
        try:
            self._chunks = self._read_index()
        except (StorageError, UnsupportedStorageError):
            self.close()
            raise
        except (struct.error, ValueError, IndexError) as err:
            self.close()
            raise StorageError(f"unreadable rosbag1 index: {err}") from err

    def _read_index(self) -> list[tuple[int, int, dict[int, int]]]:
        """``(data position, data size, {connection: count})`` of each chunk, in index order."""
        what = self.paths[0].name
        start = self._pread(0, 4096, 0)
        if not start.startswith(_BAG_MAGIC):
            raise StorageError(f"{what}: not a rosbag 2.0 file")
        fields, _ = _header(start, len(_BAG_MAGIC), f"{what}: bag header")
        index_pos = _field_int(fields, "index_pos", "<Q", what)
        conn_count = _field_int(fields, "conn_count", "<I", what)
        chunk_count = _field_int(fields, "chunk_count", "<I", what)
        if not chunk_count:
            return []
        index = self._exact(0, self.sizes[0] - index_pos, index_pos, f"{what}: index")
        pos = 0
        for _ in range(conn_count):
            _, p = _header(index, pos, f"{what}: connection record")
            _, p = _header(index, p, f"{what}: connection record")
            pos = p
        infos = []
        for _ in range(chunk_count):
            fields, p = _header(index, pos, f"{what}: chunk info")
            if fields.get("op") != bytes([_OP_CHUNK_INFO]):
                raise StorageError(
                    f"{what}: expected a chunk info record at byte {index_pos + pos}"
                )
            chunk_pos = _field_int(fields, "chunk_pos", "<Q", what)
            count = _field_int(fields, "count", "<I", what)
            n = _u32(index, p)
            body = index[p + 4 : p + 4 + n]
            if len(body) != n or n != 8 * count:
                raise StorageError(
                    f"{what}: chunk info at byte {index_pos + pos} runs past its end"
                )
            infos.append((chunk_pos, dict(struct.iter_unpack("<II", body))))
            pos = p + 4 + n
        chunks = []
        for chunk_pos, counts in infos:
            head = self._pread(0, 4096, chunk_pos)
            fields, p = _header(head, 0, f"{what}: chunk at byte {chunk_pos}")
            if fields.get("op") != bytes([_OP_CHUNK]) or p + 4 > len(head):
                raise StorageError(f"{what}: expected a chunk record at byte {chunk_pos}")
            compression = fields.get("compression", b"").decode(errors="replace")
            if compression != "none":
                raise UnsupportedStorageError(f"compressed ({compression}) rosbag1 chunks")
            chunks.append((chunk_pos + p + 4, _u32(head, p), counts))
        return chunks

    def table(self, topics: Sequence[str]) -> MessageTable:
        what = self.paths[0].name
        order = {t: k for k, t in enumerate(topics)}
        # the reader's connection order within the request, as rosbags merges them
        conns = [(cid, t) for t in topics for cid, ct, _ in self.connections if ct == t]
        rank = {cid: r for r, (cid, _) in enumerate(conns)}
        topic_of = {cid: order[t] for cid, t in conns}
        blobs: list[bytes] = []  # index entries (time sec, nsec, offset in the chunk)
        meta: list[tuple[int, ...]] = []  # count, rank, data start, data end, topic, connection
        pending = 0
        cols: list[list[AnyInt]] = []  # a block of chunks' entries at a time
        fast = _IndexHeader()
        for data_at, data_size, counts in self._chunks:
            if not any(c in rank for c in counts):
                continue
            index_at = data_at + data_size
            need = sum(4 + 64 + 4 + 12 * n for n in counts.values())
            region = self._pread(0, need, index_at)
            pos = 0
            for _ in range(len(counts)):
                conn, count, p = fast.read(
                    region, pos, f"{what}: index data at byte {index_at + pos}"
                )
                n = _u32(region, p)
                if n != 12 * count or p + 4 + n > len(region):
                    raise StorageError(
                        f"{what}: index data at byte {index_at + pos} runs past its end"
                    )
                if conn in rank:
                    # a block at a time, however many messages a chunk holds
                    for a in range(p + 4, p + 4 + n, 12 * BLOCK):
                        b = min(a + 12 * BLOCK, p + 4 + n)
                        blobs.append(region[a:b])
                        tail = (rank[conn], data_at, index_at, topic_of[conn], conn)
                        meta.append(((b - a) // 12, *tail))
                        pending += (b - a) // 12
                        if pending >= BLOCK:
                            cols.append(self._entries(blobs, meta))
                            blobs, meta, pending = [], [], 0
                pos = p + 4 + n
        if meta:
            cols.append(self._entries(blobs, meta))
        if not cols:
            return _table(topics, [])
        joined: list[AnyInt] = []  # a column at a time, each block's freed as it is joined
        for k in range(6):
            joined.append(np.concatenate([c[k] for c in cols]))
            for c in cols:
                c[k] = joined[-1][:0]
        cols.clear()
        # rosbags merges the connections' time-sorted indexes: by time, then connection
        srt = np.lexsort((np.arange(joined[0].size), joined[5], joined[0]))
        joined.pop()
        for k in range(5):
            joined[k] = joined[k][srt]
        del srt
        time, at, stop, topic, chan = joined
        parts = []
        faults: list[tuple[tuple[int, ...], StorageError]] = []
        templates: dict[int, tuple[Any, ...] | None] = {}
        for k in range(0, time.size, BLOCK):
            s = slice(k, k + BLOCK)
            offset, size, head = self._records(
                k, time[s], at[s], stop[s], chan[s], templates, faults
            )
            parts.append(_part(topic[s], time[s], 0, offset, size, head))
        if faults:
            raise min(faults, key=lambda f: f[0])[1]
        return _table(topics, [_concat(parts)])

    @staticmethod
    def _entries(blobs: list[bytes], meta: list[tuple[int, ...]]) -> list[AnyInt]:
        """Time, record position, chunk data end, topic, connection and connection rank of
        each index entry of a block of chunks, in entry order."""
        m = np.array(meta, dtype=np.int64)
        m = np.repeat(m, m[:, 0], axis=0)
        e = np.frombuffer(b"".join(blobs), dtype="<u4").reshape(-1, 3).astype(np.int64)
        time = e[:, 0] * 1_000_000_000 + e[:, 1]
        return [
            time,
            m[:, 2] + e[:, 2],
            m[:, 3],
            narrow(m[:, 4], np.uint8, np.uint16),
            narrow(m[:, 5], np.uint16, np.uint32),
            narrow(m[:, 1], np.uint8, np.uint16),
        ]

    def _records(
        self,
        first: int,
        time: AnyInt,
        at: AnyInt,
        end: AnyInt,
        conn: AnyInt,
        templates: dict[int, tuple[Any, ...] | None],
        faults: list[tuple[tuple[int, ...], StorageError]],
    ) -> tuple[IntArray, IntArray, ByteArray]:
        """Payload offsets, sizes and first bytes of a block of the message records at
        ``at`` (rows ``first``, ... of the table).

        Records are read by the layout of the first record of their header length
        (``templates``, kept across the blocks), those of another layout the general way.
        The problems go to ``faults`` keyed as the records of all blocks read at once would
        meet them: by header length, then row, before those of records read the general way.
        """
        what = self.paths[0].name
        w = self._WIDTH
        rec = self._gather(0, at, w)
        hl = _column(rec, 0, "<u4")
        offset = np.zeros(at.size, dtype=np.int64)
        size = np.zeros(at.size, dtype=np.int64)
        head = np.zeros((at.size, HEAD), dtype=np.uint8)
        slow = np.zeros(at.size, dtype=bool)
        for h in sorted(set(hl.tolist())):
            idx = np.flatnonzero(hl == h)
            if h not in templates:
                templates[h] = None
                if 8 + h + HEAD <= w:
                    try:
                        templates[h] = self._template(rec[idx[0], :w], h, int(at[idx[0]]))
                    except StorageError as err:
                        faults.append(((0, h, -1), err))
            template = templates[h]
            if template is None:
                slow[idx] = True
                continue
            (c0, t0), structure, want = template
            part = rec[idx, : 4 + h][:, structure]
            same = (part == want).all(axis=1)
            slow[idx[~same]] = True
            idx = idx[same]
            got_conn = _column(rec[idx], c0, "<u4")
            secs, nsecs = _column(rec[idx], t0, "<u4"), _column(rec[idx], t0 + 4, "<u4")
            got_time = secs * 1_000_000_000 + nsecs
            offset[idx] = at[idx] + 8 + h
            size[idx] = _column(rec[idx], 4 + h, "<u4")
            head[idx] = rec[idx, 8 + h : 8 + h + HEAD]
            bad = (got_conn != conn[idx]) | (got_time != time[idx])
            bad |= offset[idx] + size[idx] > end[idx]
            if bad.any():
                i = int(idx[np.flatnonzero(bad)[0]])
                faults.append(
                    (
                        (0, h, first + i),
                        StorageError(
                            f"{what}: the index points at byte {int(at[i])}, which is not a "
                            f"message of connection {int(conn[i])} at time {int(time[i])} "
                            "within its chunk"
                        ),
                    )
                )
        if faults:
            return offset, size, head  # the error is known: it comes before these records
        for i in np.flatnonzero(slow).tolist():
            try:
                offset[i], size[i], head[i] = self._record(int(at[i]), int(end[i]), int(conn[i]))
            except StorageError as err:
                faults.append(((1, first + i), err))
                break
        return offset, size, head

    def _template(
        self, first: ByteArray, h: int, at: int
    ) -> tuple[tuple[int, int], npt.NDArray[np.bool_], ByteArray] | None:
        """The layout of message records of header length ``h`` like ``first`` (read at
        ``at``): where the connection and time are, which bytes are structure and their
        values; ``None`` where such records are to be read the general way."""
        what = self.paths[0].name
        record = bytes(first)
        fields, _ = _header(record, 0, f"{what}: message at byte {at}")
        where = _field_slots(record, h)
        if fields.get("op") != bytes([_OP_MSGDATA]) or "conn" not in where or "time" not in where:
            return None
        (c0, c1), (t0, t1) = where["conn"], where["time"]
        if c1 - c0 != 4 or t1 - t0 != 8:
            return None
        structure = np.ones(4 + h, dtype=bool)
        structure[c0:c1] = structure[t0:t1] = False
        return (c0, t0), structure, np.array(first[: 4 + h][structure])

    def _record(self, at: int, end: int, conn: int) -> tuple[int, int, ByteArray]:
        """One message record the general way (connection records may come before it)."""
        what = self.paths[0].name
        pos = at
        while True:
            hl = _u32(self._exact(0, 4, pos, what), 0)
            block = self._exact(0, 4 + hl + 4, pos, what)
            fields, p = _header(block, 0, f"{what}: record at byte {pos}")
            n = _u32(block, p)
            if fields.get("op") != bytes([_OP_CONNECTION]):
                break
            pos += p + 4 + n
        if fields.get("op") != bytes([_OP_MSGDATA]):
            raise StorageError(f"{what}: expected message data at byte {pos}")
        if _field_int(fields, "conn", "<I", what) != conn or pos + p + 4 + n > end:
            raise StorageError(f"{what}: the index points at byte {at}, not a message of its own")
        first = self._pread(0, min(n, HEAD), pos + p + 4)
        head = np.zeros(HEAD, dtype=np.uint8)
        head[: len(first)] = np.frombuffer(first, dtype=np.uint8)
        return pos + p + 4, n, head


class _IndexHeader:
    """Reads rosbag1 index-data record headers; after the first, by its layout (they are
    alike: the same fields in the same order), falling back to the general parse."""

    def __init__(self) -> None:
        self.template: bytes = b""
        self.slots: tuple[int, int] = (0, 0)

    def read(self, data: bytes, pos: int, what: str) -> tuple[int, int, int]:
        """``(connection, count, end of the header)`` of the record at ``pos``."""
        t = self.template
        if t:
            c, n = self.slots
            a, b = min(c, n), max(c, n)
            seg = data[pos : pos + len(t)]
            if (
                len(seg) == len(t)
                and seg[:a] == t[:a]
                and seg[a + 4 : b] == t[a + 4 : b]
                and seg[b + 4 :] == t[b + 4 :]
            ):
                return _u32(seg, c), _u32(seg, n), pos + len(t)
        fields, end = _header(data, pos, what)
        if fields.get("op") != bytes([_OP_INDEX]) or end + 4 > len(data):
            raise StorageError(f"{what}: expected an index data record")
        if fields.get("ver") != struct.pack("<I", 1):
            raise StorageError(f"{what}: index data version {fields.get('ver')!r} is not 1")
        conn = _field_int(fields, "conn", "<I", what)
        count = _field_int(fields, "count", "<I", what)
        slots = _field_slots(data[pos:end], end - pos - 4)
        if slots.get("conn", (0, 0))[1] - slots.get("conn", (0, 0))[0] == 4 and (
            slots.get("count", (0, 0))[1] - slots.get("count", (0, 0))[0] == 4
        ):
            self.template = data[pos:end]
            self.slots = (slots["conn"][0], slots["count"][0])
        return conn, count, end


def _field_slots(record: bytes, header_len: int) -> dict[str, tuple[int, int]]:
    """Where each header field's value is in a record (from its start)."""
    out: dict[str, tuple[int, int]] = {}
    p = 4
    while p < 4 + header_len:
        size = _u32(record, p)
        name, sep, _ = record[p + 4 : p + 4 + size].partition(b"=")
        if not sep:
            break
        start = p + 4 + len(name) + 1
        out[name.decode(errors="replace")] = (start, p + 4 + size)
        p += 4 + size
    return out


# =========================================================================== sqlite3


class Sqlite3Storage(Storage):
    """rosbag2 sqlite3 files: the ``messages`` table, payloads through blob reads."""

    _SMALL = 2048  # payloads up to this size come with the table query; larger are read apart
    seekable = False

    def __init__(self, paths: Sequence[Path], connections: Sequence[tuple[int, str, str]]) -> None:
        import sqlite3

        self._sqlite = sqlite3
        self.paths = list(paths)
        self.connections = list(connections)
        self._dbs: list[Any] = []
        try:
            for p in self.paths:
                uri = Path(p).absolute().as_uri() + "?mode=ro&immutable=1"
                db = sqlite3.connect(uri, uri=True, check_same_thread=False)
                self._dbs.append(db)
            self._topics = [
                {
                    int(i): (str(n), str(t))
                    for i, n, t in db.execute("SELECT id, name, type FROM topics")
                }
                for db in self._dbs
            ]
        except sqlite3.Error as err:
            self.close()
            raise StorageError(f"unreadable sqlite3 database: {err}") from err

    def close(self) -> None:
        for db in self._dbs:
            db.close()
        self._dbs = []

    def table(self, topics: Sequence[str]) -> MessageTable:
        want = _wanted(self.connections, topics)
        order = {t: k for k, t in enumerate(topics)}
        parts = []
        try:
            for src, db in enumerate(self._dbs):
                ids = {
                    i: order[n] for i, (n, t) in self._topics[src].items() if t in want.get(n, ())
                }
                if not ids:
                    continue
                marks = ",".join("?" * len(ids))
                cursor = db.execute(
                    "SELECT id, topic_id, timestamp, length(data), CASE "
                    f"WHEN length(data) <= {self._SMALL} THEN substr(data, 1, {HEAD}) END "
                    f"FROM messages WHERE topic_id IN ({marks})",
                    list(ids),
                )
                blocks = []
                while rows := cursor.fetchmany(BLOCK):
                    _check_rows(rows)
                    firsts = [
                        self._blob(src, r[0], 0, HEAD) if r[4] is None else bytes(r[4])
                        for r in rows
                    ]
                    blob = b"".join(f.ljust(HEAD, b"\0") for f in firsts)
                    blocks.append(
                        _part(
                            np.array([ids[r[1]] for r in rows], dtype=np.int64),
                            np.array([r[2] for r in rows], dtype=np.int64),
                            src,
                            np.array([r[0] for r in rows], dtype=np.int64),
                            np.array([r[3] for r in rows], dtype=np.int64),
                            np.frombuffer(blob, dtype=np.uint8).reshape(len(rows), HEAD),
                        )
                    )
                if blocks:
                    part = _concat(blocks)
                    # rosbags: ORDER BY timestamp (ties in row order)
                    parts.append(_sort(part, np.lexsort((part.offset, part.log_ns))))
        except self._sqlite.Error as err:
            raise StorageError(f"unreadable sqlite3 messages: {err}") from err
        return _table(topics, parts)

    def _blob(self, src: int, rowid: int, start: int, length: int) -> bytes:
        db = self._dbs[src]
        if hasattr(db, "blobopen"):
            with db.blobopen("messages", "data", rowid, readonly=True) as blob:
                blob.seek(start)
                data: bytes = blob.read(length)
                return data
        row = db.execute(  # pragma: no cover (Python < 3.11)
            "SELECT substr(data, ?, ?) FROM messages WHERE id = ?", (start + 1, length, rowid)
        ).fetchone()
        return bytes(row[0]) if row else b""  # pragma: no cover

    def read_at(self, source: int, offset: int, size: int) -> bytes:
        try:
            data = self._blob(source, offset, 0, size)
        except self._sqlite.Error as err:
            raise StorageError(f"unreadable sqlite3 message {offset}: {err}") from err
        if len(data) != size:
            raise StorageError(f"sqlite3 message {offset} has changed size")
        return data

    def read_many(self, table: MessageTable, rows: IntArray) -> list[bytes]:
        got: dict[tuple[int, int], bytes] = {}
        try:
            for src in sorted(set(table.source[rows].tolist())):
                ids = table.offset[rows[table.source[rows] == src]].tolist()
                for k in range(0, len(ids), 500):  # SQLite limits the number of parameters
                    part = ids[k : k + 500]
                    marks = ",".join("?" * len(part))
                    query = f"SELECT id, data FROM messages WHERE id IN ({marks})"
                    for rid, data in self._dbs[src].execute(query, part):
                        got[(src, int(rid))] = bytes(data)
            return [got[(int(table.source[r]), int(table.offset[r]))] for r in rows.tolist()]
        except (self._sqlite.Error, KeyError) as err:
            raise StorageError(f"unreadable sqlite3 messages: {err}") from err
