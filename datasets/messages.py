"""ROS message types the toolkit reads and writes, and their conversion to arrays.

Read: ``sensor_msgs/Image`` (mono8, mono16, rgb8, bgr8, rgba8, bgra8, and the equivalent
``8UC1``/``16UC1``; rows may be padded: ``step`` is honoured), ``sensor_msgs/CompressedImage``
(png, jpeg), ``sensor_msgs/JointState`` (wheel angles in rad, joints picked by name),
``visiodometry_msgs/WheelTicks`` (raw encoder counters), ``nav_msgs/Odometry``,
``geometry_msgs/PoseStamped`` and ``geometry_msgs/PoseWithCovarianceStamped`` (planar poses
from 3-D ones), ``std_msgs/String`` (the toolkit's JSON metadata). Colour images are turned
into grey (ITU-R BT.601 luma, as OpenCV does): the toolkit works on grey images.

``visiodometry_msgs/WheelTicks`` is this toolkit's own type (ROS has no standard message
for raw encoder counters); its definition is stored in every bag that uses it::

    std_msgs/Header header
    string[] name     # wheel names, e.g. [left_wheel, right_wheel]
    int64[] ticks     # raw counter values, wrapping at 2**counter_bits (see the rig)
"""

from __future__ import annotations

import functools
import struct
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from visiodometry.datasets.errors import DataError
from visiodometry.datasets.imagefile import decode_image_file
from visiodometry.datasets.trajectory import quaternion_from_yaw, yaw_from_quaternion

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
JOINT_STATE = "sensor_msgs/msg/JointState"
WHEEL_TICKS = "visiodometry_msgs/msg/WheelTicks"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_COV_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
STRING = "std_msgs/msg/String"

IMAGE_TYPES = (IMAGE, COMPRESSED_IMAGE)
WHEEL_TYPES = (JOINT_STATE, WHEEL_TICKS)
POSE_TYPES = (ODOMETRY, POSE_STAMPED, POSE_COV_STAMPED)

WHEEL_TICKS_MSGDEF = "std_msgs/Header header\nstring[] name\nint64[] ticks\n"

# encoding -> (dtype, channels, OpenCV conversion to grey or None)
_ENCODINGS: dict[str, tuple[type[np.generic], int, int | None]] = {
    "mono8": (np.uint8, 1, None),
    "8uc1": (np.uint8, 1, None),
    "mono16": (np.uint16, 1, None),
    "16uc1": (np.uint16, 1, None),
    "rgb8": (np.uint8, 3, cv2.COLOR_RGB2GRAY),
    "bgr8": (np.uint8, 3, cv2.COLOR_BGR2GRAY),
    "rgba8": (np.uint8, 4, cv2.COLOR_RGBA2GRAY),
    "bgra8": (np.uint8, 4, cv2.COLOR_BGRA2GRAY),
}
IMAGE_ENCODINGS = tuple(_ENCODINGS)


@functools.lru_cache(maxsize=2)
def typestore(ros1: bool) -> Typestore:
    """ROS 1 (Noetic) or ROS 2 (Humble) types plus ``visiodometry_msgs/WheelTicks``."""
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(WHEEL_TICKS_MSGDEF, WHEEL_TICKS))
    return store


def has_header(store: Typestore, msgtype: str) -> bool:
    """Whether ``msgtype``'s first field is a ``std_msgs/Header``."""
    fields = store.fielddefs.get(msgtype)
    if not fields or not fields[1]:
        return False
    name, (_, sub) = fields[1][0]
    return name == "header" and sub == "std_msgs/msg/Header"


def raw_header_stamp_ns(raw: bytes | memoryview, ros1: bool) -> int:
    """The header stamp of a serialised message whose first field is a Header.

    Read from the bytes directly (no deserialisation): ROS 1 has ``uint32 seq`` then
    ``uint32 sec, uint32 nsec``; CDR has a 4-byte encapsulation header (byte 1 odd: little
    endian) then ``int32 sec, uint32 nanosec``. Raises ``ValueError`` on short data.
    """
    if len(raw) < 12:
        raise ValueError(f"message of {len(raw)} bytes is too short for a header")
    if ros1:
        sec, nsec = struct.unpack_from("<II", raw, 4)
    else:
        little = raw[1] & 1
        sec, nsec = struct.unpack_from("<iI" if little else ">iI", raw, 4)
    return int(sec) * 1_000_000_000 + int(nsec)


def header_stamps_ns(heads: npt.NDArray[np.uint8], ros1: bool) -> npt.NDArray[np.int64]:
    """:func:`raw_header_stamp_ns` of many messages at once: ``heads`` holds the first 12
    bytes of each, one per row."""
    heads = np.ascontiguousarray(heads[:, :12])
    if ros1:
        sec = heads[:, 4:8].copy().view("<u4").reshape(-1).astype(np.int64)
        nsec = heads[:, 8:12].copy().view("<u4").reshape(-1).astype(np.int64)
    else:
        little = (heads[:, 1] & 1).astype(bool)
        le_sec = heads[:, 4:8].copy().view("<i4").reshape(-1).astype(np.int64)
        be_sec = heads[:, 4:8].copy().view(">i4").reshape(-1).astype(np.int64)
        le_nsec = heads[:, 8:12].copy().view("<u4").reshape(-1).astype(np.int64)
        be_nsec = heads[:, 8:12].copy().view(">u4").reshape(-1).astype(np.int64)
        sec = np.where(little, le_sec, be_sec)
        nsec = np.where(little, le_nsec, be_nsec)
    return np.asarray(sec * 1_000_000_000 + nsec, dtype=np.int64)


