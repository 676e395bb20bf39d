"""Recordings: write -> read round trips in every format, message types, topic detection,
synchronisation, and bad input (each reported with topic and message index or time)."""

from __future__ import annotations

import json
import tracemalloc
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import cv2
import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2

from visiodometry.calibration.tape import TapeMarks
from visiodometry.core.errors import OutputError
from visiodometry.core.rig import default_rig
from visiodometry.datasets import (
    DataError,
    RecordingWriter,
    SlipLabel,
    SurveyLengths,
    TapeNote,
    open_recording,
)
from visiodometry.datasets import messages as msgs
from visiodometry.datasets.recording import StreamCoverage, camera_name_of, detect_format

RIG = default_rig()
T0 = 1_700_000_000_000_000_000
PERIOD = 40_000_000
FORMATS = ["mcap", "sqlite3", "bag1", "folder"]


def target(tmp_path: Path, fmt: str, name: str = "rec") -> Path:
    return tmp_path / (name + ".bag" if fmt == "bag1" else name)


def frames_for(n: int, seed: int, dtype: Any = np.uint8) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    hi = 255 if dtype == np.uint8 else 65535
    return [rng.integers(0, hi, (48, 64), dtype=dtype) for _ in range(n)]


def write_run(
    path: Path,
    fmt: str,
    *,
    n: int = 12,
    units: str = "ticks",
    image_format: str = "raw",
    dtype: Any = np.uint8,
) -> dict[str, Any]:
    """A small recording with everything in it; returns what was written."""
    frames = {c: frames_for(n, i, dtype) for i, c in enumerate(("left", "right"))}
    wheel_t = T0 - 5_000_000 + np.arange(2 * n) * (PERIOD // 2)
    if units == "ticks":
        left = (65530 + np.arange(2 * n) * 3) % 65536  # wraps around a 16-bit counter
        right = np.arange(2 * n) * 2
    else:
        left = np.linspace(0.0, 1.0, 2 * n)
        right = np.linspace(0.0, -0.5, 2 * n)
    poses = np.stack([np.arange(n) * 0.01, np.zeros(n), np.arange(n) * 0.1], axis=1)
    marks = TapeMarks(
        np.array([0, 0]),
        ("left", "right"),
        np.array([1.5, 2.5]),
        np.array([3.0, 4.0]),
        np.array([0.5, 0.9]),
    )
    with RecordingWriter(
        path,
        format=fmt,
        cameras=("left", "right"),
        wheel_units=units,
        image_format=image_format,
        rig=RIG,
        truth_rig=RIG,
    ) as w:
        w.metadata.labels = (SlipLabel(T0, T0 + PERIOD, "left", "spin", 0.1),)
        w.metadata.tape_marks = marks
        w.metadata.tape_notes = (TapeNote(0, "left", T0, 0.512),)
        w.metadata.survey = SurveyLengths.from_points(
            {"SL": (0, 0.165), "SR": (0, -0.165), "EL": (0.05, 0.2), "ER": (0.06, -0.13)}
        )
        w.metadata.extra = {"note": "test", "values": [1, 2]}
        j = 0
        for k in range(n):
            t = T0 + k * PERIOD
            while j < wheel_t.size and wheel_t[j] <= t:
                w.write_wheels(
                    int(wheel_t[j]), left[j], right[j], log_time_ns=int(wheel_t[j]) + 1_000_000
                )
                j += 1
            for c in ("left", "right"):
                w.write_frame(c, t, frames[c][k], log_time_ns=t + 3_000_000)
            w.write_ground_truth(t, poses[k])
        while j < wheel_t.size:
            w.write_wheels(int(wheel_t[j]), left[j], right[j])
            j += 1
    return {
        "frames": frames,
        "wheel_t": wheel_t,
        "left": left,
        "right": right,
        "poses": poses,
        "marks": marks,
    }


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("units", ["ticks", "rad"])
def test_round_trip_is_identical(tmp_path: Path, fmt: str, units: str) -> None:
    path = target(tmp_path, fmt)
    truth = write_run(path, fmt, units=units)
    with open_recording(path) as rec:
        assert rec.camera_names == ("left", "right")
        assert rec.rig is not None and rec.truth_rig is not None
        np.testing.assert_array_equal(
            rec.rig.cameras[1].pixel_to_ground, RIG.cameras[1].pixel_to_ground
        )
        assert rec.labels == (SlipLabel(T0, T0 + PERIOD, "left", "spin", 0.1),)
        assert rec.tape_notes == (TapeNote(0, "left", T0, 0.512),)
        assert rec.tape_marks is not None and tuple(rec.tape_marks.camera) == ("left", "right")
        np.testing.assert_allclose(rec.tape_marks.uv_px, truth["marks"].uv_px, atol=1e-6)
        assert rec.survey is not None
        assert rec.metadata.extra["note"] == "test"
        sets = list(rec)
        assert len(sets) == 12
        for fs in sets:
            assert fs.stamp_ns == T0 + fs.index * PERIOD
            assert fs.stamps_ns == (fs.stamp_ns, fs.stamp_ns)
            assert fs.skipped == 0
            for c in fs.cameras:
                np.testing.assert_array_equal(fs.frame(c), truth["frames"][c][fs.index])
        w = rec.wheels
        assert w is not None and w.units == units
        np.testing.assert_array_equal(w.stamps_ns, truth["wheel_t"])
        np.testing.assert_array_equal(w.left, truth["left"])
        np.testing.assert_array_equal(w.right, truth["right"])
        # the wheel samples of the sets partition those up to the last set
        got = np.concatenate([fs.wheels.stamps_ns for fs in sets if fs.wheels is not None])
        np.testing.assert_array_equal(got, truth["wheel_t"][truth["wheel_t"] <= sets[-1].stamp_ns])
        gt = rec.ground_truth
        assert gt is not None
        np.testing.assert_array_equal(gt.stamps_ns, T0 + np.arange(12) * PERIOD)
        np.testing.assert_allclose(gt.poses, truth["poses"], atol=1e-12)
        for c in ("left", "right"):
            stamps = [t for t, _ in rec.frames(c)]
            assert stamps == [T0 + k * PERIOD for k in range(12)]


def test_ticks_convert_to_angles_across_the_counter_wrap(tmp_path: Path) -> None:
    path = target(tmp_path, "mcap")
    truth = write_run(path, "mcap")
    with open_recording(path) as rec:
        w = rec.wheels
        assert w is not None
        left, right = w.angles(RIG.wheels)
    step = 2 * np.pi / RIG.wheels.ticks_per_rev
    np.testing.assert_allclose(left, np.arange(truth["left"].size) * 3 * step)
    np.testing.assert_allclose(right, np.arange(truth["right"].size) * 2 * step)


@pytest.mark.parametrize(("image_format", "exact"), [("png", True), ("jpeg", False)])
def test_compressed_images(tmp_path: Path, image_format: str, exact: bool) -> None:
    path = target(tmp_path, "mcap")
    # smooth images so that jpeg stays close
    truth = write_run(path, "mcap", image_format=image_format)
    with open_recording(path) as rec:
        assert rec.camera_topics["left"] == "/camera/left/image_raw/compressed"
        for fs in rec:
            got = fs.frame("left").astype(float)
            want = truth["frames"]["left"][fs.index].astype(float)
            if exact:
                np.testing.assert_array_equal(got, want)
            else:
                assert np.corrcoef(got.ravel(), want.ravel())[0, 1] > 0.9


def test_mono16_round_trip(tmp_path: Path) -> None:
    path = target(tmp_path, "bag1")
    truth = write_run(path, "bag1", dtype=np.uint16)
    with open_recording(path) as rec:
        for fs in rec:
            assert fs.frame("right").dtype == np.uint16
            np.testing.assert_array_equal(fs.frame("right"), truth["frames"]["right"][fs.index])


# --------------------------------------------------------------------------- message types


def image_ns(img: np.ndarray, encoding: str, *, pad: int = 0, big: bool = False) -> SimpleNamespace:
    """A stand-in for sensor_msgs/Image with ``pad`` bytes after each row."""
    h, w = img.shape[:2]
    raw = np.ascontiguousarray(img)
    if raw.dtype == np.uint16:
        raw = raw.astype(">u2" if big else "<u2")
    rows = raw.view(np.uint8).reshape(h, -1)
    data = np.concatenate([rows, np.full((h, pad), 77, np.uint8)], axis=1).reshape(-1)
    return SimpleNamespace(
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=int(big),
        step=rows.shape[1] + pad,
        data=data,
    )


@pytest.mark.parametrize("encoding", ["mono8", "mono16", "rgb8", "bgr8", "rgba8", "bgra8"])
@pytest.mark.parametrize("pad", [0, 5])
def test_image_encodings_honour_step(encoding: str, pad: int) -> None:
    rng = np.random.default_rng(3)
    if encoding == "mono16":
        img = rng.integers(0, 65535, (7, 9), dtype=np.uint16)
        for big in (False, True):
            got = msgs.decode_image(image_ns(img, encoding, pad=pad, big=big), "t")
            np.testing.assert_array_equal(got, img)
        return
    channels = {"mono8": 1, "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}[encoding]
    img = rng.integers(0, 255, (7, 9, channels), dtype=np.uint8).squeeze()
    got = msgs.decode_image(image_ns(img, encoding, pad=pad), "t")
    if channels == 1:
        np.testing.assert_array_equal(got, img)
        return
    code = {
        "rgb8": cv2.COLOR_RGB2GRAY,
        "bgr8": cv2.COLOR_BGR2GRAY,
        "rgba8": cv2.COLOR_RGBA2GRAY,
        "bgra8": cv2.COLOR_BGRA2GRAY,
    }[encoding]
    np.testing.assert_array_equal(got, cv2.cvtColor(img, code))
    # the channel order is honoured: BT.601 weighs red 0.299 and blue 0.114, so full first
    # channel is grey 76 for rgb and 29 for bgr
    red = np.zeros((2, 2, channels), np.uint8)
    red[..., 0] = 255
    if channels == 4:
        red[..., 3] = 255
    grey = msgs.decode_image(image_ns(red, encoding), "t")[0, 0]
    assert grey == (76 if encoding.startswith("rgb") else 29)


def test_bad_images_name_where() -> None:
    img = np.zeros((4, 4), np.uint8)
    with pytest.raises(DataError, match="/cam message 3: unknown image encoding 'yuv422'"):
        msgs.decode_image(image_ns(img, "yuv422"), "/cam message 3")
    short = image_ns(img, "mono8")
    short.data = short.data[:10]
    with pytest.raises(DataError, match="image data has 10 bytes"):
        msgs.decode_image(short, "x")
    bad_step = image_ns(img, "mono8")
    bad_step.step = 2
    with pytest.raises(DataError, match="step 2 is less than width"):
        msgs.decode_image(bad_step, "x")
    with pytest.raises(DataError, match="unknown compressed image format"):
        msgs.decode_compressed(SimpleNamespace(format="webp", data=np.zeros(3, np.uint8)), "x")
    with pytest.raises(DataError, match="cannot decode"):
        msgs.decode_compressed(
            SimpleNamespace(format="png", data=np.arange(30, dtype=np.uint8)), "x"
        )


def test_raw_header_stamps_match_deserialised_ones() -> None:
    for ros1 in (True, False):
        store = msgs.typestore(ros1)
        msg = msgs.joint_state_msg(store, 1_234_567_890_123_456_789, ("a", "b"), 0.1, 0.2)
        raw = (
            store.serialize_ros1(msg, msgs.JOINT_STATE)
            if ros1
            else store.serialize_cdr(msg, msgs.JOINT_STATE)
        )
        assert msgs.raw_header_stamp_ns(raw, ros1) == 1_234_567_890_123_456_789


# --------------------------------------------------------------------------- crafted bags


def write_bag(path: Path, fmt: str, items: list[tuple[str, str, int, Any]]) -> None:
    """Write arbitrary messages ``(topic, msgtype, log_ns, msg)`` with rosbags directly."""
    ros1 = fmt == "bag1"
    store = msgs.typestore(ros1)
    writer: Any = (
        Writer1(path)
        if ros1
        else Writer2(
            path,
            version=9,
            storage_plugin=StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3,
        )
    )
    conns: dict[str, Any] = {}
    with writer:
        for topic, msgtype, log_ns, msg in items:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
            data = store.serialize_ros1(msg, msgtype) if ros1 else store.serialize_cdr(msg, msgtype)
            writer.write(conns[topic], log_ns, data)


def cam_items(
    fmt: str,
    topic: str,
    stamps: list[int],
    *,
    shape: tuple[int, int] = (8, 8),
    encoding: str | None = None,
    sizes: dict[int, tuple[int, int]] | None = None,
) -> list[tuple[str, str, int, Any]]:
    store = msgs.typestore(fmt == "bag1")
    out = []
    for i, t in enumerate(stamps):
        img = np.full((sizes or {}).get(i, shape), i % 250, np.uint8)
        out.append(
            (
                topic,
                msgs.IMAGE,
                t + 2_000_000,
                msgs.image_msg(store, t, "cam", img, encoding=encoding),
            )
        )
    return out


def joint_items(
    fmt: str, topic: str, stamps: list[int], names: list[str], values: list[list[float]]
) -> list[tuple[str, str, int, Any]]:
    store = msgs.typestore(fmt == "bag1")
    out = []
    for t, v in zip(stamps, values):
        msg = store.types[msgs.JOINT_STATE](
            header=msgs._header(store, t, "", 0),
            name=names,
            position=np.array(v, dtype=float),
            velocity=np.zeros(0),
            effort=np.zeros(0),
        )
        out.append((topic, msgs.JOINT_STATE, t, msg))
    return out


def stamps(n: int, period: int = PERIOD, offset: int = 0) -> list[int]:
    return [T0 + offset + k * period for k in range(n)]


@pytest.mark.parametrize("fmt", ["mcap", "bag1"])
def test_joint_state_wheels_by_name_and_nan(tmp_path: Path, fmt: str) -> None:
    path = target(tmp_path, fmt)
    t = stamps(6, 20_000_000)
    vals = [[0.1 * k, 7.0, -0.2 * k] for k in range(6)]
    vals[3][0] = float("nan")
    items = cam_items(fmt, "/cam/image_raw", stamps(3)) + joint_items(
        fmt, "/joint_states", t, ["left_wheel_joint", "caster", "right_wheel_joint"], vals
    )
    write_bag(path, fmt, sorted(items, key=lambda x: x[2]))
    with open_recording(path) as rec:
        w = rec.wheels
        assert w is not None and w.units == "rad"
        assert w.names == ("left_wheel_joint", "right_wheel_joint")
        np.testing.assert_allclose(w.left, [0.0, 0.1, 0.2, 0.4, 0.5])
        np.testing.assert_allclose(w.right, [0.0, -0.2, -0.4, -0.8, -1.0])
        assert rec.warnings.counts["NaN wheel angle"] == 1
        assert "message 3" in rec.warnings.examples["NaN wheel angle"]
        assert "NaN wheel angle: 1" in str(rec.summary())


@pytest.mark.parametrize("fmt", ["bag1", "mcap"])
def test_padded_colour_images_in_a_bag(tmp_path: Path, fmt: str) -> None:
    # bgr8 rows padded to a multiple of 16 bytes, as some drivers send them
    path = target(tmp_path, fmt)
    store = msgs.typestore(fmt == "bag1")
    rng = np.random.default_rng(1)
    imgs = [rng.integers(0, 255, (6, 7, 3), dtype=np.uint8) for _ in range(3)]
    items = []
    for k, img in enumerate(imgs):
        ns = image_ns(img, "bgr8", pad=11)  # 21 bytes of pixels + 11 = 32 per row
        msg = store.types[msgs.IMAGE](
            header=msgs._header(store, stamps(3)[k], "cam", k),
            height=6,
            width=7,
            encoding="bgr8",
            is_bigendian=0,
            step=ns.step,
            data=ns.data,
        )
        items.append(("/camera/front/image_raw", msgs.IMAGE, stamps(3)[k], msg))
    write_bag(path, fmt, items)
    with open_recording(path) as rec:
        got = [f for _, f in rec.frames("front")]
    for g, img in zip(got, imgs):
        np.testing.assert_array_equal(g, cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))


def test_zero_header_stamps_fall_back_to_bag_time(tmp_path: Path) -> None:
    path = target(tmp_path, "mcap")
    store = msgs.typestore(False)
    items = []
    for k, t in enumerate(stamps(4)):
        msg = msgs.image_msg(store, 0, "cam", np.full((4, 4), k, np.uint8))  # stamp never set
        items.append(("/camera/front/image_raw", msgs.IMAGE, t, msg))
    write_bag(path, "mcap", items)
    with open_recording(path) as rec:
        assert [t for t, _ in rec.frames("front")] == stamps(4)
        summary = rec.summary()
        assert summary.topics[0].stamp_source == "bag"
        assert rec.warnings.counts["zero header stamps"] == 4
        assert [fs.stamp_ns for fs in rec] == stamps(4)


def test_backward_wheel_stamp_is_an_error(tmp_path: Path) -> None:
    path = target(tmp_path, "sqlite3")
    t = stamps(5, 20_000_000)
    t[3] = t[1] - 5  # stamped before its predecessors (stored late)
    items = joint_items(
        "sqlite3", "/joint_states", t, ["l_wheel_left", "r_wheel_right"], [[0.0, 0.0]] * 5
    )
    items = [(tp, ty, T0 + k * 20_000_000, m) for k, (tp, ty, _, m) in enumerate(items)]
    write_bag(path, "sqlite3", items)
    with (
        open_recording(path) as rec,
        pytest.raises(DataError, match=r"/joint_states: stamp goes backward at message 3 \(t="),
    ):
        _ = rec.wheels


def test_ambiguous_joints_ask_for_names(tmp_path: Path) -> None:
    path = target(tmp_path, "mcap")
    names = ["front_left_wheel", "front_right_wheel", "rear_left_wheel", "rear_right_wheel"]
    items = joint_items("mcap", "/joint_states", stamps(4), names, [[0.0] * 4] * 4)
    write_bag(path, "mcap", items)
    with (
        open_recording(path) as rec,
        pytest.raises(DataError, match=r"front_left_wheel.*wheel_joints=\(left, right\)"),
    ):
        _ = rec.wheels
    with open_recording(path, wheel_joints=("rear_left_wheel", "rear_right_wheel")) as rec:
        assert rec.wheels is not None and len(rec.wheels) == 4
    # frames alone do not need the wheels: sets come without them, and say why
    path2 = target(tmp_path, "mcap", "cams")
    items += cam_items("mcap", "/camera/a/image_raw", stamps(4))
    write_bag(path2, "mcap", sorted(items, key=lambda x: x[2]))
    with open_recording(path2) as rec:
        sets = list(rec)
        assert len(sets) == 4 and all(fs.wheels is None for fs in sets)
        assert "cannot tell the left and right" in rec.warnings.examples["wheels not used"]


def pose_items(
    fmt: str, topic: str, msgtype: str, ts: list[int]
) -> list[tuple[str, str, int, Any]]:
    store = msgs.typestore(fmt == "bag1")
    T = store.types
    out = []
    for k, t in enumerate(ts):
        yaw = 0.1 * k
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(k), y=2.0 * k, z=0.5),
            orientation=T["geometry_msgs/msg/Quaternion"](
                x=0.0, y=0.0, z=np.sin(yaw / 2), w=np.cos(yaw / 2)
            ),
        )
        if msgtype == msgs.ODOMETRY:
            cov = T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36))
            twist = T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](
                    linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                    angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                ),
                covariance=np.zeros(36),
            )
            msg = T[msgs.ODOMETRY](
                header=msgs._header(store, t, "odom", 0),
                child_frame_id="base",
                pose=cov,
                twist=twist,
            )
        else:
            msg = T[msgs.POSE_STAMPED](header=msgs._header(store, t, "world", 0), pose=pose)
        out.append((topic, msgtype, t + 5_000_000, msg))
    return out


