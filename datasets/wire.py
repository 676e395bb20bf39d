"""Serialised ROS messages read in place: field offsets, whole streams at once, image fields.

The recording reader (:mod:`visiodometry.datasets.recording`) decodes wheel and pose messages a
stream at
a time instead of one by one: the messages of a stream almost always share one layout (the
same frame id, joint names and array lengths), so once one message is laid out
(:func:`layout`), the numbers of every message that agrees with it byte for byte outside
those numbers sit at the same offsets, and one numpy view reads them all
(:meth:`Layout.matching`, :meth:`Layout.column`). Offsets follow ``rosbags``' own
deserialisers exactly (ROS 1; CDR with its alignment rules), so the values are those
``rosbags`` would give; a message that does not agree is decoded by ``rosbags`` on its own.

:func:`image_fields` reads a ``sensor_msgs/Image``'s fields from its serialised bytes, so
that its pixels can be copied straight out of the storage (one copy, no deserialisation),
with the checks ``rosbags`` makes (string and sequence lengths, terminators, message size).
"""

from __future__ import annotations

import keyword
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

# Basic types: size in bytes and numpy kind (byte order is added per message).
_BASE: dict[str, tuple[int, str]] = {
    "bool": (1, "u1"),
    "byte": (1, "u1"),
    "char": (1, "u1"),
    "int8": (1, "i1"),
    "uint8": (1, "u1"),
    "int16": (2, "i2"),
    "uint16": (2, "u2"),
    "int32": (4, "i4"),
    "uint32": (4, "u4"),
    "int64": (8, "i8"),
    "uint64": (8, "u8"),
    "float32": (4, "f4"),
    "float64": (8, "f8"),
}
_BASE_NODE, _NAME_NODE, _ARRAY_NODE, _SEQUENCE_NODE = 1, 2, 3, 4  # rosbags' Nodetype values


class UnsupportedLayoutError(Exception):
    """The message uses something :func:`layout` does not lay out (decode it on its own)."""


class MalformedMessageError(Exception):
    """The bytes are not a well-formed message of the type (the text says where)."""


@dataclass(frozen=True)
class Leaf:
    """A number, or a run of numbers, of a serialised message: byte offset, dtype, count."""

    offset: int
    dtype: str  # with byte order, e.g. "<f8"
    count: int
    sequence: bool  # a variable-length sequence (count read from the message)


@dataclass(frozen=True)
class Layout:
    """Where the numbers of one serialised message are, and its strings.

    ``leaves`` maps dotted field paths (``header.stamp.sec``, ``position``,
    ``pose.pose.orientation.w``) to their :class:`Leaf`; ``strings`` maps the paths of its
    string fields (and string arrays and sequences) to their values. Every byte that is
    not a number (encapsulation, string lengths and contents, sequence lengths, padding)
    is structure: messages of the same type and size whose structure bytes are equal have
    the same layout, and the same strings.
    """

    size: int
    leaves: dict[str, Leaf]
    strings: dict[str, str | list[str]]
    structure: npt.NDArray[np.bool_]  # (size,) True where a byte is structure
    template: npt.NDArray[np.uint8]  # the structure bytes of the message laid out

    def matching(self, rows: npt.NDArray[np.uint8]) -> npt.NDArray[np.bool_]:
        """Which of ``rows`` (``(n, size)`` message bytes) have exactly this layout."""
        if rows.shape[0] == 0 or rows.shape[1] != self.size:
            return np.zeros(rows.shape[0], dtype=bool)
        return np.asarray((rows[:, self.structure] == self.template).all(axis=1))

    def column(self, rows: npt.NDArray[np.uint8], path: str) -> npt.NDArray[Any]:
        """Field ``path`` of every row, in native byte order: ``(n,)`` for a single number,
        ``(n, count)`` for an array or sequence."""
        leaf = self.leaves[path]
        width = np.dtype(leaf.dtype).itemsize * leaf.count
        raw = np.ascontiguousarray(rows[:, leaf.offset : leaf.offset + width])
        values = raw.view(leaf.dtype).astype(np.dtype(leaf.dtype).newbyteorder("="))
        if leaf.count == 1 and not leaf.sequence:
            return values.reshape(-1)
        return values.reshape(rows.shape[0], leaf.count)


