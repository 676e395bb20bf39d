"""Direct storage reading (visiodometry.datasets.storage, visiodometry.datasets.wire) against the
rosbags path.

The oracle is the message-by-message reading through rosbags (``recording._DIRECT = False``):
on recordings with every irregularity the readers handle (dropped and duplicate frames, zero
header stamps, NaN and missing wheel joints, messages of several layouts, colour and padded
images), the direct path must give the same summary, warnings, stamps, wheel samples, ground
truth and frames, bit for bit, and the same first error on bad messages.
"""

from __future__ import annotations

import dataclasses
import os
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import CompressionMode, StoragePlugin
from rosbags.rosbag2 import Writer as Writer2

import visiodometry.datasets.recording as recording
from visiodometry.datasets import DataError, RecordingWriter, open_recording, wire
from visiodometry.datasets import messages as msgs
from visiodometry.datasets.storage import HEAD

T0 = 1_700_000_000_000_000_000
PERIOD = 40_000_000
BAG_FORMATS = ["mcap", "sqlite3", "bag1"]


def target(tmp_path: Path, fmt: str, name: str = "rec") -> Path:
    return tmp_path / (name + ".bag" if fmt == "bag1" else name)


def writer(path: Path, fmt: str, *, compress: bool = False) -> Any:
    if fmt == "bag1":
        w1 = Writer1(path)
        if compress:
            w1.set_compression(Writer1.CompressionFormat.LZ4)
        return w1
    plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
    w2 = Writer2(path, version=9, storage_plugin=plugin)
    if compress:
        from rosbags.rosbag2 import CompressionFormat

        mode = CompressionMode.STORAGE if fmt == "mcap" else CompressionMode.MESSAGE
        w2.set_compression(mode, CompressionFormat.ZSTD)
    return w2


def write_bag(
    path: Path, fmt: str, items: list[tuple[str, str, int, Any]], *, compress: bool = False
) -> None:
    """Messages ``(topic, msgtype, log_ns, message or raw bytes)`` in the given order."""
    ros1 = fmt == "bag1"
    store = msgs.typestore(ros1)
    conns: dict[str, Any] = {}
    with writer(path, fmt, compress=compress) as w:
        for topic, msgtype, log_ns, msg in items:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=store)
            if isinstance(msg, bytes):
                data: Any = msg
            else:
                data = (
                    store.serialize_ros1(msg, msgtype)
                    if ros1
                    else store.serialize_cdr(msg, msgtype)
                )
            w.write(conns[topic], log_ns, data)


def joint_msg(store: Any, t: int, names: list[str], values: list[float], frame: str = "") -> Any:
    return store.types[msgs.JOINT_STATE](
        header=msgs._header(store, t, frame, 0),
        name=names,
        position=np.array(values, dtype=float),
        velocity=np.array(values[:1], dtype=float),
        effort=np.zeros(0),
    )


def messy_items(fmt: str) -> list[tuple[str, str, int, Any]]:
    """Two cameras (a dropped frame, a duplicate, zero stamps, a colour camera with padded
    rows), JointState wheels of three layouts with a NaN and a missing joint, PoseStamped
    ground truth, odometry, and the toolkit's metadata."""
    store = msgs.typestore(fmt == "bag1")
    rng = np.random.default_rng(5)
    items: list[tuple[str, str, int, Any]] = []
    n = 16
    for k in range(n):
        t = T0 + k * PERIOD
        if k != 5:
            img = rng.integers(0, 255, (6, 8), dtype=np.uint8)
            stamp = 0 if k in (2, 3) else t
            frame = "cam" if k < 9 else "camera_left_optical"  # the layout changes mid-stream
            msg = msgs.image_msg(store, stamp, frame, img, seq=k)
            items.append(("/camera/left/image_raw", msgs.IMAGE, t + 2_000_000, msg))
        copies = 2 if k == 8 else 1  # a duplicate frame
        for _ in range(copies):
            colour = rng.integers(0, 255, (6, 7, 3), dtype=np.uint8)
            rows = np.concatenate([colour.reshape(6, 21), np.zeros((6, 11), np.uint8)], axis=1)
            img_msg = store.types[msgs.IMAGE](
                header=msgs._header(store, t + 1_000_000, "right", k),
                height=6,
                width=7,
                encoding="bgr8",
                is_bigendian=0,
                step=32,
                data=rows.reshape(-1),
            )
            items.append(("/camera/right/image_raw", msgs.IMAGE, t + 3_000_000, img_msg))
        for j in range(2):
            tw = t + j * PERIOD // 2
            names = ["left_wheel_joint", "right_wheel_joint"]
            vals = [0.01 * k + j, -0.02 * k - j]
            if k == 6 and j == 1:
                vals[0] = float("nan")
            if k == 10:
                names, vals = ["caster", *names], [9.0, *vals]  # another layout
            if k == 12 and j == 0:
                names, vals = ["left_wheel_joint", "other"], vals  # right joint missing
            frame = "base" if k != 13 else "base_link"
            items.append(
                (
                    "/joint_states",
                    msgs.JOINT_STATE,
                    tw + 500_000,
                    joint_msg(store, tw, names, vals, frame),
                )
            )
        items.append(
            ("/ground_truth/pose", msgs.POSE_STAMPED, t + 4_000_000, pose_msg(store, t, k))
        )
        items.append(("/odom", msgs.ODOMETRY, t + 4_000_000, odom_msg(store, t, k)))
    return sorted(items, key=lambda x: x[2])