@pytest.mark.parametrize("fmt", ["sqlite3", "bag1"])
def test_ground_truth_detection_and_pose_types(tmp_path: Path, fmt: str) -> None:
    path = target(tmp_path, fmt)
    items = pose_items(fmt, "/odom", msgs.ODOMETRY, stamps(5)) + pose_items(
        fmt, "/mocap/pose", msgs.POSE_STAMPED, stamps(5)
    )
    write_bag(path, fmt, sorted(items, key=lambda x: x[2]))
    with open_recording(path) as rec:
        assert rec.ground_truth_topic == "/mocap/pose"  # /odom is wheel odometry, never truth
        gt = rec.ground_truth
        assert gt is not None
        np.testing.assert_array_equal(gt.stamps_ns, stamps(5))  # header stamps, not bag time
        np.testing.assert_allclose(gt.poses, [[k, 2.0 * k, 0.1 * k] for k in range(5)], atol=1e-12)
        odo = rec.poses("/odom")
        np.testing.assert_allclose(odo.poses[:, 2], 0.1 * np.arange(5), atol=1e-12)
        summary = rec.summary()
        line = next(t for t in summary.topics if t.topic == "/odom")
        assert line.stamp_source == "header" and line.offset_ms == pytest.approx(5.0)
    with open_recording(path, ground_truth_topic="/odom") as rec:
        assert rec.ground_truth is not None and rec.ground_truth.topic == "/odom"
    with pytest.raises(
        DataError,
        match=r"no ground-truth topic '/gps'.*/mocap/pose "
        r"\(geometry_msgs/msg/PoseStamped, 5 msgs\)",
    ):
        open_recording(path, ground_truth_topic="/gps")


