"""Streaming writers of recordings: rosbag1, rosbag2 (mcap or sqlite3) and the plain folder.

Messages go to disk as they are written (nothing but the current chunk is held in memory),
under a temporary name next to the target; :meth:`RecordingWriter.close` moves the result
into place, so an interrupted run never leaves a half-written recording where a good one was.
The target is claimed when the writer opens (:func:`visiodometry.core.atomic.claim_output`, whose
rules say what may never be replaced): an existing path is replaced only with
``overwrite``, even an earlier recording of this writer (recordings are the inputs of other
runs and slow to make again). A recording folder carries the marker
``.visiodometry-output.json``; a rosbag1 file is recognised by its metadata topic.

Topic conventions (what the simulator writes and the readers detect)::

    /camera/<name>/image_raw             sensor_msgs/Image, mono8 (or mono16, colour)
    /camera/<name>/image_raw/compressed  sensor_msgs/CompressedImage, png or jpeg
    /wheels/ticks                        visiodometry_msgs/WheelTicks (raw counters)
    /joint_states                        sensor_msgs/JointState (wheel angles, rad)
    /ground_truth/pose                   geometry_msgs/PoseStamped (frame "world")
    /visiodometry/metadata               std_msgs/String, JSON (rigs, labels, notes)

Header stamps carry the time of the data (for a camera, the middle of the exposure); the
bag (log) time of each message may be later, as on a real robot, and defaults to the stamp.
"""

from __future__ import annotations

import contextlib
import errno
import os
import sqlite3
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, NoReturn, Protocol

import numpy as np
import numpy.typing as npt
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2

from visiodometry.core.atomic import OutputKind, claim_output
from visiodometry.core.errors import OutputError
from visiodometry.core.fileio import full_disk_error, output_error
from visiodometry.core.rig import Rig
from visiodometry.datasets import messages as msgs
from visiodometry.datasets.errors import DataError
from visiodometry.datasets.metadata import RecordingMetadata
from visiodometry.datasets.model import WheelUnits

FORMATS = ("mcap", "sqlite3", "bag1", "folder")
IMAGE_FORMATS = ("raw", "png", "jpeg")

WHEEL_TICKS_TOPIC = "/wheels/ticks"
JOINT_STATES_TOPIC = "/joint_states"
GROUND_TRUTH_TOPIC = "/ground_truth/pose"
METADATA_TOPIC = "/visiodometry/metadata"
DEFAULT_WHEEL_NAMES = ("left_wheel_joint", "right_wheel_joint")


def camera_topic(camera: str, image_format: str = "raw") -> str:
    """The topic of camera ``camera``'s images (raw or compressed)."""
    base = f"/camera/{camera}/image_raw"
    return base if image_format == "raw" else base + "/compressed"


def _bag_written_here(path: Path) -> bool:
    """Whether the rosbag1 file ``path`` was written by :class:`RecordingWriter`."""
    from rosbags.rosbag1 import Reader as Reader1

    with Reader1(path) as reader:
        return any(c.topic == METADATA_TOPIC for c in reader.connections)


#: A recording folder (rosbag2 or plain) written by :class:`RecordingWriter`.
RECORDING_FOLDER = OutputKind(
    "recording", "a recording written by this toolkit", folder=True, replace_own=False
)
#: A rosbag1 file written by :class:`RecordingWriter`.
RECORDING_BAG = OutputKind(
    "recording",
    "a rosbag1 recording written by this toolkit",
    folder=False,
    recognise=_bag_written_here,
    replace_own=False,
)