def pose_msg(store: Any, t: int, k: int) -> Any:
    T = store.types
    yaw = 0.3 * k - 2.0
    return T[msgs.POSE_STAMPED](
        header=msgs._header(store, t, "world", k),
        pose=pose(store, float(k), 2.0 * k, yaw),
    )


def pose(store: Any, x: float, y: float, yaw: float) -> Any:
    T = store.types
    return T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.5),
        orientation=T["geometry_msgs/msg/Quaternion"](
            x=0.01, y=-0.02, z=np.sin(yaw / 2), w=np.cos(yaw / 2)
        ),
    )


def odom_msg(store: Any, t: int, k: int) -> Any:
    T = store.types
    vec = T["geometry_msgs/msg/Vector3"](x=0.1 * k, y=0.0, z=0.0)
    return T[msgs.ODOMETRY](
        header=msgs._header(store, t, "odom", k),
        child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=pose(store, 0.5 * k, -1.0, 0.1 * k), covariance=np.arange(36.0) * k
        ),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=vec, angular=vec), covariance=np.zeros(36)
        ),
    )


def everything(path: Path) -> dict[str, Any]:
    """All a recording yields, read one way."""
    with open_recording(path) as rec:
        out: dict[str, Any] = {"summary": str(rec.summary())}
        out["direct"] = rec._direct_state  # type: ignore[attr-defined]
        index = rec._index
        assert index is not None
        out["stamps"] = {t: a.tolist() for t, a in index.stamps.items()}
        out["sources"], out["offsets"] = dict(index.sources), dict(index.offsets)
        w = rec.wheels
        assert w is not None
        out["wheels"] = (w.stamps_ns.tolist(), w.left.tolist(), w.right.tolist(), w.names)
        gt = rec.ground_truth
        assert gt is not None
        out["gt"] = (gt.stamps_ns.tolist(), gt.poses.tolist())
        odom = rec.poses("/odom")
        out["odom"] = (odom.stamps_ns.tolist(), odom.poses.tolist())
        out["sets"] = [
            (fs.index, fs.stamps_ns, [f.tolist() for f in fs.frames], fs.skipped) for fs in rec
        ]
        plan = rec.frame_plan()
        for cam in plan.cameras:
            out[cam] = [
                (k, t, f.tolist(), f.dtype.str) for k, t, f in rec.set_frames(cam, plan=plan)
            ]
            out["frames " + cam] = [(t, f.tolist()) for t, f in rec.frames(cam)]
        out["warnings"] = (dict(rec.warnings.counts), dict(rec.warnings.examples))
    return out


def read_both_ways(path: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, Any]:
    """:func:`everything`, read directly; asserts it is what rosbags reads."""
    direct = everything(path)
    assert direct.pop("direct") == "open"
    monkeypatch.setattr(recording, "_DIRECT", False)
    slow = everything(path)
    slow.pop("direct")
    monkeypatch.setattr(recording, "_DIRECT", True)
    assert direct == slow
    return direct