def stamp_of(msg: Any) -> int:
    """Header stamp of a deserialised message, in ns."""
    st = msg.header.stamp
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)


# --------------------------------------------------------------------------- decoding


def decode_image(msg: Any, where: str) -> npt.NDArray[np.generic]:
    """A ``sensor_msgs/Image`` as a 2-D grey array (uint8, or uint16 for 16-bit images).

    Rows are ``step`` bytes apart (padding after each row is skipped); 16-bit data honours
    ``is_bigendian``. ``where`` names the topic and message in errors.
    """
    return image_from_data(
        str(msg.encoding),
        int(msg.height),
        int(msg.width),
        int(msg.step),
        int(msg.is_bigendian),
        msg.data,
        where,
    )


def image_from_data(
    encoding: str,
    height: int,
    width: int,
    step: int,
    is_bigendian: int,
    data: Any,
    where: object,
    *,
    owned: bool = False,
) -> npt.NDArray[np.generic]:
    """The grey image of a ``sensor_msgs/Image``'s fields (:func:`decode_image`).

    ``data`` is the pixel data (bytes or a uint8 array). With ``owned``, ``data`` is an
    array nobody else holds: a grey image with unpadded rows is returned as a view of it
    instead of a copy.
    """
    if owned and step == width and height > 0 and width > 0 and encoding in ("mono8", "8UC1"):
        flat = np.asarray(data, dtype=np.uint8).reshape(-1)
        if flat.size == step * height:  # the common case, in place
            return flat.reshape(height, width)
    enc = encoding
    spec = _ENCODINGS.get(enc.lower())
    if spec is None:
        raise DataError(
            f"{where}: unknown image encoding {enc!r}; expected one of {list(IMAGE_ENCODINGS)}"
        )
    dtype, channels, to_grey = spec
    h, w = height, width
    if h <= 0 or w <= 0:
        raise DataError(f"{where}: empty image ({w}x{h})")
    bpp = np.dtype(dtype).itemsize * channels
    if step < w * bpp:
        raise DataError(f"{where}: step {step} is less than width {w} x {bpp} bytes per pixel")
    data = np.asarray(data, dtype=np.uint8).reshape(-1)
    need = step * (h - 1) + w * bpp
    if data.size < need:
        raise DataError(
            f"{where}: image data has {data.size} bytes, expected at least {need} "
            f"for {w}x{h} {enc} with step {step}"
        )
    if data.size < step * h:  # last row not padded
        data = np.concatenate([data, np.zeros(step * h - data.size, dtype=np.uint8)])
    rows = data[: step * h].reshape(h, step)[:, : w * bpp]
    if np.dtype(dtype).itemsize == 2:
        order = ">u2" if is_bigendian else "<u2"
        img: npt.NDArray[np.generic] = (
            np.ascontiguousarray(rows).view(order).astype(np.uint16).reshape(h, w, channels)
        )
    else:
        img = rows.reshape(h, w, channels)
    if channels == 1:
        grey = img[:, :, 0]
        return np.ascontiguousarray(grey) if owned else np.array(grey)
    assert to_grey is not None  # every colour encoding has a conversion
    return np.asarray(cv2.cvtColor(np.ascontiguousarray(img), to_grey))


def decode_compressed(msg: Any, where: str) -> npt.NDArray[np.generic]:
    """A ``sensor_msgs/CompressedImage`` (png or jpeg) as a 2-D grey array."""
    fmt = str(msg.format).lower()
    if not any(k in fmt for k in ("png", "jpeg", "jpg")):
        raise DataError(
            f"{where}: unknown compressed image format {msg.format!r}; expected png or jpeg"
        )
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if not data.size:
        raise DataError(f"{where}: empty {msg.format!r} image data")
    # checked before decoding: the decoders print their own lines on damaged data
    img, problem = decode_image_file(data)
    if img is None:
        raise DataError(f"{where}: cannot decode the {msg.format!r} image data: {problem}")
    return img


def decode_frame(msgtype: str, msg: Any, where: str) -> npt.NDArray[np.generic]:
    """An image message of either type as a 2-D grey array."""
    if msgtype == IMAGE:
        return decode_image(msg, where)
    return decode_compressed(msg, where)


def decode_pose(msgtype: str, msg: Any) -> tuple[float, float, float]:
    """Planar pose ``(x, y, yaw)`` of an Odometry, PoseStamped or PoseWithCovarianceStamped."""
    pose = msg.pose if msgtype == POSE_STAMPED else msg.pose.pose
    p, q = pose.position, pose.orientation
    return float(p.x), float(p.y), yaw_from_quaternion(q.x, q.y, q.z, q.w)