class RecordingWriter:
    """Write a recording, message by message, in one of :data:`FORMATS`.

    Parameters
    ----------
    path
        Target: a ``.bag`` file (``bag1``), a rosbag2 folder (``mcap``, ``sqlite3``) or a
        plain folder (``folder``).
    format
        ``mcap``, ``sqlite3``, ``bag1`` or ``folder``.
    cameras
        Camera names, in the rig's order (topics ``/camera/<name>/image_raw``).
    wheel_units
        ``"ticks"`` (``/wheels/ticks``), ``"rad"`` (``/joint_states``) or ``None`` (no wheels).
    wheel_names
        Joint names of the left and right wheel.
    image_format
        ``raw`` (``sensor_msgs/Image``; fastest), ``png`` or ``jpeg``
        (``sensor_msgs/CompressedImage``). The folder format always writes PNG files.
    rig, truth_rig
        Stored with the recording (the rig to process it with; the simulator's true rig).
    overwrite
        Replace an existing target (atomically, at :meth:`close`) as far as
        :func:`visiodometry.core.atomic.claim_output` allows: never a folder with a rosbag1 file, a
        file with a folder, the working directory or a folder holding it.

    Notes
    -----
    Use as a context manager: on an exception the partial output is removed.
    :attr:`metadata` may be completed (labels, notes, survey, extra) until :meth:`close`.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        format: str,
        cameras: Sequence[str],
        wheel_units: WheelUnits | None = "ticks",
        wheel_names: tuple[str, str] = DEFAULT_WHEEL_NAMES,
        image_format: str = "raw",
        rig: Rig | None = None,
        truth_rig: Rig | None = None,
        overwrite: bool = False,
    ) -> None:
        if format not in FORMATS:
            raise DataError(f"recording format must be one of {list(FORMATS)}, got {format!r}")
        if image_format not in IMAGE_FORMATS:
            raise DataError(
                f"image format must be one of {list(IMAGE_FORMATS)}, got {image_format!r}"
            )
        if not cameras or len(set(cameras)) != len(cameras):
            raise DataError(f"cameras: expected distinct camera names, got {list(cameras)}")
        if wheel_units not in (None, "ticks", "rad"):
            raise DataError(f"wheel units must be 'ticks', 'rad' or None, got {wheel_units!r}")
        self.path = Path(path)
        if format == "bag1" and self.path.suffix != ".bag":
            raise DataError(f"{self.path}: a rosbag1 file name must end in .bag")
        if format != "bag1" and self.path.suffix in (".bag", ".mcap", ".db3"):
            raise DataError(
                f"{self.path}: a {format} recording is a folder; give a folder name without "
                f"the {self.path.suffix} suffix"
            )
        self.format = format
        self.cameras = tuple(cameras)
        self.image_format = image_format
        self.metadata = RecordingMetadata(
            cameras=self.cameras,
            wheel_units=wheel_units,
            wheel_names=wheel_names if wheel_units else None,
            rig=rig,
            truth_rig=truth_rig,
        )
        try:
            self._stage = claim_output(
                self.path,
                RECORDING_BAG if format == "bag1" else RECORDING_FOLDER,
                overwrite=overwrite,
            )
        except OSError as err:
            if (full := _write_error(self.path, err)) is not None:
                raise full from err
            raise
        self._closed = False
        self._max_log_ns = 0
        self.counts: dict[str, int] = {}
        try:
            if format == "folder":
                from visiodometry.datasets.folder import FolderWriter

                self._backend: _Backend = FolderWriter(self._stage.staging, self.metadata)
            else:
                self._backend = _BagWriter(self._stage.staging, format, self.metadata, image_format)
        except BaseException as err:
            self._stage.discard()
            if (full := _write_error(self.path, err)) is not None:
                raise full from err
            raise

    # ------------------------------------------------------------------ writing

    def _check(self, stamp_ns: int, log_time_ns: int | None) -> int:
        if self._closed:
            raise DataError(f"{self.path}: writer is closed")
        if stamp_ns < 0:
            raise DataError(f"{self.path}: stamps must be >= 0 ns, got {stamp_ns}")
        log = int(stamp_ns if log_time_ns is None else log_time_ns)
        self._max_log_ns = max(self._max_log_ns, log)
        return log

    def write_frame(
        self,
        camera: str,
        stamp_ns: int,
        image: npt.NDArray[np.generic],
        *,
        log_time_ns: int | None = None,
    ) -> None:
        """One camera frame: a 2-D uint8/uint16 grey image (or ``(h, w, 3|4)`` uint8 RGB)."""
        if camera not in self.cameras:
            raise DataError(
                f"{self.path}: unknown camera {camera!r}; cameras are {list(self.cameras)}"
            )
        log = self._check(stamp_ns, log_time_ns)
        try:
            self._backend.write_frame(camera, int(stamp_ns), image, log)
        except (OSError, sqlite3.OperationalError) as err:
            self._failed(err)
        self.counts[camera] = self.counts.get(camera, 0) + 1

    def write_wheels(
        self, stamp_ns: int, left: float, right: float, *, log_time_ns: int | None = None
    ) -> None:
        """One wheel sample: raw counters (ticks) or wheel angles (rad)."""
        if self.metadata.wheel_units is None:
            raise DataError(f"{self.path}: this writer has no wheel stream (wheel_units=None)")
        log = self._check(stamp_ns, log_time_ns)
        try:
            self._backend.write_wheels(int(stamp_ns), left, right, log)
        except (OSError, sqlite3.OperationalError) as err:
            self._failed(err)
        self.counts["wheels"] = self.counts.get("wheels", 0) + 1

    def write_ground_truth(
        self, stamp_ns: int, pose: npt.ArrayLike, *, log_time_ns: int | None = None
    ) -> None:
        """One ground-truth pose ``(x_m, y_m, theta_rad)`` of the robot in the world."""
        log = self._check(stamp_ns, log_time_ns)
        p = np.asarray(pose, dtype=float).reshape(3)
        if not np.all(np.isfinite(p)):
            raise DataError(f"{self.path}: ground-truth pose at {stamp_ns} ns is not finite")
        try:
            self._backend.write_pose(int(stamp_ns), p, log)
        except (OSError, sqlite3.OperationalError) as err:
            self._failed(err)
        self.counts["ground_truth"] = self.counts.get("ground_truth", 0) + 1

    # ------------------------------------------------------------------ closing

    def close(self) -> Path:
        """Write the metadata, finish the files and move the recording into place."""
        if self._closed:
            return self.path
        self._closed = True
        try:
            self._backend.close(self.metadata, self._max_log_ns)
        except BaseException as err:
            full = _write_error(self.path, err, self._stage.staging)
            self._stage.discard()
            if full is not None:
                raise full from err
            raise
        self._stage.commit()
        return self.path

    def _failed(self, err: OSError | sqlite3.OperationalError) -> NoReturn:
        """A write failed: on a full disk, discard the partial recording and say so in one
        line; anything else is raised as it is."""
        full = _write_error(self.path, err, self._stage.staging)
        if full is None:
            raise err
        self.abort()
        raise full from err

    def abort(self) -> None:
        """Discard everything written."""
        if self._closed:
            return
        self._closed = True
        try:
            # closing files being discarded can fail again (a full disk): nothing to keep
            with contextlib.suppress(OSError, sqlite3.Error):
                self._backend.abort()
        finally:
            self._stage.discard()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def _write_error(
    target: Path, err: BaseException, staged: Path | None = None
) -> OutputError | None:
    """The one-line error of a write to ``target`` that failed with ``err``, or ``None``
    where ``err`` is to be raised as it is.

    A full disk, quota or file-size limit as :func:`visiodometry.core.fileio.full_disk_error`
    says; sqlite3 reports the first as "database or disk is full" and the last as "disk I/O
    error", without errno (a file of ``staged``, the partial recording, at the size limit
    tells which); any other sqlite3 failure to write is one line naming the output too."""
    if not isinstance(err, sqlite3.OperationalError):
        return full_disk_error(target, err)
    code = errno.ENOSPC if "is full" in str(err) else None
    if code is None and staged is not None and _at_size_limit(staged):
        code = errno.EFBIG
    if code is not None:
        return full_disk_error(target, OSError(code, os.strerror(code)))
    return output_error(target, f"{err} (sqlite3)")


def _at_size_limit(path: Path) -> bool:
    """Whether a file under ``path`` has reached the process's file-size limit."""
    try:
        import resource
    except ImportError:  # pragma: no cover (not on Windows)
        return False
    soft = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if soft == resource.RLIM_INFINITY:
        return False
    files = [path] if path.is_file() else [p for p in path.rglob("*") if p.is_file()]
    return any(p.stat().st_size >= soft for p in files)