def layout(store: Any, msgtype: str, raw: bytes | memoryview, *, ros1: bool) -> Layout:
    """The :class:`Layout` of one serialised message of ``msgtype`` (types from ``store``,
    a ``rosbags`` typestore: its ROS 1 or CDR serialisation).

    Makes every check ``rosbags``' deserialiser makes (lengths within the message, string
    terminators and UTF-8, sequence counts, the message size; the CDR encapsulation) and
    raises :class:`MalformedMessageError` where one fails, so that a message laid out here
    is one ``rosbags`` reads, to the same values. Raises :class:`UnsupportedLayoutError`
    for types it does not lay out (128-bit floats).
    """
    data = memoryview(raw).cast("B")
    if ros1:
        walk = _Walker(store, data, 0, "<", ros1=True)
    else:
        if len(data) < 4 or bytes(data[:2]) not in (b"\x00\x00", b"\x00\x01"):
            raise MalformedMessageError("invalid or unsupported CDR encapsulation")
        walk = _Walker(store, data, 4, "<" if data[1] & 1 else ">", ros1=False)
    end = walk.message(msgtype, 0, "")
    body = len(data) - walk.base
    if (ros1 and end != body) or (not ros1 and end + 3 < body):
        raise MalformedMessageError(f"message size mismatch for {msgtype!r}")
    structure = np.ones(len(data), dtype=bool)
    for leaf in walk.leaves.values():
        structure[leaf.offset : leaf.offset + np.dtype(leaf.dtype).itemsize * leaf.count] = False
    template = np.frombuffer(data, dtype=np.uint8)[structure].copy()
    return Layout(len(data), walk.leaves, walk.strings, structure, template)


def _base(name: str, order: str) -> tuple[int, str]:
    spec = _BASE.get(name)
    if spec is None:
        raise UnsupportedLayoutError(f"basic type {name!r}")
    size, kind = spec
    return size, (order if size > 1 else "|") + kind


def _fields(store: Any, msgtype: str) -> list[tuple[str, Any]]:
    """A type's fields from the typestore's definitions (``get_msgdef`` would generate
    all of rosbags' serialisers for the type, 2 ms a type), named as rosbags names them."""
    try:
        fields = store.fielddefs[msgtype][1]
    except KeyError as err:
        raise UnsupportedLayoutError(f"unknown type {msgtype!r}") from err
    return [(name + "_" if keyword.iskeyword(name) else name, desc) for name, desc in fields]


def _up(pos: int, n: int) -> int:
    return (pos + n - 1) & -n