def test_ambiguous_cameras_list_topics_with_types_and_counts(tmp_path: Path) -> None:
    path = target(tmp_path, "mcap")
    items = cam_items("mcap", "/camera/left/image_raw", stamps(3))
    items += cam_items("mcap", "/camera/left/image_rect", stamps(4))
    items += cam_items("mcap", "/camera/right/image_raw", stamps(3))
    write_bag(path, "mcap", sorted(items, key=lambda x: x[2]))
    with open_recording(path) as rec:
        with pytest.raises(DataError) as err:
            _ = rec.camera_names
        text = str(err.value)
        assert "several image topics for camera 'left'" in text
        assert "/camera/left/image_rect (sensor_msgs/msg/Image, 4 msgs)" in text
        assert "\n" not in text
        assert "several image topics" in str(rec.summary())  # inspect still works
    with open_recording(
        path, camera_topics=["/camera/left/image_rect", "/camera/right/image_raw"]
    ) as rec:
        assert rec.camera_names == ("left", "right")
    with pytest.raises(DataError, match="no camera topic '/cam'"):
        open_recording(path, camera_topics=["/cam"])


def test_a_given_rig_orders_and_names_the_cameras(tmp_path: Path) -> None:
    path = target(tmp_path, "mcap")
    write_run(path, "mcap", n=3)
    swapped = RIG.with_values(cameras=(RIG.cameras[1], RIG.cameras[0]))
    with open_recording(path, rig=swapped) as rec:
        assert rec.camera_names == ("right", "left")
        assert rec.rig is swapped
    other = RIG.with_values(
        cameras=(RIG.cameras[0].__class__.from_parameters("front", scale_m_per_px=1e-4),)
    )
    with (
        open_recording(path, rig=other) as rec,
        pytest.raises(DataError, match=r"no image topic for camera\(s\) \['front'\]"),
    ):
        _ = rec.camera_names