# --------------------------------------------------------------------------- encoding


def _header(store: Typestore, stamp_ns: int, frame_id: str, seq: int) -> Any:
    Time = store.types["builtin_interfaces/msg/Time"]
    Header = store.types["std_msgs/msg/Header"]
    stamp = Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))
    if any(name == "seq" for name, _ in store.fielddefs["std_msgs/msg/Header"][1]):
        return Header(seq=seq, stamp=stamp, frame_id=frame_id)
    return Header(stamp=stamp, frame_id=frame_id)


def image_encoding(img: npt.NDArray[np.generic], colour_order: str = "rgb8") -> str:
    """The ``sensor_msgs/Image`` encoding of an array: mono8, mono16 or a colour order."""
    if img.ndim == 2 and img.dtype == np.uint8:
        return "mono8"
    if img.ndim == 2 and img.dtype == np.uint16:
        return "mono16"
    if img.ndim == 3 and img.dtype == np.uint8 and img.shape[2] in (3, 4):
        if img.shape[2] == 3:
            return colour_order if colour_order in ("rgb8", "bgr8") else "rgb8"
        return colour_order if colour_order in ("rgba8", "bgra8") else "rgba8"
    raise DataError(
        f"image of shape {img.shape} and dtype {img.dtype}: expected a 2-D uint8/uint16 array "
        "or an (h, w, 3|4) uint8 array"
    )


def image_msg(
    store: Typestore,
    stamp_ns: int,
    frame_id: str,
    img: npt.NDArray[np.generic],
    *,
    seq: int = 0,
    encoding: str | None = None,
) -> Any:
    """A ``sensor_msgs/Image`` of ``img`` (rows unpadded, little-endian)."""
    enc = encoding or image_encoding(img)
    a = np.ascontiguousarray(img)
    if a.dtype == np.uint16:
        a = a.astype("<u2")
    h, w = a.shape[:2]
    data = a.view(np.uint8).reshape(-1)
    return store.types[IMAGE](
        header=_header(store, stamp_ns, frame_id, seq),
        height=h,
        width=w,
        encoding=enc,
        is_bigendian=0,
        step=data.size // h,
        data=data,
    )


def compressed_msg(
    store: Typestore,
    stamp_ns: int,
    frame_id: str,
    img: npt.NDArray[np.generic],
    fmt: str,
    *,
    seq: int = 0,
) -> Any:
    """A ``sensor_msgs/CompressedImage`` (``fmt`` png or jpeg) of a grey or BGR image."""
    ext = {"png": ".png", "jpeg": ".jpg"}[fmt]
    params = [cv2.IMWRITE_PNG_COMPRESSION, 1] if fmt == "png" else [cv2.IMWRITE_JPEG_QUALITY, 95]
    ok, buf = cv2.imencode(ext, np.ascontiguousarray(img), params)
    if not ok:
        raise DataError(f"cannot encode image of shape {img.shape} as {fmt}")
    return store.types[COMPRESSED_IMAGE](
        header=_header(store, stamp_ns, frame_id, seq),
        format=fmt,
        data=np.asarray(buf, dtype=np.uint8).reshape(-1),
    )


def wheel_ticks_msg(
    store: Typestore, stamp_ns: int, names: tuple[str, str], left: int, right: int, *, seq: int = 0
) -> Any:
    """A ``visiodometry_msgs/WheelTicks`` with the two raw counters."""
    return store.types[WHEEL_TICKS](
        header=_header(store, stamp_ns, "", seq),
        name=list(names),
        ticks=np.array([left, right], dtype=np.int64),
    )


def joint_state_msg(
    store: Typestore,
    stamp_ns: int,
    names: tuple[str, str],
    left_rad: float,
    right_rad: float,
    *,
    seq: int = 0,
) -> Any:
    """A ``sensor_msgs/JointState`` with the two wheel angles."""
    return store.types[JOINT_STATE](
        header=_header(store, stamp_ns, "", seq),
        name=list(names),
        position=np.array([left_rad, right_rad], dtype=np.float64),
        velocity=np.zeros(0, dtype=np.float64),
        effort=np.zeros(0, dtype=np.float64),
    )


def pose_stamped_msg(
    store: Typestore, stamp_ns: int, frame_id: str, pose: npt.ArrayLike, *, seq: int = 0
) -> Any:
    """A ``geometry_msgs/PoseStamped`` of a planar pose (z = 0, rotation about z)."""
    x, y, th = (float(v) for v in np.asarray(pose, dtype=float).reshape(3))
    qx, qy, qz, qw = quaternion_from_yaw(th)
    T = store.types
    return T[POSE_STAMPED](
        header=_header(store, stamp_ns, frame_id, seq),
        pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
        ),
    )


def string_msg(store: Typestore, text: str) -> Any:
    """A ``std_msgs/String``."""
    return store.types[STRING](data=text)
