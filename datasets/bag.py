"""Reading rosbag1 and rosbag2 (sqlite3 or mcap) recordings: :class:`BagRecording`.

The module is a little over 500 lines because it is the one class :class:`BagRecording`,
both its reading paths (through rosbags and directly from storage) side by side.
"""

from __future__ import annotations

from collections.abc import Collection, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.datasets import messages as msgs
from visiodometry.datasets import recording as _recording
from visiodometry.datasets import wire
from visiodometry.datasets.errors import DataError
from visiodometry.datasets.metadata import RecordingMetadata
from visiodometry.datasets.model import Frame, PoseSeries
from visiodometry.datasets.plan import FramePlan, _FrameRows, _Index
from visiodometry.datasets.recording import Recording
from visiodometry.datasets.storage import (
    BLOCK,
    MessageTable,
    Storage,
    StorageError,
    UnsupportedStorageError,
    narrow,
    open_storage,
)
from visiodometry.datasets.stored import _At, _ats, _FirstError, _Located, _Stream, _why
from visiodometry.datasets.summary import Stream
from visiodometry.datasets.topics import _secs, _Where
from visiodometry.datasets.trajectory import yaw_from_quaternion
from visiodometry.datasets.wheel_decoder import _WheelDecoder
from visiodometry.datasets.writers import METADATA_TOPIC