class _Backend(Protocol):
    """What :class:`RecordingWriter` needs of a format (bags here, folders in
    :mod:`visiodometry.datasets.folder`)."""

    def write_frame(
        self, camera: str, stamp_ns: int, image: npt.NDArray[np.generic], log_ns: int
    ) -> None: ...

    def write_wheels(self, stamp_ns: int, left: float, right: float, log_ns: int) -> None: ...

    def write_pose(self, stamp_ns: int, pose: npt.NDArray[np.float64], log_ns: int) -> None: ...

    def close(self, metadata: RecordingMetadata, last_log_ns: int) -> None: ...

    def abort(self) -> None: ...


class _BagWriter:
    """rosbag1 or rosbag2 through ``rosbags``; connections are added on first use."""

    def __init__(
        self, path: Path, fmt: str, metadata: RecordingMetadata, image_format: str
    ) -> None:
        self.ros1 = fmt == "bag1"
        self.store = msgs.typestore(self.ros1)
        self.image_format = image_format
        self.wheel_units = metadata.wheel_units
        self.wheel_names = metadata.wheel_names or DEFAULT_WHEEL_NAMES
        self.writer: Writer1 | Writer2
        if self.ros1:
            self.writer = Writer1(path)
            self.serialize = self.store.serialize_ros1
        else:
            plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
            # metadata version 8: readable by ROS 2 Iron and later (rosbags writes 8 or 9)
            self.writer = Writer2(path, version=8, storage_plugin=plugin)
            self.serialize = self.store.serialize_cdr
        self.writer.open()
        self.connections: dict[str, Any] = {}
        self.seq: dict[str, int] = {}

    def _conn(self, topic: str, msgtype: str) -> Any:
        conn = self.connections.get(topic)
        if conn is None:
            conn = self.writer.add_connection(topic, msgtype, typestore=self.store)
            self.connections[topic] = conn
            self.seq[topic] = 0
        return conn

    def _write(self, topic: str, msgtype: str, msg: Any, log_ns: int) -> None:
        conn = self._conn(topic, msgtype)
        self.seq[topic] += 1
        self.writer.write(conn, log_ns, self.serialize(msg, msgtype))

    def write_frame(
        self, camera: str, stamp_ns: int, image: npt.NDArray[np.generic], log_ns: int
    ) -> None:
        topic = camera_topic(camera, self.image_format)
        seq = self.seq.get(topic, 0)
        frame_id = f"{camera}_camera"
        if self.image_format == "raw":
            msg = msgs.image_msg(self.store, stamp_ns, frame_id, image, seq=seq)
            self._write(topic, msgs.IMAGE, msg, log_ns)
        else:
            msg = msgs.compressed_msg(
                self.store, stamp_ns, frame_id, image, self.image_format, seq=seq
            )
            self._write(topic, msgs.COMPRESSED_IMAGE, msg, log_ns)

    def write_wheels(self, stamp_ns: int, left: float, right: float, log_ns: int) -> None:
        if self.wheel_units == "ticks":
            seq = self.seq.get(WHEEL_TICKS_TOPIC, 0)
            msg = msgs.wheel_ticks_msg(
                self.store, stamp_ns, self.wheel_names, int(left), int(right), seq=seq
            )
            self._write(WHEEL_TICKS_TOPIC, msgs.WHEEL_TICKS, msg, log_ns)
        else:
            seq = self.seq.get(JOINT_STATES_TOPIC, 0)
            msg = msgs.joint_state_msg(
                self.store, stamp_ns, self.wheel_names, float(left), float(right), seq=seq
            )
            self._write(JOINT_STATES_TOPIC, msgs.JOINT_STATE, msg, log_ns)

    def write_pose(self, stamp_ns: int, pose: npt.NDArray[np.float64], log_ns: int) -> None:
        seq = self.seq.get(GROUND_TRUTH_TOPIC, 0)
        msg = msgs.pose_stamped_msg(self.store, stamp_ns, "world", pose, seq=seq)
        self._write(GROUND_TRUTH_TOPIC, msgs.POSE_STAMPED, msg, log_ns)

    def close(self, metadata: RecordingMetadata, last_log_ns: int) -> None:
        self._write(
            METADATA_TOPIC,
            msgs.STRING,
            msgs.string_msg(self.store, metadata.to_json()),
            last_log_ns,
        )
        self.writer.close()

    def abort(self) -> None:
        abort = getattr(self.writer, "abort", None)
        if abort is not None:
            abort()