@pytest.mark.parametrize("fmt", BAG_FORMATS)
def test_direct_reading_is_the_rosbags_reading(
    tmp_path: Path, fmt: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = target(tmp_path, fmt)
    write_bag(path, fmt, messy_items(fmt))
    direct = read_both_ways(path, monkeypatch)
    # the irregularities are there to be matched
    counts = direct["warnings"][0]
    assert counts["NaN wheel angle"] == 1 and counts["missing wheel joint"] == 1
    assert counts["zero header stamps"] == 2 and counts["duplicate stamps"] == 1
    assert counts["dropped frames"] == 1


@pytest.mark.parametrize("fmt", BAG_FORMATS)
def test_compressed_storage_is_read_through_rosbags(tmp_path: Path, fmt: str) -> None:
    path = target(tmp_path, fmt)
    items = messy_items(fmt)
    write_bag(path, fmt, items, compress=True)
    plain = target(tmp_path, fmt, "plain")
    write_bag(plain, fmt, items)
    got, want = everything(path), everything(plain)
    assert "compress" in got.pop("direct") and want.pop("direct") == "open"
    got.pop("summary"), want.pop("summary")  # they name their paths
    got["warnings"], want["warnings"] = got["warnings"][0], want["warnings"][0]
    assert got == want


@pytest.mark.parametrize("fmt", BAG_FORMATS)
def test_simulator_recordings_read_directly(tmp_path: Path, fmt: str) -> None:
    path = target(tmp_path, fmt)
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (32, 40), dtype=np.uint8) for _ in range(6)]
    with RecordingWriter(path, format=fmt, cameras=("left", "right")) as w:
        for k, img in enumerate(frames):
            t = T0 + k * PERIOD
            w.write_wheels(t, 3 * k, 2 * k)
            for c in ("left", "right"):
                w.write_frame(c, t, img if c == "left" else img[::-1])
    with open_recording(path) as rec:
        plan = rec.frame_plan()
        assert rec._direct_state == "open"  # type: ignore[attr-defined]
        got = list(rec.set_frames("right", plan=plan))
        assert [k for k, _, _ in got] == list(range(6))
        for (_, _, f), img in zip(got, frames):
            np.testing.assert_array_equal(f, img[::-1])
            assert f.flags.writeable and f.flags.c_contiguous
        w = rec.wheels
        assert w is not None
        np.testing.assert_array_equal(w.left, 3 * np.arange(6))