def test_truth_topic_names() -> None:
    from visiodometry.datasets.recording import is_truth_topic

    assert is_truth_topic("/ground_truth/pose") and is_truth_topic("/vicon/robot_1")
    assert is_truth_topic("/gt/odom") and is_truth_topic("/robot/odom_gt")
    assert not is_truth_topic("/odom") and not is_truth_topic("/weight_gtx")
    assert not is_truth_topic("/jackal_velocity_controller/odom")


def test_camera_names_of_topics() -> None:
    assert camera_name_of("/camera/left/image_raw") == "left"
    assert camera_name_of("/right_cam/image_raw/compressed") == "right_cam"
    assert camera_name_of("/front") == "front"


def test_dropped_frames_are_counted_and_never_paired_wrong(tmp_path: Path) -> None:
    path = target(tmp_path, "mcap")
    left = stamps(10)
    right = [
        t + 1_000_000 for k, t in enumerate(stamps(10)) if k not in (4,)
    ]  # right drops frame 4
    left = [t for k, t in enumerate(left) if k not in (7,)]  # left drops frame 7
    items = cam_items("mcap", "/camera/left/image_raw", left) + cam_items(
        "mcap", "/camera/right/image_raw", right
    )
    write_bag(path, "mcap", sorted(items, key=lambda x: x[2]))
    with open_recording(path) as rec:
        sets = list(rec)
        assert [s.index for s in sets] == list(range(8))
        pairs = [tuple(s.stamps_ns) for s in sets]
        for a, b in pairs:
            assert b - a == 1_000_000  # always the frame taken at the same time
        assert [s.skipped for s in sets] == [0, 0, 0, 0, 1, 0, 1, 0]
        assert rec.warnings.counts["dropped frames"] == 2
        assert rec.warnings.counts["unmatched frames"] == 2
        summary = rec.summary()
        assert summary.frame_sets == 8
        assert "dropped frames: 2" in str(summary)