class BagRecording(Recording):
    """A rosbag1 file or rosbag2 folder (sqlite3 or mcap), read through ``rosbags``."""

    def __init__(self, path: Path, format: str, *, bag_paths: list[Path], **kw: Any) -> None:
        super().__init__(path, format, **kw)
        from rosbags.highlevel import AnyReader

        self.ros1 = format == "rosbag1"
        self._direct: Storage | None = None
        self._direct_state = "unopened"  # "unopened", "open" or why it is not used
        self._parsers: dict[str, wire.ImageParser] = {}
        try:
            try:
                # Bags carry their own type definitions; the toolkit's typestore (50 ms to
                # build) is only for those that do not.
                self._reader = AnyReader(bag_paths)
                self._reader.open()
            except Exception:
                self._reader = AnyReader(bag_paths, default_typestore=msgs.typestore(self.ros1))
                self._reader.open()
        except Exception as err:  # rosbags raises many types for damaged files
            hint = {
                "rosbag1": "; an interrupted recording can be repaired with `rosbag reindex`",
                "rosbag2-mcap": "; an interrupted recording can be repaired with `mcap recover`",
            }.get(format, "")
            raise DataError(
                f"{path}: cannot open {format} (truncated or corrupt?): {_why(err)}{hint}"
            ) from err
        self._open = True
        # the reader's own index goes once the storage is read directly (:meth:`_storage`);
        # its types stay, to decode messages
        self._through_rosbags = True
        self._typestore = self._reader.typestore
        self._connections = [
            (int(c.id), str(c.topic), str(c.msgtype)) for c in self._reader.connections
        ]
        self._conns: dict[str, list[Any]] = {}
        counts: dict[str, int] = {}
        types: dict[str, str] = {}
        for c in self._reader.connections:
            self._conns.setdefault(c.topic, []).append(c)
            counts[c.topic] = counts.get(c.topic, 0) + int(c.msgcount)
            types[c.topic] = c.msgtype
        self._streams = [Stream(t, types[t], counts[t]) for t in sorted(counts)]
        if METADATA_TOPIC in self._conns:
            for _, _, raw in self._messages([METADATA_TOPIC], "reading metadata"):
                text = self._deserialize(METADATA_TOPIC, raw, "metadata").data
                self.metadata = RecordingMetadata.from_json(
                    str(text), source=f"{path}: {METADATA_TOPIC}"
                )
        self._resolve()

    def close(self) -> None:
        if self._open:
            self._open = False
            self._release_reader()
            if self._direct is not None:
                self._direct.close()
                self._direct = None

    def _release_reader(self) -> None:
        """Close the ``rosbags`` reader (and free its index of the storage)."""
        if self._through_rosbags:
            self._through_rosbags = False
            self._reader.close()

    def _storage(self) -> Storage | None:
        """Direct access to the storage (:mod:`visiodometry.datasets.storage`), or ``None`` where
        it is
        read through ``rosbags`` (compressed or unindexed storage).

        Where the storage is read directly and its payloads are cheap to read apart (mcap,
        rosbag1), everything is read that way from then on and the ``rosbags`` reader is
        closed: a file indexed once, not twice (the reader's index of a rosbag1 file has an
        object per message, of an mcap file a few per chunk)."""
        if self._direct_state == "unopened":
            try:
                self._direct = open_storage(self.format, self.path, self._connections)
                self._direct_state = "open"
            except UnsupportedStorageError as err:
                self._direct_state = str(err)
            except StorageError as err:
                raise DataError(f"{self.path}: corrupt or truncated storage: {err}") from err
            if _recording._DIRECT and self._direct is not None and self._direct.seekable:
                self._release_reader()
        return self._direct if _recording._DIRECT else None

    def _storage_identity(self) -> tuple[tuple[str, int, int], ...]:
        direct = self._storage()
        return direct.identity() if direct is not None else ()

    def _located(self, plan: FramePlan, camera: int, topic: str) -> Iterator[_At] | None:
        loc = plan.locations
        if loc is None or loc.topics[camera] != topic:
            return None
        direct = self._storage()
        if direct is None or not direct.seekable or direct.identity() != loc.storage:
            return None  # (sqlite3: streaming the topic's rows is faster than row by row)
        return _ats(loc.rows[:, camera])

    def _table(self, store: Storage, topics: Sequence[str], doing: str) -> MessageTable:
        try:
            return store.table(topics)
        except StorageError as err:
            raise DataError(f"{self.path}: corrupt or truncated data while {doing}: {err}") from err

    def _messages(self, topics: Collection[str], doing: str) -> Iterator[tuple[str, int, bytes]]:
        """``(topic, bag time, payload)`` of the messages of ``topics``, in storage order."""
        conns = [c for t in topics for c in self._conns.get(t, [])]
        if not conns:
            return
        if not self._through_rosbags:
            direct = self._direct
            if direct is None:
                raise DataError(f"{self.path}: the recording was closed while {doing}")
            table = self._table(direct, [t for t in topics if t in self._conns], doing)
            every = np.arange(len(table))
            for k, payloads in self._blocks(direct, table, every, doing):
                for r, raw in enumerate(payloads, k):
                    yield table.topics[int(table.topic[r])], int(table.log_ns[r]), raw
            return
        last = ("", 0)
        try:
            for conn, log_ns, raw in self._reader.messages(connections=conns):
                last = (conn.topic, log_ns)
                yield conn.topic, int(log_ns), raw
        except Exception as err:
            where = f" after {last[0]} at bag time {_secs(last[1])}" if last[0] else ""
            raise DataError(
                f"{self.path}: corrupt or truncated data while {doing}{where}: {_why(err)}"
            ) from err

    def _deserialize(self, topic: str, raw: bytes, where: str) -> Any:
        msgtype = self._conns[topic][0].msgtype
        try:
            return self._deserialize_raw(raw, msgtype)
        except Exception as err:
            raise DataError(
                f"{self.path}: {topic} {where}: cannot decode {msgtype}: {_why(err)}"
            ) from err

    def _deserialize_raw(self, raw: bytes, msgtype: str) -> Any:
        """``rosbags``' message of ``raw``, as its reader deserialises it (with the
        reader's types, its errors; the reader may be closed)."""
        from rosbags.highlevel import AnyReaderError
        from rosbags.serde import SerdeError

        try:
            if self.ros1:
                return self._typestore.deserialize_ros1(raw, msgtype)
            return self._typestore.deserialize_cdr(raw, msgtype)
        except SerdeError as err:
            raise AnyReaderError(*err.args) from None

    def _build_index(self) -> _Index:
        direct = self._storage()
        if direct is not None:
            return self._build_index_direct(direct)
        index = _Index()
        store = self._typestore
        types = {s.topic: s.msgtype for s in self._streams}
        headered = {t for t, ty in types.items() if msgs.has_header(store, ty)}
        header_t: dict[str, list[int]] = {t: [] for t in types}
        log_t: dict[str, list[int]] = {t: [] for t in types}
        wheel_topic = self._wheel_topic
        gt_topic = self._gt_topic
        wheel = _WheelDecoder(
            self, wheel_topic, types.get(wheel_topic or ""), self._wheel_joints, index
        )
        gt_t: list[int] = []
        gt_p: list[tuple[float, float, float]] = []
        for topic, log_ns, raw in self._messages(list(types), "indexing"):
            i = len(log_t[topic])
            log_t[topic].append(log_ns)
            if topic in headered:
                try:
                    header_t[topic].append(msgs.raw_header_stamp_ns(raw, self.ros1))
                except (ValueError, IndexError) as err:
                    raise DataError(
                        f"{self.path}: {topic} message {i} (bag time {_secs(log_ns)}): {err}"
                    ) from err
            if topic == wheel_topic:
                wheel.add(i, log_ns, self._deserialize(topic, raw, f"message {i}"))
            elif topic == gt_topic:
                msg = self._deserialize(topic, raw, f"message {i}")
                gt_t.append((msgs.stamp_of(msg) or log_ns) if topic in headered else log_ns)
                gt_p.append(msgs.decode_pose(types[topic], msg))
        self._stamps_into(
            index,
            {t: np.array(v, dtype=np.int64) for t, v in log_t.items()},
            {t: np.array(v, dtype=np.int64) for t, v in header_t.items() if v},
        )
        index.wheels = wheel.samples()
        if gt_topic is not None:
            index.ground_truth = PoseSeries(
                np.array(gt_t, dtype=np.int64), np.array(gt_p).reshape(-1, 3), gt_topic
            )
        return index

    @staticmethod
    def _stamps_into(
        index: _Index,
        log_t: dict[str, npt.NDArray[np.int64]],
        header_t: dict[str, npt.NDArray[np.int64]],
    ) -> None:
        """Each topic's stamps (header stamps where there are, zero ones replaced by bag
        time) and header-to-bag offsets into ``index``."""
        for topic, logs in log_t.items():
            BagRecording._topic_stamps(index, topic, logs, header_t.get(topic))

    @staticmethod
    def _topic_stamps(
        index: _Index,
        topic: str,
        logs: npt.NDArray[np.int64],
        hdr: npt.NDArray[np.int64] | None,
    ) -> None:
        """One topic's stamps and offset into ``index`` (:meth:`_stamps_into`)."""
        if hdr is not None and hdr.size:
            zero = hdr == 0  # an unset stamp: the message is timed by the bag
            index.stamps[topic] = np.where(zero, logs, hdr)
            index.sources[topic] = "bag" if zero.all() else "header"
            if zero.any():
                index.warnings.add(
                    "zero header stamps",
                    f"{topic}: {int(zero.sum())} message(s) with a zero header stamp; "
                    "bag time used for them",
                    int(zero.sum()),
                )
            if not zero.all():
                off = (logs[~zero] - hdr[~zero]) * 1e-6
                index.offsets[topic] = (float(np.median(off)), float(np.abs(off).max()))
        else:
            index.stamps[topic] = logs
            index.sources[topic] = "bag"

    def _build_index_direct(self, direct: Storage) -> _Index:
        """:meth:`_build_index` from the storage's indexes: stamps from each message's first
        bytes, wheel and pose messages decoded a block of messages at a time
        (:mod:`visiodometry.datasets.wire`). The same index and the same first error as the
        message-by-message pass; what it holds of a long recording is its compact index
        (:class:`visiodometry.datasets.storage.MessageTable`, then the rows of the wheel and pose
        topics
        alone while they are decoded) and a block of payloads."""
        index = _Index()
        store = self._typestore
        types = {s.topic: s.msgtype for s in self._streams}
        headered = {t for t, ty in types.items() if msgs.has_header(store, ty)}
        table = self._table(direct, list(types), "indexing")
        errors = _FirstError()
        wheel_topic, gt_topic = self._wheel_topic, self._gt_topic
        decoded: dict[str, tuple[npt.NDArray[np.integer[Any]], MessageTable]] = {}
        for topic in types:
            rows = table.rows(topic)
            logs = table.log_ns[rows]
            hdr = None
            if topic in headered and rows.size:
                short = np.flatnonzero(table.size[rows] < 12)
                if short.size:
                    i = int(short[0])
                    errors.add(
                        int(rows[i]),
                        DataError(
                            f"{self.path}: {topic} message {i} (bag time "
                            f"{_secs(int(logs[i]))}): message of "
                            f"{int(table.size[rows[i]])} bytes is too short for a header"
                        ),
                    )
                hdr = np.empty(rows.size, dtype=np.int64)
                for k in range(0, rows.size, BLOCK):
                    block = table.head[rows[k : k + BLOCK]]
                    hdr[k : k + BLOCK] = msgs.header_stamps_ns(block, self.ros1)
            self._topic_stamps(index, topic, logs, hdr)
            del hdr
            if topic in self._cameras.values():
                index.frames[topic] = _FrameRows(
                    table.source[rows], table.offset[rows], table.size[rows]
                )
            if topic in (wheel_topic, gt_topic):
                decoded[topic] = (narrow(rows, np.int32), table.take(rows))
        del table  # what is left to read: the wheel and pose messages' rows
        wheel = _WheelDecoder(
            self, wheel_topic, types.get(wheel_topic or ""), self._wheel_joints, index
        )
        gt: PoseSeries | None = None
        if wheel_topic is not None:
            at, part = decoded.pop(wheel_topic)
            for k, payloads in self._blocks(direct, part, np.arange(len(part)), "indexing"):
                some = at[k : k + len(payloads)]
                dec = self._stream(wheel_topic, payloads, some, errors, wheel.fields(), k)
                if dec is None:
                    break  # a message cannot be decoded: the error is raised below
                wheel.add_stream(dec, part.log_ns[k : k + len(payloads)], k)
            wheel.finish(part.log_ns)
            del part
        if gt_topic is not None:
            at, part = decoded.pop(gt_topic)
            gt = self._poses_of(gt_topic, direct, part, at, errors)
        errors.raise_first()
        index.wheels = wheel.samples()
        if gt_topic is not None:
            index.ground_truth = gt
        return index

    def _blocks(
        self, direct: Storage, table: MessageTable, rows: npt.NDArray[np.int64], doing: str
    ) -> Iterator[tuple[int, list[bytes]]]:
        """:meth:`visiodometry.datasets.storage.Storage.blocks`, its problems as
        :class:`DataError`."""
        try:
            yield from direct.blocks(table, rows)
        except StorageError as err:
            raise DataError(f"{self.path}: corrupt or truncated data while {doing}: {err}") from err

    def _stream(
        self,
        topic: str,
        payloads: list[bytes],
        rows: npt.NDArray[np.integer[Any]],
        errors: _FirstError,
        fields: Sequence[str],
        first: int = 0,
    ) -> _Stream | None:
        """A block of the messages of one topic (messages ``first``, ... of it, at storage
        rows ``rows``) decoded a layout at a time: ``fields`` of the messages that share a
        layout (:func:`visiodometry.datasets.wire.layout`), the others deserialised on their own.
        The
        first that cannot be goes to ``errors``, at its storage row, and gives ``None``."""
        msgtype = self._conns[topic][0].msgtype
        store = self._typestore
        sizes = np.fromiter(map(len, payloads), dtype=np.int64, count=len(payloads))
        out = _Stream([], [])
        single: list[int] = []
        for size in sorted(set(sizes.tolist())):
            idx = np.flatnonzero(sizes == size)
            head = payloads[int(idx[0])]
            try:
                lay = wire.layout(store, msgtype, head, ros1=self.ros1)
                if any(f not in lay.leaves for f in fields):
                    raise wire.UnsupportedLayoutError(f"no field among {list(fields)}")
            except (wire.MalformedMessageError, wire.UnsupportedLayoutError):
                single.extend(idx.tolist())  # deserialised on their own, errors and all
                continue
            block = np.frombuffer(b"".join([payloads[j] for j in idx.tolist()]), dtype=np.uint8)
            block = block.reshape(idx.size, size)
            same = lay.matching(block)
            single.extend(idx[~same].tolist())
            block = block[same]
            out.groups.append((idx[same], lay.strings, {f: lay.column(block, f) for f in fields}))
        for j in sorted(single):
            try:
                where = f"message {first + j}"
                out.single.append((j, self._deserialize(topic, payloads[j], where)))
            except DataError as err:
                errors.add(int(rows[j]), err)
                return None
        return out

    def _poses_of(
        self,
        topic: str,
        direct: Storage,
        table: MessageTable,
        rows: npt.NDArray[np.integer[Any]],
        errors: _FirstError,
    ) -> PoseSeries:
        """A pose topic's :class:`PoseSeries` from its messages, the rows of ``table`` (at
        storage rows ``rows``; read a block at a time), as :meth:`_build_index` decodes it
        (header stamps, zero ones replaced by bag time)."""
        msgtype = self._conns[topic][0].msgtype
        pre = "pose." if msgtype == msgs.POSE_STAMPED else "pose.pose."
        names = ["position.x", "position.y", *(f"orientation.{c}" for c in "xyzw")]
        fields = ["header.stamp.sec", "header.stamp.nanosec", *(pre + n for n in names)]
        n = len(table)
        stamps = np.zeros(n, dtype=np.int64)
        poses = np.zeros((n, 3))
        for k, payloads in self._blocks(direct, table, np.arange(n), "indexing"):
            dec = self._stream(topic, payloads, rows[k : k + len(payloads)], errors, fields, k)
            if dec is None:
                break  # a message cannot be decoded: the error is raised by the caller
            for idx, _, cols in dec.groups:
                at = idx + k
                stamps[at] = cols[fields[0]].astype(np.int64) * 1_000_000_000 + cols[fields[1]]
                x, y, qx, qy, qz, qw = (cols[f].astype(np.float64) for f in fields[2:])
                poses[at, 0], poses[at, 1] = x, y
                poses[at, 2] = [  # decode_pose's one definition of the heading, per pose
                    yaw_from_quaternion(*q)
                    for q in zip(qx.tolist(), qy.tolist(), qz.tolist(), qw.tolist())
                ]
            for j, msg in dec.single:
                stamps[k + j] = msgs.stamp_of(msg)
                poses[k + j] = msgs.decode_pose(msgtype, msg)
        zero = stamps == 0
        stamps[zero] = table.log_ns[zero]
        return PoseSeries(stamps, poses, topic)

    def _camera_payloads(self, cameras: Sequence[str]) -> Iterator[tuple[int, int, int, Any]]:
        topics = [self._cameras[c] for c in cameras]
        types = {s.topic: s.msgtype for s in self._streams}
        store = self._typestore
        use_header = {t: msgs.has_header(store, types[t]) for t in topics}
        direct = self._storage()
        if direct is not None and direct.seekable:
            yield from self._camera_payloads_direct(direct, topics, use_header)
            return
        pos = {t: i for i, t in enumerate(topics)}
        counter = dict.fromkeys(topics, 0)
        for topic, log_ns, raw in self._messages(topics, "reading frames"):
            i = counter[topic]
            counter[topic] += 1
            stamp = log_ns
            if use_header[topic]:
                try:
                    stamp = msgs.raw_header_stamp_ns(raw, self.ros1) or log_ns
                except (ValueError, IndexError) as err:
                    raise DataError(f"{self.path}: {topic} message {i}: {err}") from err
            yield pos[topic], i, stamp, raw

    def _camera_payloads_direct(
        self, direct: Storage, topics: list[str], use_header: dict[str, bool]
    ) -> Iterator[tuple[int, int, int, Any]]:
        table = self._table(direct, topics, "reading frames")
        msg_i = np.zeros(len(table), dtype=np.int64)
        stamps = table.log_ns.copy()
        short = np.zeros(len(table), dtype=bool)
        for topic in topics:
            rows = table.rows(topic)
            msg_i[rows] = np.arange(rows.size)
            if use_header[topic]:
                hdr = msgs.header_stamps_ns(table.head[rows], self.ros1)
                stamps[rows] = np.where(hdr != 0, hdr, table.log_ns[rows])
                short[rows] = table.size[rows] < 12
        for r, (ci, i, stamp) in enumerate(
            zip(table.topic.tolist(), msg_i.tolist(), stamps.tolist())
        ):
            if short[r]:
                raise DataError(
                    f"{self.path}: {topics[ci]} message {i}: message of {int(table.size[r])} "
                    "bytes is too short for a header"
                )
            yield ci, i, stamp, _Located(table, r)

    def _decode(self, camera: str, payload: Any, where: str | _Where) -> Frame:
        topic = self._cameras[camera]
        msgtype = self._conns[topic][0].msgtype
        if isinstance(payload, _Located):
            payload = _At(
                -1,
                *(
                    int(v[payload.row])
                    for v in (payload.table.source, payload.table.offset, payload.table.size)
                ),
            )
        if isinstance(payload, _At):
            direct = self._direct
            if direct is None:
                raise DataError(f"{self.path}: the recording was closed while reading frames")
            if msgtype == msgs.IMAGE:
                return self._decode_image_direct(direct, topic, payload, where)
            payload = self._read_at(direct, payload, None)
        if msgtype == msgs.IMAGE:
            return self._image(topic, payload, where, owned=False)
        try:
            msg = self._deserialize_raw(payload, msgtype)
        except Exception as err:
            raise DataError(f"{where}: cannot decode {msgtype}: {_why(err)}") from err
        return msgs.decode_frame(msgtype, msg, str(where))

    def _read_at(self, direct: Storage, at: _At, out: npt.NDArray[np.uint8] | None) -> bytes:
        """The payload at ``at``, into ``out`` (exactly its size) or as bytes."""
        try:
            if out is None:
                return direct.read_at(at.source, at.offset, at.size)
            direct.read_into_at(at.source, at.offset, out)
            return b""
        except StorageError as err:
            raise DataError(
                f"{self.path}: corrupt or truncated data while reading frames: {err}"
            ) from err

    def _decode_image_direct(
        self, direct: Storage, topic: str, at: _At, where: str | _Where
    ) -> Frame:
        """A ``sensor_msgs/Image`` read straight into its frame: one copy of the payload
        out of the storage, fields parsed in place
        (:func:`visiodometry.datasets.wire.image_fields`)."""
        buf = np.empty(at.size, dtype=np.uint8)
        self._read_at(direct, at, buf)
        return self._image(topic, buf, where, owned=True)

    def _image(self, topic: str, raw: Any, where: str | _Where, *, owned: bool) -> Frame:
        """A serialised ``sensor_msgs/Image`` as a frame, without deserialising it."""
        parser = self._parsers.get(topic)
        if parser is None:
            parser = self._parsers[topic] = wire.ImageParser(ros1=self.ros1)
        try:
            f = parser.fields(raw)
        except wire.MalformedMessageError as err:
            raise DataError(f"{where}: cannot decode {msgs.IMAGE}: {err}") from err
        data = np.frombuffer(raw, dtype=np.uint8, count=f.data_size, offset=f.data_offset)
        return msgs.image_from_data(
            f.encoding, f.height, f.width, f.step, f.is_bigendian, data, where, owned=owned
        )

    def _read_poses(self, topic: str) -> PoseSeries:
        msgtype = self._conns[topic][0].msgtype
        stamps, poses = [], []
        header = msgs.has_header(self._typestore, msgtype)
        for i, (_, log_ns, raw) in enumerate(self._messages([topic], f"reading {topic}")):
            msg = self._deserialize(topic, raw, f"message {i}")
            stamps.append(msgs.stamp_of(msg) if header else log_ns)
            poses.append(msgs.decode_pose(msgtype, msg))
        if stamps and all(s == 0 for s in stamps):
            stamps = [log for _, log, _ in self._messages([topic], f"reading {topic}")]
        return PoseSeries(np.array(stamps, dtype=np.int64), np.array(poses).reshape(-1, 3), topic)