class _Walker:
    """Lays out one message as ``rosbags``' generated deserialisers read it: positions
    relative to ``base`` (the CDR body follows a 4-byte encapsulation header); in CDR,
    alignment exactly where those deserialisers align (they track the alignment known at
    each field)."""

    def __init__(self, store: Any, data: memoryview, base: int, order: str, *, ros1: bool):
        self.store, self.data, self.base, self.order, self.ros1 = store, data, base, order, ros1
        self.size = len(data) - base
        self.limit = int(getattr(store, "max_sequence_length", 2**32 - 1))
        self.leaves: dict[str, Leaf] = {}
        self.strings: dict[str, str | list[str]] = {}

    def fields(self, msgtype: str) -> list[tuple[str, Any]]:
        return _fields(self.store, msgtype)

    def u32(self, pos: int) -> int:
        if pos < 0 or pos + 4 > self.size:
            raise MalformedMessageError(f"message ends inside a length at offset {pos}")
        value: int = struct.unpack_from(self.order + "I", self.data, self.base + pos)[0]
        return value

    def number(self, path: str, pos: int, name: str, count: int, sequence: bool) -> int:
        size, dtype = _base(name, self.order if not self.ros1 else "<")
        if pos + size * count > self.size:
            raise MalformedMessageError(f"message ends inside field {path!r}")
        self.leaves[path] = Leaf(self.base + pos, dtype, count, sequence)
        return pos + size * count

    def string(self, pos: int) -> tuple[str, int]:
        n = self.u32(pos)
        end = pos + 4 + n
        if n < (0 if self.ros1 else 1) or end > self.size:
            raise MalformedMessageError(f"invalid string length {n} at offset {pos}")
        if not self.ros1 and self.data[self.base + end - 1] != 0:
            raise MalformedMessageError(f"missing string terminator at offset {end - 1}")
        raw = bytes(self.data[self.base + pos + 4 : self.base + end - (0 if self.ros1 else 1)])
        try:
            return raw.decode(), end
        except UnicodeDecodeError as err:
            raise MalformedMessageError(f"string at offset {pos} is not UTF-8") from err

    def count(self, pos: int, minimum: int) -> tuple[int, int]:
        n = self.u32(pos)
        pos += 4
        if pos + n * minimum > self.size or n > self.limit:
            raise MalformedMessageError(f"invalid sequence length {n} at offset {pos}")
        return n, pos

    def message(self, msgtype: str, pos: int, prefix: str) -> int:
        return (
            self.ros1_message(msgtype, pos, prefix) if self.ros1 else self.cdr(msgtype, pos, prefix)
        )

    def ros1_message(self, msgtype: str, pos: int, prefix: str) -> int:
        for name, (kind, sub) in self.fields(msgtype):
            if name == "structure_needs_at_least_one_member":
                continue
            path = prefix + name
            if kind == _NAME_NODE:
                pos = self.ros1_message(sub, pos, path + ".")
            elif kind == _BASE_NODE:
                if sub[0] == "string":
                    self.strings[path], pos = self.string(pos)
                else:
                    pos = self.number(path, pos, sub[0], 1, False)
            else:  # fixed-length array, or sequence (length first)
                (sk, ss), n = sub
                is_str = sk == _BASE_NODE and ss[0] == "string"
                dynamic = kind != _ARRAY_NODE
                if dynamic:
                    minimum = 4 if is_str else _base(ss[0], "<")[0] if sk == _BASE_NODE else 0
                    n, pos = self.count(pos, minimum)
                if is_str:
                    values = []
                    for _ in range(n):
                        value, pos = self.string(pos)
                        values.append(value)
                    self.strings[path] = values
                elif sk == _BASE_NODE:
                    pos = self.number(path, pos, ss[0], n, dynamic)
                else:
                    for i in range(n):
                        pos = self.ros1_message(ss, pos, f"{path}.{i}.")
        return pos

    def cdr(self, msgtype: str, pos: int, prefix: str) -> int:
        fields = self.fields(msgtype)
        store = self.store
        aligned = 8
        for idx, (name, desc) in enumerate(fields):
            path = prefix + name
            kind, sub = desc
            if kind == _NAME_NODE:
                pos = self.cdr(sub, pos, path + ".")
                aligned = _align_after(desc, store)
            elif kind == _BASE_NODE:
                if sub[0] == "string":
                    self.strings[path], pos = self.string(pos)
                    aligned = 1
                else:
                    pos = self.number(path, pos, sub[0], 1, False)
                    aligned = _base(sub[0], "<")[0]
            elif kind == _ARRAY_NODE:
                inner, length = sub
                sk, ss = inner
                if sk == _BASE_NODE and ss[0] == "string":
                    values = []
                    for i in range(length):
                        if i:
                            pos = _up(pos, 4)
                        value, pos = self.string(pos)
                        values.append(value)
                    self.strings[path] = values
                    aligned = 1
                elif sk == _BASE_NODE:
                    pos = self.number(path, pos, ss[0], length, False)
                    aligned = _base(ss[0], "<")[0]
                else:
                    before, after = _align_of(inner, store), _align_after(inner, store)
                    for i in range(length):
                        if before > after:
                            pos = _up(pos, before)
                        pos = self.cdr(ss, pos, f"{path}.{i}.")
                    aligned = after
            else:
                inner, _ = sub
                sk, ss = inner
                is_str = sk == _BASE_NODE and ss[0] == "string"
                minimum = 5 if is_str else _base(ss[0], "<")[0] if sk == _BASE_NODE else 1
                n, pos = self.count(pos, minimum)
                aligned = 4
                if is_str:
                    values = []
                    for _ in range(n):
                        pos = _up(pos, 4)
                        value, pos = self.string(pos)
                        values.append(value)
                    self.strings[path] = values
                    aligned = 1
                elif sk == _BASE_NODE:
                    before = _align_of(inner, store)
                    if aligned < before and n:
                        pos = _up(pos, before)
                    pos = self.number(path, pos, ss[0], n, True)
                    aligned = before
                else:
                    before = _align_of(inner, store)
                    for i in range(n):
                        pos = _up(pos, before)
                        pos = self.cdr(ss, pos, f"{path}.{i}.")
                    aligned = _align_after(inner, store)
                aligned = min(4, aligned)
            if idx + 1 < len(fields):
                need = _align_of(fields[idx + 1][1], store)
                if aligned < need:
                    pos = _up(pos, need)
                    aligned = need
        return pos


def _align_of(desc: Any, store: Any) -> int:
    """Alignment a field needs before it (rosbags ``serde.utils.align``)."""
    kind, sub = desc
    if kind == _BASE_NODE:
        return 4 if sub[0] == "string" else _base(sub[0], "<")[0]
    if kind == _NAME_NODE:
        return _align_of(_fields(store, sub)[0][1], store)
    if kind == _ARRAY_NODE:
        return _align_of(sub[0], store)
    return 4