def test_duplicate_stamp_is_a_warning_backward_stamp_an_error(tmp_path: Path) -> None:
    path = target(tmp_path, "bag1")
    ts = stamps(6)
    dup = [*ts[:3], ts[2], *ts[3:]]
    write_bag(path, "bag1", cam_items("bag1", "/camera/front/image_raw", dup))
    with open_recording(path) as rec:
        got = [t for t, _ in rec.frames("front")]
        assert got == ts
        assert rec.warnings.counts["duplicate stamps"] == 1
        assert len(list(rec)) == 6
        assert "1 duplicate stamp(s), first at message 3" in str(rec.summary())
    path2 = target(tmp_path, "bag1", "back")
    back = [*ts[:3], ts[1] + 1, *ts[4:]]
    items = cam_items("bag1", "/camera/front/image_raw", back)
    # a recorder can store a late message after later ones: give it a later bag time
    items = [
        (t, ty, log + (200_000_000 if k == 3 else 0), m) for k, (t, ty, log, m) in enumerate(items)
    ]
    write_bag(path2, "bag1", sorted(items, key=lambda x: x[2]))
    with open_recording(path2) as rec:
        with pytest.raises(
            DataError, match=r"/camera/front/image_raw: stamp goes backward at message \d \(t="
        ):
            list(rec)
        assert "backward stamp" in str(rec.summary())