@pytest.mark.parametrize("fmt", ["mcap", "bag1"])
def test_a_plan_locates_the_frames_for_another_reader(tmp_path: Path, fmt: str) -> None:
    path = target(tmp_path, fmt)
    write_bag(path, fmt, messy_items(fmt))
    with open_recording(path) as rec:
        plan = rec.frame_plan()
        topics = rec.camera_topics
        unlocated = dataclasses.replace(plan, locations=None)
        want = {c: frames_of(rec.set_frames(c, plan=unlocated)) for c in plan.cameras}
    assert plan.locations is not None
    with open_recording(path, camera_topics=topics) as rec:
        for c in plan.cameras:
            assert frames_of(rec.set_frames(c, plan=plan)) == want[c]
        assert rec._index is None  # nothing indexed, no pass over the topics
    # a file changed since the plan was made: its locations are not used
    data_file = path if fmt == "bag1" else next(path.glob("*.mcap"))
    st = data_file.stat()
    os.utime(data_file, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    with open_recording(path, camera_topics=topics) as rec:
        assert rec._located(plan, 0, topics[plan.cameras[0]]) is None  # type: ignore[attr-defined]
        assert frames_of(rec.set_frames(plan.cameras[0], plan=plan)) == want[plan.cameras[0]]
    # nor for a camera on another topic
    swapped = dict(zip(topics, reversed(list(topics.values()))))
    with open_recording(path, camera_topics=swapped) as rec:
        assert rec._located(plan, 0, swapped[plan.cameras[0]]) is None  # type: ignore[attr-defined]


def frames_of(items: Any) -> list[tuple[int, int, list[Any]]]:
    return [(k, t, f.tolist()) for k, t, f in items]


def first_error(path: Path) -> str:
    with pytest.raises(DataError) as err, open_recording(path) as rec:
        rec.summary()
        _ = rec.wheels
        list(rec)
    assert "\n" not in str(err.value) and str(path) in str(err.value)
    return str(err.value)


@pytest.mark.parametrize("fmt", BAG_FORMATS)
def test_bad_messages_give_the_same_first_error(
    tmp_path: Path, fmt: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    store = msgs.typestore(fmt == "bag1")
    ros1 = fmt == "bag1"

    def raw(msg: Any, msgtype: str) -> bytes:
        return bytes(
            store.serialize_ros1(msg, msgtype) if ros1 else store.serialize_cdr(msg, msgtype)
        )

    base = messy_items(fmt)

    def bad(topic: str, k: int, how: Any) -> tuple[str, int, Any]:
        return (topic, k, how)

    # (topic, message index, what to make of its bytes)
    cases = {
        # a joint state whose name count runs past the end, then a later short header
        "wheels": [
            bad("/joint_states", 7, lambda b: b[:-9]),
            bad("/joint_states", 11, lambda b: b[:8]),
        ],
        # an image header too short, before a bad wheel message
        "short": [
            bad("/camera/left/image_raw", 4, lambda b: b[:7]),
            bad("/joint_states", 9, lambda b: b[:-9]),
        ],
        # image data shorter than its sequence length (found when frames are read)
        "pixels": [bad("/camera/left/image_raw", 6, lambda b: b[:-5])],
        # a pose message cut inside its pose
        "pose": [bad("/ground_truth/pose", 3, lambda b: b[:-20])],
    }
    for name, changes in cases.items():
        items = list(base)
        for topic, k, how in changes:
            pos = [i for i, it in enumerate(items) if it[0] == topic][k]
            _, msgtype, log_ns, msg = items[pos]
            items[pos] = (topic, msgtype, log_ns, how(raw(msg, msgtype)))
        path = target(tmp_path, fmt, name)
        write_bag(path, fmt, items)
        monkeypatch.setattr(recording, "_DIRECT", True)
        direct = first_error(path)
        monkeypatch.setattr(recording, "_DIRECT", False)
        slow = first_error(path)
        if name == "pixels":  # the two decoders word the problem apart; both name it
            assert direct.split("cannot decode")[0] == slow.split("cannot decode")[0]
            assert "/camera/left/image_raw message 6" in direct
        else:
            assert direct == slow, name


def test_damaged_indexes_are_reported(tmp_path: Path) -> None:
    from visiodometry.datasets import storage

    for fmt in ("mcap", "bag1"):
        path = target(tmp_path, fmt)
        write_bag(path, fmt, messy_items(fmt))
        conns = [(0, "", "")]
        if fmt == "mcap":
            data_file = next(path.glob("*.mcap"))
            st: Any = storage.McapStorage([data_file], conns)
            chunks = st._summaries[0][1]
            entry = min(chunks.index_offsets(0).values()) + 15  # the first message index entry
            at, fmt_ = entry + 8, "<Q"  # its offset in the chunk
        else:
            data_file = path
            st = storage.Bag1Storage(path, conns)
            data_at, size, _ = st._chunks[0]
            _, p = storage._header(data_file.read_bytes(), data_at + size, "index data")
            at, fmt_ = p + 4 + 8, "<I"  # the first entry's offset in the chunk
        st.close()
        raw = bytearray(data_file.read_bytes())
        struct.pack_into(fmt_, raw, at, struct.unpack_from(fmt_, raw, at)[0] + 1)
        data_file.write_bytes(bytes(raw))
        with (
            pytest.raises(DataError, match="corrupt or truncated") as err,
            open_recording(path) as rec,
        ):
            rec.summary()
        assert str(path) in str(err.value) and "\n" not in str(err.value)


# --------------------------------------------------------------------------- wire


def serialise(store: Any, msg: Any, msgtype: str, form: str) -> bytes:
    if form == "ros1":
        return bytes(store.serialize_ros1(msg, msgtype))
    return bytes(store.serialize_cdr(msg, msgtype, little_endian=form == "le"))


def deserialise(store: Any, raw: bytes, msgtype: str, form: str) -> Any:
    if form == "ros1":
        return store.deserialize_ros1(raw, msgtype)
    return store.deserialize_cdr(raw, msgtype)


def attr(msg: Any, path: str) -> Any:
    for part in path.split("."):
        msg = getattr(msg, part)
    return msg


@pytest.mark.parametrize("form", ["ros1", "le", "be"])
def test_layouts_are_where_rosbags_reads(form: str) -> None:
    store = msgs.typestore(form == "ros1")
    rng = np.random.default_rng(2)
    for trial in range(40):
        names = ["j" * int(rng.integers(0, 7)) for _ in range(int(rng.integers(0, 4)))]
        values = list(rng.normal(size=len(names)))
        frame = "f" * int(rng.integers(0, 9))
        for msgtype, msg in (
            (msgs.JOINT_STATE, joint_msg(store, T0 + trial, names, values or [0.5], frame)),
            (msgs.WHEEL_TICKS, msgs.wheel_ticks_msg(store, T0, (frame, "r"), trial, -trial)),
            (msgs.POSE_STAMPED, pose_msg(store, T0 + 7 * trial, trial)),
            (msgs.ODOMETRY, odom_msg(store, T0, trial)),
        ):
            raw = serialise(store, msg, msgtype, form)
            lay = wire.layout(store, msgtype, raw, ros1=form == "ros1")
            ref = deserialise(store, raw, msgtype, form)
            rows = np.frombuffer(raw, dtype=np.uint8)[None, :]
            assert lay.matching(rows).all()
            for path_ in lay.leaves:
                got = lay.column(rows, path_)[0]
                np.testing.assert_array_equal(got, np.asarray(attr(ref, path_)), err_msg=path_)
            # any structure byte changed: another layout; any number changed: the same
            for flip, same in (
                (np.flatnonzero(lay.structure), False),
                (np.flatnonzero(~lay.structure), True),
            ):
                for at in flip[:: max(1, flip.size // 7)]:
                    other = rows.copy()
                    other[0, at] ^= 0x5A
                    assert bool(lay.matching(other)[0]) is same


@pytest.mark.parametrize("form", ["ros1", "le", "be"])
def test_layouts_refuse_what_rosbags_refuses(form: str) -> None:
    # rosbags' deserialiser is the oracle: cut, extended or damaged messages are laid out
    # exactly when rosbags reads them, and then to rosbags' values
    store = msgs.typestore(form == "ros1")
    rng = np.random.default_rng(4)
    originals = [
        (msgs.JOINT_STATE, joint_msg(store, T0, ["left", "right_wheel"], [0.25, -1.0], "b")),
        (msgs.WHEEL_TICKS, msgs.wheel_ticks_msg(store, T0, ("l", "r"), 7, -9)),
        (msgs.POSE_STAMPED, pose_msg(store, T0, 3)),
        (msgs.ODOMETRY, odom_msg(store, T0, 2)),
    ]
    for msgtype, msg in originals:
        raw = serialise(store, msg, msgtype, form)
        for trial in range(250):
            bad = bytearray(raw)
            how = trial % 4
            if how == 0:
                bad = bad[: int(rng.integers(0, len(raw)))]
            elif how == 1:
                bad += bytes(rng.integers(0, 256, int(rng.integers(1, 9)), dtype=np.uint8))
            elif how == 2:
                for at in rng.integers(0, len(raw), 3):
                    bad[int(at)] = int(rng.integers(0, 256))
            else:  # a length field (or anything) made small or large
                at = int(rng.integers(0, len(raw) - 4))
                struct.pack_into("<I", bad, at, int(rng.choice([0, 1, 2, 3, 7, 2**31])))
            try:
                ref = deserialise(store, bytes(bad), msgtype, form)
            except Exception:
                ref = None
            try:
                lay = wire.layout(store, msgtype, bytes(bad), ros1=form == "ros1")
            except wire.MalformedMessageError:
                lay = None
            assert (lay is None) == (ref is None), (msgtype, trial, bytes(bad))
            if lay is not None:
                row = np.frombuffer(bytes(bad), np.uint8)[None, :]
                for path_ in lay.leaves:
                    np.testing.assert_array_equal(
                        lay.column(row, path_)[0], np.asarray(attr(ref, path_)), err_msg=path_
                    )
                for path_, value in lay.strings.items():
                    assert value == attr(ref, path_), path_


@pytest.mark.parametrize("form", ["ros1", "le", "be"])
def test_image_fields_refuse_what_rosbags_refuses(form: str) -> None:
    store = msgs.typestore(form == "ros1")
    rng = np.random.default_rng(3)
    for trial in range(12):
        frame = "x" * int(rng.integers(0, 6))
        enc = ["mono8", "bgr8", "16UC1"][trial % 3]
        h, w = int(rng.integers(1, 4)), int(rng.integers(1, 5))
        img = rng.integers(
            0, 255, (h, w * (3 if enc == "bgr8" else 2 if enc == "16UC1" else 1)), np.uint8
        )
        msg = store.types[msgs.IMAGE](
            header=msgs._header(store, T0, frame, trial),
            height=h,
            width=w,
            encoding=enc,
            is_bigendian=0,
            step=img.shape[1],
            data=img.reshape(-1),
        )
        raw = serialise(store, msg, msgs.IMAGE, form)
        f = wire.image_fields(raw, ros1=form == "ros1")
        assert (f.height, f.width, f.encoding, f.step) == (h, w, enc, img.shape[1])
        np.testing.assert_array_equal(
            np.frombuffer(raw, np.uint8, f.data_size, f.data_offset), img.reshape(-1)
        )
        for cut in range(len(raw) + 4):  # every truncation, and trailing bytes
            bad = raw[:cut] if cut <= len(raw) else raw + b"\0" * (cut - len(raw))
            try:
                deserialise(store, bad, msgs.IMAGE, form)
                refused = False
            except Exception:
                refused = True
            try:
                wire.image_fields(bad, ros1=form == "ros1")
                mine = False
            except wire.MalformedMessageError:
                mine = True
            assert mine == refused, (trial, cut)


def test_image_parser_reuses_only_an_identical_layout() -> None:
    store = msgs.typestore(False)
    parser = wire.ImageParser(ros1=False)
    a = bytes(
        store.serialize_cdr(msgs.image_msg(store, T0, "ab", np.ones((2, 3), np.uint8)), msgs.IMAGE)
    )
    b = bytes(
        store.serialize_cdr(
            msgs.image_msg(store, T0 + 1, "ab", np.zeros((2, 3), np.uint8)), msgs.IMAGE
        )
    )
    c = bytes(
        store.serialize_cdr(msgs.image_msg(store, T0, "ab", np.ones((3, 2), np.uint8)), msgs.IMAGE)
    )
    fa = parser.fields(a)
    assert parser.fields(b) is fa  # only stamp and pixels differ
    fc = parser.fields(c)
    assert (fc.height, fc.width) == (3, 2)


def test_header_stamps_of_many_messages() -> None:
    for ros1 in (True, False):
        store = msgs.typestore(ros1)
        stamps = [0, 1, T0, T0 + 999_999_999, 2_000_000_000 * 1_000_000_000]
        raws = []
        for t in stamps:
            msg = msgs.joint_state_msg(store, t, ("a", "b"), 0.1, 0.2)
            raws.append(
                bytes(
                    store.serialize_ros1(msg, msgs.JOINT_STATE)
                    if ros1
                    else store.serialize_cdr(msg, msgs.JOINT_STATE)
                )
            )
        if not ros1:
            msg = msgs.joint_state_msg(store, T0, ("a", "b"), 0.1, 0.2)
            raws.append(bytes(store.serialize_cdr(msg, msgs.JOINT_STATE, little_endian=False)))
            stamps.append(T0)
        heads = np.stack([np.frombuffer(r[:HEAD], np.uint8) for r in raws])
        got = msgs.header_stamps_ns(heads, ros1)
        assert got.tolist() == [msgs.raw_header_stamp_ns(r, ros1) for r in raws] == stamps


def write_split_bag(path: Path, fmt: str, items: list[tuple[str, str, int, Any]]) -> None:
    """A rosbag2 split in two storage files (as ``ros2 bag record --max-bag-size`` leaves it):
    each file has its own connection table, in its own order; one metadata.yaml lists both."""
    import yaml

    cut = len(items) // 2 + 3
    halves = [items[:cut], items[cut:]]
    assert halves[0][0][0] != halves[1][0][0]  # so the files number their topics differently
    docs = []
    path.mkdir()
    for i, half in enumerate(halves):
        part = path.parent / f"{path.name}.part{i}"
        write_bag(part, fmt, half)
        info = yaml.safe_load((part / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        (src,) = info["relative_file_paths"]
        name = f"{path.name}_{i}{Path(src).suffix}"
        (part / src).rename(path / name)
        info["relative_file_paths"] = [name]
        info["files"][0]["path"] = name
        docs.append(info)
    first, second = docs
    topics = {t["topic_metadata"]["name"]: t for t in first["topics_with_message_count"]}
    for t in second["topics_with_message_count"]:
        name = t["topic_metadata"]["name"]
        if name in topics:
            topics[name]["message_count"] += t["message_count"]
        else:
            topics[name] = t
    start = min(d["starting_time"]["nanoseconds_since_epoch"] for d in docs)
    end = max(
        d["starting_time"]["nanoseconds_since_epoch"] + d["duration"]["nanoseconds"] for d in docs
    )
    first.update(
        relative_file_paths=first["relative_file_paths"] + second["relative_file_paths"],
        files=first["files"] + second["files"],
        message_count=first["message_count"] + second["message_count"],
        topics_with_message_count=list(topics.values()),
        starting_time={"nanoseconds_since_epoch": start},
        duration={"nanoseconds": end - start},
    )
    text = yaml.safe_dump({"rosbag2_bagfile_information": first}, sort_keys=False)
    (path / "metadata.yaml").write_text(text)


@pytest.mark.parametrize("fmt", ["mcap", "sqlite3"])
def test_split_rosbag2_reads_as_one_recording(
    tmp_path: Path, fmt: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    items = messy_items(fmt)
    whole = target(tmp_path, fmt, "whole")
    write_bag(whole, fmt, items)
    split = target(tmp_path, fmt, "split")
    write_split_bag(split, fmt, items)
    assert len(list(split.glob("split_*"))) == 2
    direct = read_both_ways(split, monkeypatch)
    want = everything(whole)
    want.pop("direct")
    for got in (direct, want):
        got.pop("summary")  # names its path
        got.pop("sources"), got.pop("offsets")  # where in which file
    counts, examples = direct["warnings"]
    direct["warnings"] = (
        counts,
        {k: v.replace(str(split), str(whole)) for k, v in examples.items()},
    )
    assert direct == want


# --------------------------------------------------------------------------- memory

DRIVE_RATES_HZ = {"camera": 25, "wheels": 50, "ground truth": 25}  # two cameras


def write_drive(path: Path, seconds: int) -> int:
    """A drive of ``seconds`` with tiny frames (the index does not read them): two cameras,
    wheels and ground truth at the simulator's rates. Returns its number of messages."""
    img = np.zeros((4, 4), dtype=np.uint8)
    with RecordingWriter(path, format="mcap", cameras=("left", "right")) as w:
        for k in range(seconds * DRIVE_RATES_HZ["wheels"]):
            t = T0 + k * 20_000_000
            w.write_wheels(t, k, 2 * k)
            if k % 2 == 0:
                w.write_frame("left", t, img)
                w.write_frame("right", t + 1_000_000, img)
                w.write_ground_truth(t, (0.01 * k, 0.0, 0.0))
    return seconds * (2 * DRIVE_RATES_HZ["camera"] + 75)


def index_peak_bytes(path: Path) -> int:
    """The traced peak of building ``path``'s index (Python allocations, above what the
    opened recording holds)."""
    import tracemalloc

    with open_recording(path) as rec:
        tracemalloc.start()
        try:
            base = tracemalloc.get_traced_memory()[0]
            rec.summary()
            rec.frame_plan()
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
    return peak - base


@pytest.fixture(scope="module")
def drives(tmp_path_factory: pytest.TempPathFactory) -> dict[int, tuple[Path, int]]:
    root = tmp_path_factory.mktemp("drives")
    return {s: (root / f"drive{s}", write_drive(root / f"drive{s}", s)) for s in (20, 80)}


def test_the_index_build_holds_a_compact_index_not_the_payloads(
    drives: dict[int, tuple[Path, int]],
) -> None:
    # What building the index of a longer drive may hold more, per message: its compact
    # index (stamp 8 B; a frame's location 14 B; a wheel sample 24 B, a pose 32 B) and,
    # while it is built, the storage table (35 B a message) and a topic's stamps being
    # made (3 x 8 B). About 70 B a message on this drive; 150 B is the bound. Holding every
    # wheel and pose payload at once (as bytes objects, about 130 B each, with a table
    # entry) goes past it, as did the former build at about 1 kB a message.
    (short, n_short), (long, n_long) = drives[20], drives[80]
    index_peak_bytes(short)  # modules imported, caches filled: not what is measured
    growth = index_peak_bytes(long) - index_peak_bytes(short)
    per_message = growth / (n_long - n_short)
    assert per_message < 150, f"{per_message:.0f} B a message more at the index build's peak"