def _align_after(desc: Any, store: Any) -> int:
    """Alignment known after a field (rosbags ``serde.utils.align_after``)."""
    kind, sub = desc
    if kind == _BASE_NODE:
        return 1 if sub[0] == "string" else _base(sub[0], "<")[0]
    if kind == _NAME_NODE:
        return _align_after(_fields(store, sub)[-1][1], store)
    if kind == _ARRAY_NODE:
        return _align_after(sub[0], store)
    return min(4, _align_after(sub[0], store))


# --------------------------------------------------------------------------- images


@dataclass(frozen=True)
class ImageFields:
    """The fields of a serialised ``sensor_msgs/Image`` and where its pixel data is."""

    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data_offset: int
    data_size: int


def image_fields(raw: Any, *, ros1: bool) -> ImageFields:
    """The fields of a serialised ``sensor_msgs/Image`` (a buffer of the whole message).

    Raises :class:`MalformedMessageError` where ``rosbags`` would refuse the message: a bad
    CDR encapsulation, a string or the data running past the end, a missing string
    terminator, bytes left over after the data.
    """
    data = memoryview(raw).cast("B")
    size = len(data)
    if ros1:
        order, base = "<", 0
    else:
        if size < 4 or bytes(data[:2]) not in (b"\x00\x00", b"\x00\x01"):
            raise MalformedMessageError("invalid or unsupported CDR encapsulation")
        order, base = ("<" if data[1] & 1 else ">"), 4

    def u32(at: int) -> int:
        if base + at + 4 > size:
            raise MalformedMessageError(f"message of {size} bytes ends inside its fields")
        value: int = struct.unpack_from(order + "I", data, base + at)[0]
        return value

    def string(at: int) -> int:
        n = u32(at)
        end = at + 4 + n
        if base + end > size or (not ros1 and n < 1):
            raise MalformedMessageError(f"invalid string length {n} at offset {at}")
        if not ros1 and data[base + end - 1] != 0:
            raise MalformedMessageError(f"missing string terminator at offset {end - 1}")
        try:
            bytes(data[base + at + 4 : base + end - (0 if ros1 else 1)]).decode()
        except UnicodeDecodeError as err:
            raise MalformedMessageError(f"string at offset {at} is not UTF-8") from err
        return end

    pos = 12 if ros1 else 8  # (seq,) stamp
    pos = string(pos)  # frame_id
    if not ros1:
        pos = _up(pos, 4)
    height, width = u32(pos), u32(pos + 4)
    end = string(pos + 8)
    encoding = bytes(data[base + pos + 12 : base + end - (0 if ros1 else 1)]).decode()
    pos = end
    if base + pos + 1 > size:
        raise MalformedMessageError(f"message of {size} bytes ends inside its fields")
    is_bigendian = int(data[base + pos])
    pos += 1
    if not ros1:
        pos = _up(pos, 4)
    step = u32(pos)
    n = u32(pos + 4)
    start = base + pos + 8
    if start + n > size:
        raise MalformedMessageError(f"invalid sequence length {n} at offset {pos + 4}")
    left = size - (start + n)
    if (ros1 and left) or (not ros1 and left > 3):
        raise MalformedMessageError(f"message size mismatch: {left} bytes after the image data")
    return ImageFields(height, width, encoding, is_bigendian, step, start, n)


class ImageParser:
    """:func:`image_fields` for the images of one stream: a camera's messages share one
    layout (frame id, size, encoding), so when the bytes before the pixel data are those of
    the previous message, its fields are reused without parsing."""

    def __init__(self, *, ros1: bool) -> None:
        self.ros1 = ros1
        # compared: CDR's encapsulation, then everything from the stamp's end (at byte 12:
        # after ROS 1's seq and stamp, or CDR's encapsulation and stamp) to the pixel data
        self._lead = 0 if ros1 else 4
        self._last: ImageFields | None = None
        self._key = b""
        self._head = b""
        self._size = -1

    def fields(self, raw: Any) -> ImageFields:
        """The :class:`ImageFields` of ``raw`` (a buffer of the whole message)."""
        data = memoryview(raw).cast("B")
        last = self._last
        if (
            last is not None
            and len(data) == self._size
            and data[: self._lead] == self._head
            and data[12 : last.data_offset] == self._key
        ):
            return last
        last = image_fields(data, ros1=self.ros1)
        self._last, self._size = last, len(data)
        self._head = bytes(data[: self._lead])
        self._key = bytes(data[12 : last.data_offset])
        return last