def test_image_size_change_and_unknown_encoding(tmp_path: Path) -> None:
    path = target(tmp_path, "mcap")
    write_bag(path, "mcap", cam_items("mcap", "/camera/a/image_raw", stamps(5), sizes={3: (6, 8)}))
    with (
        open_recording(path) as rec,
        pytest.raises(
            DataError,
            match=r"/camera/a/image_raw message 3 \(t=.*\): image size changed from 8x8 to 8x6",
        ),
    ):
        list(rec.frames("a"))
    with open_recording(path) as rec:
        # the pipeline's readers: the sets, and one camera's part of them (read directly)
        where = r"/camera/a/image_raw message 3 \(t=1700000000.120 s\): image size changed"
        with pytest.raises(DataError, match=where):
            list(rec.frame_sets())
        with pytest.raises(DataError, match=where):
            list(rec.set_frames("a"))
    path2 = target(tmp_path, "mcap", "enc")
    write_bag(
        path2, "mcap", cam_items("mcap", "/camera/a/image_raw", stamps(2), encoding="bayer_rggb8")
    )
    with (
        open_recording(path2) as rec,
        pytest.raises(DataError, match=r"message 0 \(t=.*\): unknown image encoding 'bayer_rggb8'"),
    ):
        list(rec)


@pytest.mark.parametrize("fmt", ["mcap", "sqlite3", "bag1"])
def test_truncated_and_corrupt_bags(tmp_path: Path, fmt: str) -> None:
    path = target(tmp_path, fmt)
    write_run(path, fmt, n=30)
    data_file = (
        path if fmt == "bag1" else next(p for p in path.iterdir() if p.suffix in (".mcap", ".db3"))
    )
    raw = data_file.read_bytes()
    data_file.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DataError) as err, open_recording(path) as rec:
        list(rec)
        _ = rec.wheels
    assert str(path) in str(err.value) and "\n" not in str(err.value)
    # garbage
    data_file.write_bytes(b"\x00garbage" * 100)
    with pytest.raises(DataError, match=str(path)), open_recording(path) as rec:
        list(rec)


def test_missing_and_unknown_paths(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="recording not found"):
        open_recording(tmp_path / "nope.bag")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="not a recording"):
        open_recording(tmp_path / "empty")
    (tmp_path / "x.txt").write_text("hi")
    with pytest.raises(DataError, match="unknown recording type"):
        open_recording(tmp_path / "x.txt")
    (tmp_path / "lone.mcap").write_bytes(b"")
    with pytest.raises(DataError, match=r"without the rosbag2 metadata\.yaml"):
        open_recording(tmp_path / "lone.mcap")


def test_mcap_file_path_opens_its_rosbag2_folder(tmp_path: Path) -> None:
    path = target(tmp_path, "mcap")
    write_run(path, "mcap", n=3)
    inner = next(path.glob("*.mcap"))
    assert detect_format(inner) == ("rosbag2-mcap", path)
    with open_recording(inner) as rec:
        assert len(list(rec)) == 3


def test_folder_bad_files(tmp_path: Path) -> None:
    path = target(tmp_path, "folder")
    write_run(path, "folder", n=4)
    (path / "wheels.csv").write_text("stamp_ns,left,right\n1,2\n")
    with (
        open_recording(path) as rec,
        pytest.raises(DataError, match=r"wheels.csv: line 2: expected 3 entries"),
    ):
        _ = rec.wheels
    (path / "cameras" / "left" / "000002.png").write_bytes(b"not a png")
    with (
        open_recording(path) as rec,
        pytest.raises(DataError, match=r"000002\.png is not a readable image"),
    ):
        list(rec.frames("left"))
    # a camera's name is a folder in cameras/, never a path out of the recording: a
    # recording.yaml naming ../../elsewhere read the frames of another folder
    yaml_text = (path / "recording.yaml").read_text()
    for name in ("../../elsewhere", "..", "a/b", "a\\b", "nul\0"):
        (path / "recording.yaml").write_text(
            yaml_text.replace("- left\n", f"- {json.dumps(name)}\n")
        )
        with pytest.raises(DataError, match=r"recording.yaml: cameras\[0\]: expected a camera"):
            open_recording(path)
    (path / "recording.yaml").write_text("format: something-else\n")
    with pytest.raises(DataError, match="format: expected 'visiodometry-folder/1'"):
        open_recording(path)


def test_writer_refuses_bad_targets(tmp_path: Path) -> None:
    with pytest.raises(DataError, match=r"must end in \.bag"):
        RecordingWriter(tmp_path / "x", format="bag1", cameras=("a",))
    with pytest.raises(DataError, match="format must be one of"):
        RecordingWriter(tmp_path / "x", format="zip", cameras=("a",))
    path = target(tmp_path, "mcap")
    write_run(path, "mcap", n=2)
    with pytest.raises(OutputError, match="already exists"):
        RecordingWriter(path, format="mcap", cameras=("a",))
    # an exception inside the writer leaves no partial output and keeps the old recording
    with (
        pytest.raises(RuntimeError),
        RecordingWriter(path, format="mcap", cameras=("a",), overwrite=True) as w,
    ):
        w.write_frame("a", T0, np.zeros((4, 4), np.uint8))
        raise RuntimeError("interrupted")
    with open_recording(path) as rec:
        assert rec.camera_names == ("left", "right")
    assert [p.name for p in tmp_path.iterdir()] == ["rec"]


def test_frames_stream_in_constant_memory(tmp_path: Path) -> None:
    # 400 frame sets of 2 x 256 x 256 bytes = 52 MB of frames; iterating must hold only a few.
    path = target(tmp_path, "mcap")
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (256, 256), dtype=np.uint8)
    with RecordingWriter(path, format="mcap", cameras=("left", "right"), wheel_units=None) as w:
        for k in range(400):
            for c in ("left", "right"):
                w.write_frame(c, T0 + k * PERIOD, img)
    with open_recording(path) as rec:
        rec.summary()
        tracemalloc.start()
        n = 0
        for fs in rec:
            n += int(fs.frames[0][0, 0] >= 0)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    assert n == 400
    assert peak < 8e6, peak


def test_real_rosbag1_from_ros(shared_data: Path) -> None:
    bag = shared_data / "ros1-real" / "jackal_odom_imu.bag"
    with open_recording(bag) as rec:
        summary = rec.summary()
        counts = {t.topic: t.count for t in summary.topics}
        assert counts == {"/jackal_velocity_controller/odom": 3060, "/imu/data": 3061}
        assert summary.duration_s == pytest.approx(61.2, abs=0.1)
        odom = next(t for t in summary.topics if t.topic == "/jackal_velocity_controller/odom")
        assert odom.stamps.rate_hz == pytest.approx(50.0, rel=0.02)
        assert odom.stamp_source == "header"
        assert rec.ground_truth is None  # wheel odometry is not ground truth
        poses = rec.poses("/jackal_velocity_controller/odom")
        assert len(poses) == 3060
        assert np.all(np.diff(poses.stamps_ns) > 0)
        step = np.hypot(*np.diff(poses.poses[:, :2], axis=0).T)
        assert step.max() < 0.1  # a Jackal moves < 2 m/s: under 4 cm per 20 ms message
        with pytest.raises(
            DataError, match=r"no image topics.*/imu/data \(sensor_msgs/msg/Imu, 3061 msgs\)"
        ):
            _ = rec.camera_names


@pytest.mark.parametrize("fmt", ["mcap", "folder"])
def test_frames_are_checked_against_the_expected_size(tmp_path: Path, fmt: str) -> None:
    # frames of 64x48 px read with a plan that expects the rig's 256x256: an error on the
    # first frame, naming the camera, its topic, both sizes and who expects them; a plan
    # expecting the true size reads every frame
    path = target(tmp_path, fmt)
    write_run(path, fmt)
    with open_recording(path) as rec:
        topic = rec.camera_topics["right"]
        plan = rec.frame_plan()
        wrong = plan.expecting({"right": (256, 256)}, "the rig (--rig rig.yaml)")
        pattern = (
            rf"{topic} message 0 \(t=.*\): camera 'right' gives 64x48 px frames, but the rig "
            r"\(--rig rig.yaml\) says 256x256 px"
        )
        with pytest.raises(DataError, match=pattern):
            list(rec.frame_sets(plan=wrong))
        with pytest.raises(DataError, match=pattern):
            next(iter(rec.set_frames("right", plan=wrong)))
        right = plan.expecting({"left": (64, 48), "right": (64, 48)}, "the rig")
        assert len(list(rec.frame_sets(plan=right))) == len(plan)
        assert len(list(rec.set_frames("left", plan=right))) == len(plan)


def test_summary_reports_each_streams_coverage(tmp_path: Path) -> None:
    # issue 12: wheels.csv cut at a line end kept 58 of 644 rows and the summary said
    # "problems: none". Each stream used has its span and share of the recording's; one
    # covering under 90 % (or ending over 2 s before the others) is a problem.
    path = target(tmp_path, "folder")
    write_run(path, "folder", n=100)  # 4 s of frames, wheels and ground truth
    with open_recording(path) as rec:
        summary = rec.summary()
    assert [c.role for c in summary.coverage] == [
        "camera left",
        "camera right",
        "wheels",
        "ground truth",
    ]
    assert all(c.share > 0.99 and not c.problem for c in summary.coverage)
    assert summary.coverage_problems() == []
    wheels = path / "wheels.csv"
    lines = wheels.read_text().splitlines(keepends=True)
    wheels.write_text("".join(lines[:41]))  # 40 rows of 200: 0.8 s
    with open_recording(path) as rec:
        summary = rec.summary()
    cov = {c.role: c for c in summary.coverage}["wheels"]
    assert cov.messages == 40
    assert cov.share == pytest.approx(0.78 / 3.965, abs=0.01)
    assert cov.early_s == pytest.approx(3.96 - 0.78, abs=0.01)
    (problem,) = summary.coverage_problems(["wheels"])
    assert problem.startswith("wheels.csv (wheels): covers 0.8 s of the recording's 4.0 s (20%")
    assert summary.coverage_problems(["camera left", "camera right"]) == []
    text = summary.format_text()
    assert "problems: none" not in text and problem in text
    assert "(too short)" in next(x for x in text.splitlines() if x.startswith("  wheels "))
    # a long run: 97 % covered, but ending 3 s before the others is a problem too; starting
    # 1 s late is not (drivers start a moment apart)
    late = StreamCoverage("wheels", "/wheels", 9_000, 10**9, 97 * 10**9, 0, 100 * 10**9)
    assert "ends 3.0 s before the others" in late.problem
    assert not StreamCoverage("wheels", "/w", 9_000, 10**9, 100 * 10**9, 0, 100 * 10**9).problem
