"""Reading recordings: rosbag1, rosbag2 (sqlite3 or mcap) and the plain folder format.

:func:`open_recording` detects the format from the path and returns a :class:`Recording`:
the topics it uses (chosen explicitly or detected when unambiguous), the rig stored with
it, its summary, lazily decoded camera frames, time-ordered synchronised frame sets with
the wheel samples between them, all wheel samples as arrays, ground truth, slip labels and
calibration inputs. Frames are decoded one at a time while iterating; nothing but the raw
bytes of a few frames waiting for their partners is held in memory, so a one-hour run
streams in constant memory.

Time: every stream is timed by its messages' header stamps (for a camera, the time of the
exposure), not by the bag's log time; the summary reports how the two differ. A stream
whose header stamps are all zero falls back to log time, with a counted warning.

Problems: a backward stamp in a camera or wheel stream, an unknown image encoding, an image
size changing mid-stream, or a truncated or corrupt file raise :class:`DataError` naming
the file, the topic and the message index and time. Where a run can go on, the problem is
a counted warning in :attr:`Recording.warnings` and :meth:`Recording.summary`: a dropped
frame (a gap in a camera stream), a frame without a partner in the other cameras, a
duplicate stamp (the later message is skipped), a NaN wheel angle or a missing wheel joint
(the sample is skipped).
"""

from __future__ import annotations

import heapq
import math
import os
import re
from collections.abc import Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.core.errors import option_name
from visiodometry.core.rig import Rig
from visiodometry.core.tape_marks import TapeMarks
from visiodometry.datasets import folder as fmt_folder
from visiodometry.datasets import messages as msgs
from visiodometry.datasets import wire
from visiodometry.datasets.errors import DataError
from visiodometry.datasets.metadata import RecordingMetadata
from visiodometry.datasets.model import (
    Frame,
    FrameSet,
    PoseSeries,
    SlipLabel,
    StampProblems,
    TapeNote,
    WarningCounter,
    WheelSamples,
    stamp_problems,
)
from visiodometry.datasets.storage import (
    BLOCK,
    MessageTable,
    Storage,
    StorageError,
    UnsupportedStorageError,
    narrow,
    open_storage,
    read_rosbag2_metadata,
)
from visiodometry.datasets.survey import SurveyLengths
from visiodometry.datasets.trajectory import format_stamp, yaw_from_quaternion
from visiodometry.datasets.writers import METADATA_TOPIC

# Stream types of the folder format, so that role detection treats all formats alike.
FOLDER_IMAGES = "folder/png"
FOLDER_WHEELS = "folder/wheels"
FOLDER_POSES = "folder/poses"

_IMAGE_TYPES = (*msgs.IMAGE_TYPES, FOLDER_IMAGES)
_WHEEL_TYPES = (*msgs.WHEEL_TYPES, FOLDER_WHEELS)
_POSE_TYPES = (*msgs.POSE_TYPES, FOLDER_POSES)
_IMAGE_SUFFIXES = {
    "image_raw",
    "image",
    "image_rect",
    "image_mono",
    "image_color",
    "compressed",
    "raw",
}
_TRUTH_WORDS = ("ground_truth", "groundtruth", "truth", "mocap", "vicon", "optitrack")


def is_truth_topic(topic: str) -> bool:
    """Whether a pose topic's name says it is ground truth (``/ground_truth/pose``,
    ``/mocap/robot``, ``/gt/odom``, ...)."""
    name = topic.lower().replace("-", "_")
    return any(w in name for w in _TRUTH_WORDS) or "gt" in re.split(r"[/_.]", name)


def _secs(stamp_ns: int) -> str:
    return f"{stamp_ns * 1e-9:.3f} s"


class _Where:
    """``<path>: <topic> message <i> (t=<s>)`` for error messages, formatted only when one
    is raised (a frame is decoded in a few microseconds; formatting would be a third)."""

    __slots__ = ("i", "path", "stamp", "topic")

    def __init__(self, path: Path, topic: str, i: int, stamp: int) -> None:
        self.path, self.topic, self.i, self.stamp = path, topic, i, stamp

    def __str__(self) -> str:
        return f"{self.path}: {self.topic} message {self.i} (t={_secs(self.stamp)})"

    def __format__(self, spec: str) -> str:
        return format(str(self), spec)


def camera_name_of(topic: str) -> str:
    """Camera name of an image topic: ``/camera/left/image_raw`` -> ``left``."""
    parts = [p for p in topic.split("/") if p]
    while len(parts) > 1 and parts[-1] in _IMAGE_SUFFIXES:
        parts.pop()
    return parts[-1] if parts else topic


@dataclass(frozen=True)
class Stream:
    """A topic (or folder stream) of a recording: name, message type, message count."""

    topic: str
    msgtype: str
    count: int

    def describe(self) -> str:
        """``topic (type, N msgs)`` for error messages."""
        return f"{self.topic} ({self.msgtype}, {self.count} msgs)"


def _listing(streams: Sequence[Stream]) -> str:
    return "; ".join(s.describe() for s in streams) if streams else "no topics"


@dataclass(frozen=True)
class TopicSummary:
    """Per-topic line of :class:`RecordingSummary`.

    ``stamps`` are the statistics of the stamps the toolkit uses (``stamp_source``:
    ``header``, ``bag`` or ``file``); ``offset_ms`` is the median of bag time minus header
    stamp and ``max_offset_ms`` its largest magnitude (0 where not applicable).
    """

    topic: str
    msgtype: str
    count: int
    stamps: StampProblems
    stamp_source: str
    offset_ms: float = 0.0
    max_offset_ms: float = 0.0
    role: str = ""


#: A stream the toolkit uses that covers less than this share of the recording's span, or
#: starts or ends more than ``COVERAGE_EDGE_S`` apart from it, is a problem: data that
#: stops early (a cut file, a driver that died) would otherwise give a shorter or wrong
#: result without a word.
COVERAGE_SHARE = 0.9
COVERAGE_EDGE_S = 2.0


@dataclass(frozen=True)
class StreamCoverage:
    """The time span one stream the toolkit uses covers, against the recording's.

    The recording's span runs from the first to the last stamp of the streams used
    (cameras, wheels, ground truth). ``role`` is ``camera <name>``, ``wheels`` or ``ground
    truth``; ``start_ns``/``end_ns`` the stream's first and last stamp (0 when empty).
    """

    role: str
    topic: str
    messages: int
    start_ns: int
    end_ns: int
    span_start_ns: int
    span_end_ns: int

    @property
    def duration_s(self) -> float:
        """Time from the stream's first to its last stamp."""
        return max(self.end_ns - self.start_ns, 0) * 1e-9

    @property
    def share(self) -> float:
        """Share of the recording's span the stream covers (1 for a zero-length span)."""
        span = self.span_end_ns - self.span_start_ns
        if self.messages == 0:
            return 0.0
        return min(max(self.end_ns - self.start_ns, 0) / span, 1.0) if span > 0 else 1.0

    @property
    def late_s(self) -> float:
        """How long after the recording's start the stream starts."""
        return max(self.start_ns - self.span_start_ns, 0) * 1e-9 if self.messages else 0.0

    @property
    def early_s(self) -> float:
        """How long before the recording's end the stream ends."""
        return max(self.span_end_ns - self.end_ns, 0) * 1e-9 if self.messages else 0.0

    @property
    def problem(self) -> str:
        """Why the stream covers much less than the recording, or ``""``."""
        span_s = max(self.span_end_ns - self.span_start_ns, 0) * 1e-9
        if self.messages == 0:
            return f"{self.topic} ({self.role}): no messages in a recording of {span_s:.1f} s"
        late = self.late_s > COVERAGE_EDGE_S
        early = self.early_s > COVERAGE_EDGE_S
        if not (late or early or self.share < COVERAGE_SHARE):
            return ""
        where = [f"starts {self.late_s:.1f} s after"] if late else []
        where += [f"ends {self.early_s:.1f} s before"] if early else []
        return (
            f"{self.topic} ({self.role}): covers {self.duration_s:.1f} s of the recording's "
            f"{span_s:.1f} s ({self.share:.0%}"
            + (f"; {' and '.join(where)} the others" if where else "")
            + "): its data stops short (a cut file, a stopped driver?)"
        )

    def format_line(self, width: int) -> str:
        """One line for ``inspect``: role, topic, span relative to the recording's start."""
        a = (self.start_ns - self.span_start_ns) * 1e-9 if self.messages else 0.0
        b = (self.end_ns - self.span_start_ns) * 1e-9 if self.messages else 0.0
        line = f"  {self.role:<14} {self.topic:<{width}}  {a:8.3f} to {b:8.3f} s  {self.share:4.0%}"
        return line + ("  (too short)" if self.problem else "")


@dataclass(frozen=True)
class RecordingSummary:
    """What a recording holds and what the toolkit would use from it.

    Printed by ``visiodometry inspect`` (``str(summary)``): topics with types, counts,
    rates and stamp problems, the streams chosen for cameras, wheels and ground truth (or
    why none could be chosen) and the time each covers (``coverage``), frame sets, stored
    rigs, labels, and counted warnings. A stream that covers much less of the recording
    than the others is one of the ``problems``.
    """

    path: str
    format: str
    start_ns: int
    end_ns: int
    topics: tuple[TopicSummary, ...]
    cameras: dict[str, str]
    camera_problem: str
    wheel_topic: str | None
    wheel_problem: str
    ground_truth_topic: str | None
    ground_truth_problem: str
    frame_sets: int
    sync_tolerance_ns: int
    has_rig: bool
    has_truth_rig: bool
    labels: int
    tape_marks: int
    warnings: WarningCounter
    problems: tuple[str, ...]
    coverage: tuple[StreamCoverage, ...] = ()

    def coverage_problems(self, roles: Collection[str] | None = None) -> list[str]:
        """The coverage problems of the streams in ``roles`` (``camera <name>``,
        ``wheels``, ``ground truth``; default all)."""
        return [
            c.problem for c in self.coverage if c.problem and (roles is None or c.role in roles)
        ]

    @property
    def duration_s(self) -> float:
        """Time from the first to the last stamp."""
        return max(self.end_ns - self.start_ns, 0) * 1e-9

    def format_text(self) -> str:
        """The summary as text, like ``rosbag info`` plus what the toolkit would use."""
        out = [
            f"path:      {self.path}",
            f"format:    {self.format}",
            f"duration:  {self.duration_s:.3f} s (stamps {format_stamp(self.start_ns)} "
            f"to {format_stamp(self.end_ns)} s)",
            f"messages:  {sum(t.count for t in self.topics)}",
            "topics:",
        ]
        width = max((len(t.topic) for t in self.topics), default=10)
        twidth = max((len(t.msgtype) for t in self.topics), default=10)
        for t in self.topics:
            line = f"  {t.topic:<{width}}  {t.msgtype:<{twidth}}  {t.count:>7} msgs"
            if t.stamps.rate_hz:
                line += f"  {t.stamps.rate_hz:8.2f} Hz"
            if t.stamp_source == "header" and t.max_offset_ms:
                line += (
                    f"  header stamps (bag time {t.offset_ms:+.1f} ms, "
                    f"max {t.max_offset_ms:.1f} ms)"
                )
            elif t.stamp_source == "bag":
                line += "  bag time"
            if t.role:
                line += f"  [{t.role}]"
            out.append(line)
        out.append("uses:")
        if self.cameras:
            cams = ", ".join(f"{k}={v}" for k, v in self.cameras.items())
            out.append(
                f"  cameras:      {cams} ({self.frame_sets} frame sets, "
                f"sync tolerance {self.sync_tolerance_ns * 1e-6:.1f} ms)"
            )
        else:
            out.append(f"  cameras:      none ({self.camera_problem})")
        out.append(
            f"  wheels:       {self.wheel_topic or 'none'}"
            + (f" ({self.wheel_problem})" if self.wheel_problem else "")
        )
        out.append(
            f"  ground truth: {self.ground_truth_topic or 'none'}"
            + (f" ({self.ground_truth_problem})" if self.ground_truth_problem else "")
        )
        out.append(
            f"  rig: {'stored' if self.has_rig else 'none'}; true rig: "
            f"{'stored' if self.has_truth_rig else 'none'}; slip labels: {self.labels}; "
            f"tape marks: {self.tape_marks}"
        )
        if self.coverage:
            cov = self.coverage[0]
            span = max(cov.span_end_ns - cov.span_start_ns, 0) * 1e-9
            out.append(
                f"coverage:  {span:.3f} s from {format_stamp(cov.span_start_ns)} s "
                "(times below from there)"
            )
            tw = max(len(c.topic) for c in self.coverage)
            out += [c.format_line(tw) for c in self.coverage]
        out.append("problems:" if self.problems else "problems: none")
        out += [f"  {p}" for p in self.problems]
        out.append("warnings:" if len(self.warnings) else "warnings: none")
        out += [f"  {w}" for w in self.warnings.lines()]
        return "\n".join(out)

    def __str__(self) -> str:
        return self.format_text()


@dataclass
class _Index:
    """Everything one pass over the recording (without decoding images) learns."""

    stamps: dict[str, npt.NDArray[np.int64]] = field(default_factory=dict)
    sources: dict[str, str] = field(default_factory=dict)
    offsets: dict[str, tuple[float, float]] = field(default_factory=dict)
    wheels: WheelSamples | None = None
    wheel_error: str = ""
    ground_truth: PoseSeries | None = None
    warnings: WarningCounter = field(default_factory=WarningCounter)
    # camera topic -> where each of its messages is stored
    frames: dict[str, _FrameRows] = field(default_factory=dict)


@dataclass(frozen=True)
class _FrameRows:
    """Where each message of a camera topic is stored: storage file, payload offset and
    payload size (columns of a :class:`visiodometry.datasets.storage.MessageTable`, as narrow)."""

    source: npt.NDArray[np.integer[Any]]
    offset: npt.NDArray[np.int64]
    size: npt.NDArray[np.integer[Any]]


@dataclass
class _Plan:
    """The synchronisation of the cameras: which frames form which set."""

    set_stamps: npt.NDArray[np.int64]
    member_stamps: npt.NDArray[np.int64]  # (n_sets, n_cameras)
    period_ns: int
    tolerance_ns: int
    member_messages: npt.NDArray[np.int64]  # (n_sets, n_cameras) message index in its topic


@dataclass(frozen=True)
class FrameLocations:
    """Where the frames of a :class:`FramePlan` are stored, so that another process can
    read them straight away (:meth:`Recording.set_frames`).

    ``rows[k, c]`` is ``(message index in its topic, storage file, payload offset, payload
    size)`` of camera ``c``'s frame of set ``k`` in the storage files ``storage`` (path,
    size and modification time, checked before use), on topics ``topics``: a structured
    array with fields ``message``, ``source``, ``offset``, ``size``, each as narrow as its
    values allow (about 18 bytes a frame).
    """

    storage: tuple[tuple[str, int, int], ...]
    topics: tuple[str, ...]
    rows: npt.NDArray[np.void]


@dataclass(frozen=True)
class FramePlan:
    """Which frame of each camera belongs to which synchronised set (small arrays).

    ``set_stamps[k]`` is set ``k``'s stamp (the mean of its members), ``member_stamps[k, c]``
    the stamp of camera ``cameras[c]``'s frame in it; ``period_ns`` the cameras' frame
    period and ``tolerance_ns`` the largest stamp difference within a set. Computed once
    by :meth:`Recording.frame_plan`; another process can iterate its camera's part with
    :meth:`Recording.set_frames` without computing it again, and where ``locations`` says
    where the frames are stored (bags read directly), without reading anything but them.

    ``sizes_px`` (one ``(width, height)`` or ``None`` per camera; empty for none) are the
    frame sizes a consumer expects, say from its rig (:meth:`expecting`): the first frame
    of each camera read with this plan is checked against them, an error naming
    ``size_source`` where it differs.
    """

    cameras: tuple[str, ...]
    set_stamps: npt.NDArray[np.int64]
    member_stamps: npt.NDArray[np.int64]
    period_ns: int
    tolerance_ns: int
    locations: FrameLocations | None = None
    sizes_px: tuple[tuple[int, int] | None, ...] = ()
    size_source: str = ""

    def __len__(self) -> int:
        return int(self.set_stamps.size)

    def expecting(self, sizes_px: Mapping[str, tuple[int, int]], source: str) -> FramePlan:
        """This plan, with the frames of each camera of ``sizes_px`` expected to be
        ``(width, height)`` pixels; ``source`` says who expects it in the error message
        (``"the rig (--rig rig.yaml)"``)."""
        sizes = tuple(
            (int(sizes_px[c][0]), int(sizes_px[c][1])) if c in sizes_px else None
            for c in self.cameras
        )
        return replace(self, sizes_px=sizes, size_source=source)

    def check_size(self, camera: int, frame: Frame, where: object) -> None:
        """A :class:`DataError` if camera ``camera``'s frame is not the size expected
        (:meth:`expecting`); ``where`` names the frame (file, topic, message, stamp)."""
        want = self.sizes_px[camera] if camera < len(self.sizes_px) else None
        if want is None:
            return
        h, w = int(frame.shape[0]), int(frame.shape[1])
        if (w, h) != want:
            raise DataError(
                f"{where}: camera {self.cameras[camera]!r} gives {w}x{h} px frames, but "
                f"{self.size_source or 'the rig'} says {want[0]}x{want[1]} px (its width_px, "
                "height_px): the rig does not belong to these images (a different camera "
                "mode or resolution); give the rig calibrated for them"
            )

    def skipped(self) -> npt.NDArray[np.int64]:
        """Camera periods missing before each set (0 for consecutive frames; 0 first)."""
        if self.set_stamps.size == 0 or self.period_ns <= 0:
            return np.zeros(self.set_stamps.size, dtype=np.int64)
        gaps = np.diff(self.set_stamps) / self.period_ns
        return np.concatenate([[0], np.maximum(np.rint(gaps) - 1, 0)]).astype(np.int64)


class Recording:
    """A recording opened by :func:`open_recording` (a context manager).

    Attributes and methods others build on:

    - :attr:`rig`, :attr:`truth_rig`: the rig stored with the recording (or ``None``) and
      the simulator's true rig (evaluation only).
    - :attr:`camera_names`: cameras in the rig's order (``DataError`` if ambiguous).
    - :meth:`summary`: topics, types, counts, rates, duration, gaps, stamp problems,
      counted warnings (one pass over the stamps, no image decoded).
    - :meth:`frames`: one camera's ``(stamp_ns, frame)`` pairs, decoded lazily.
    - ``iter(rec)`` / :meth:`frame_sets`: time-ordered synchronised :class:`FrameSet`.
    - :attr:`wheels`: all wheel samples (:class:`WheelSamples`) or ``None``.
    - :attr:`ground_truth`: :class:`PoseSeries` or ``None``; :meth:`poses` reads any pose
      topic.
    - :attr:`labels`, :attr:`tape_marks`, :attr:`tape_notes`, :attr:`survey`,
      :attr:`metadata`.
    """

    def __init__(
        self,
        path: Path,
        format: str,
        *,
        camera_topics: Sequence[str] | Mapping[str, str] | None,
        wheel_topic: str | None,
        ground_truth_topic: str | None,
        wheel_joints: tuple[str, str] | None,
        sync_tolerance_ns: int | None,
        rig: Rig | None = None,
    ) -> None:
        self.path = path
        self._rig_override = rig
        self.format = format
        self._req_cameras = camera_topics
        self._req_wheels = wheel_topic
        self._req_gt = ground_truth_topic
        self._wheel_joints = wheel_joints
        self._req_tolerance = sync_tolerance_ns
        self._index: _Index | None = None
        self._plan: _Plan | None = None
        self.warnings = WarningCounter()
        self.metadata = RecordingMetadata()
        self._streams: list[Stream] = []
        self._cameras: dict[str, str] = {}
        self._camera_error = ""
        self._wheel_topic: str | None = None
        self._wheel_error = ""
        self._gt_topic: str | None = None
        self._gt_error = ""

    # ------------------------------------------------------------------ set-up

    def _resolve(self) -> None:
        """Choose the streams for each role (after the subclass read streams and metadata)."""
        if self._rig_override is not None:
            self.metadata.rig = self._rig_override
        streams = self._streams
        by_topic = {s.topic: s for s in streams}
        for requested, what, parameter in (
            (self._req_wheels, "wheel", "wheel_topic"),
            (self._req_gt, "ground-truth", "ground_truth_topic"),
        ):
            if requested is not None and requested not in by_topic:
                raise DataError(
                    f"{self.path}: {option_name(parameter)}: no {what} topic {requested!r}; "
                    f"topics: {_listing(streams)}"
                )
        images = [s for s in streams if s.msgtype in _IMAGE_TYPES]
        self._cameras, self._camera_error = self._resolve_cameras(images, by_topic)
        wheel_streams = [s for s in streams if s.msgtype in _WHEEL_TYPES]
        if self._req_wheels is not None:
            if by_topic[self._req_wheels].msgtype not in _WHEEL_TYPES:
                raise DataError(
                    f"{self.path}: {option_name('wheel_topic')}: "
                    f"{by_topic[self._req_wheels].describe()} is not sensor_msgs/JointState or "
                    "visiodometry_msgs/WheelTicks"
                )
            self._wheel_topic = self._req_wheels
        elif len(wheel_streams) == 1:
            self._wheel_topic = wheel_streams[0].topic
        elif len(wheel_streams) > 1:
            self._wheel_error = (
                f"{self.path}: several wheel topics, choose one with "
                f"{option_name('wheel_topic')}: {_listing(wheel_streams)}"
            )
        pose_streams = [s for s in streams if s.msgtype in _POSE_TYPES]
        if self._req_gt is not None:
            if by_topic[self._req_gt].msgtype not in _POSE_TYPES:
                raise DataError(
                    f"{self.path}: {option_name('ground_truth_topic')}: "
                    f"{by_topic[self._req_gt].describe()} is not nav_msgs/Odometry or "
                    "geometry_msgs/PoseStamped"
                )
            self._gt_topic = self._req_gt
        else:
            truth = [s for s in pose_streams if is_truth_topic(s.topic)]
            if len(truth) == 1:
                self._gt_topic = truth[0].topic
            elif len(truth) > 1:
                self._gt_error = (
                    f"{self.path}: several ground-truth topics, choose one with "
                    f"{option_name('ground_truth_topic')}: {_listing(truth)}"
                )

    def _resolve_cameras(
        self, images: list[Stream], by_topic: dict[str, Stream]
    ) -> tuple[dict[str, str], str]:
        req = self._req_cameras
        if req is not None:
            pairs = (
                list(req.items())
                if isinstance(req, Mapping)
                else [(camera_name_of(t), t) for t in req]
            )
            # folder recordings: a camera name stands for its stream cameras/<name>
            pairs = [
                (n, t if t in by_topic or f"cameras/{t}" not in by_topic else f"cameras/{t}")
                for n, t in pairs
            ]
            for _, topic in pairs:
                if topic not in by_topic:
                    raise DataError(
                        f"{self.path}: {option_name('camera_topics')}: no camera topic "
                        f"{topic!r}; topics: {_listing(self._streams)}"
                    )
                if by_topic[topic].msgtype not in _IMAGE_TYPES:
                    raise DataError(
                        f"{self.path}: {option_name('camera_topics')}: "
                        f"{by_topic[topic].describe()} is not an image topic"
                    )
            names = [n for n, _ in pairs]
            if len(set(names)) != len(names):
                raise DataError(
                    f"{self.path}: camera topics {[t for _, t in pairs]} give the same camera name "
                    f"twice; name each camera in {option_name('camera_topics')}"
                )
            return dict(pairs), ""
        if not images:
            return {}, f"{self.path}: no image topics; topics: {_listing(self._streams)}"
        by_name: dict[str, list[Stream]] = {}
        for s in images:
            by_name.setdefault(camera_name_of(s.topic), []).append(s)
        rig = self.metadata.rig
        wanted = (
            [c.name for c in rig.cameras]
            if rig is not None
            else (list(self.metadata.cameras) or sorted(by_name))
        )
        missing = [n for n in wanted if n not in by_name]
        if missing:
            return {}, (
                f"{self.path}: no image topic for camera(s) {missing}; choose with "
                f"{option_name('camera_topics')}; image topics: {_listing(images)}"
            )
        ambiguous = [n for n in wanted if len(by_name[n]) > 1]
        if ambiguous:
            return {}, (
                f"{self.path}: several image topics for camera {ambiguous[0]!r}, choose with "
                f"{option_name('camera_topics')}: {_listing(by_name[ambiguous[0]])}"
            )
        return {n: by_name[n][0].topic for n in wanted}, ""

    # ------------------------------------------------------------------ subclass hooks

    def _build_index(self) -> _Index:
        raise NotImplementedError

    def _camera_payloads(self, cameras: Sequence[str]) -> Iterator[tuple[int, int, int, Any]]:
        """``(camera position, message index, stamp_ns, payload)`` in storage order."""
        raise NotImplementedError

    def _decode(self, camera: str, payload: Any, where: str | _Where) -> Frame:
        raise NotImplementedError

    def _read_poses(self, topic: str) -> PoseSeries:
        raise NotImplementedError

    def _storage_identity(self) -> tuple[tuple[str, int, int], ...]:
        """The storage files the index's frame locations refer to (empty: none)."""
        return ()

    def _located(self, plan: FramePlan, camera: int, topic: str) -> Iterator[_At] | None:
        """The stored frames of ``plan``'s camera ``camera`` where the plan locates them in
        this recording's storage, else ``None``."""
        return None

    def close(self) -> None:
        """Release the file handles."""

    def __enter__(self) -> Recording:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # ------------------------------------------------------------------ metadata

    @property
    def rig(self) -> Rig | None:
        """The rig given to :func:`open_recording`, else the one stored with the recording
        (the simulator stores the nominal rig), else ``None``."""
        return self.metadata.rig

    @property
    def truth_rig(self) -> Rig | None:
        """The simulator's true rig, for evaluation; ``None`` for real recordings."""
        return self.metadata.truth_rig

    @property
    def labels(self) -> tuple[SlipLabel, ...]:
        """Slip intervals injected by the simulator (empty for real recordings)."""
        return self.metadata.labels

    @property
    def tape_marks(self) -> TapeMarks | None:
        """True tape marks of a simulated tape recording."""
        return self.metadata.tape_marks

    @property
    def tape_notes(self) -> tuple[TapeNote, ...]:
        """Per-image noted tape readings of a tape recording."""
        return self.metadata.tape_notes

    @property
    def survey(self) -> SurveyLengths | None:
        """The end-pose survey lengths (paper §4.1), if stored."""
        return self.metadata.survey

    @property
    def streams(self) -> tuple[Stream, ...]:
        """All topics (or folder streams) with types and counts."""
        return tuple(self._streams)

    # ------------------------------------------------------------------ roles

    @property
    def camera_topics(self) -> dict[str, str]:
        """Camera name -> topic; ``DataError`` if they could not be chosen."""
        if not self._cameras:
            raise DataError(self._camera_error or f"{self.path}: no cameras")
        return dict(self._cameras)

    @property
    def camera_names(self) -> tuple[str, ...]:
        """Camera names, in the rig's order (camera 1 defines the V frame)."""
        return tuple(self.camera_topics)

    @property
    def wheel_topic(self) -> str | None:
        """The wheel topic used (``None`` if the recording has none)."""
        if self._wheel_error:
            raise DataError(self._wheel_error)
        return self._wheel_topic

    @property
    def ground_truth_topic(self) -> str | None:
        """The ground-truth topic used (``None`` if none was found)."""
        if self._gt_error:
            raise DataError(self._gt_error)
        return self._gt_topic

    # ------------------------------------------------------------------ index

    def _ensure_index(self) -> _Index:
        if self._index is None:
            self._index = self._build_index()
            for kind, n in self._index.warnings.counts.items():
                self.warnings.add(kind, self._index.warnings.examples[kind], n)
        return self._index

    @property
    def wheels(self) -> WheelSamples | None:
        """All wheel samples of the run, or ``None`` if the recording has no wheel topic."""
        topic = self.wheel_topic
        if topic is None:
            return None
        index = self._ensure_index()
        if index.wheel_error:
            raise DataError(index.wheel_error)
        self._check_monotonic(topic, index)
        return index.wheels

    @property
    def ground_truth(self) -> PoseSeries | None:
        """Ground-truth poses of the robot in the world, or ``None``."""
        if self.ground_truth_topic is None:
            return None
        return self._ensure_index().ground_truth

    def poses(self, topic: str) -> PoseSeries:
        """Planar poses of any Odometry/PoseStamped topic (for example wheel odometry)."""
        by_topic = {s.topic: s for s in self._streams}
        if topic not in by_topic or by_topic[topic].msgtype not in _POSE_TYPES:
            poses = [s for s in self._streams if s.msgtype in _POSE_TYPES]
            raise DataError(f"{self.path}: no pose topic {topic!r}; pose topics: {_listing(poses)}")
        return self._read_poses(topic)

    def _check_monotonic(self, topic: str, index: _Index) -> None:
        t = index.stamps.get(topic)
        if t is None or t.size < 2:
            return
        back = np.flatnonzero(np.diff(t) < 0)
        if back.size:
            i = int(back[0]) + 1
            raise DataError(
                f"{self.path}: {topic}: stamp goes backward at message {i} "
                f"(t={_secs(int(t[i]))}, {(t[i - 1] - t[i]) * 1e-6:.3f} ms before message {i - 1})"
            )

    # ------------------------------------------------------------------ synchronisation

    def _ensure_plan(self) -> _Plan:
        if self._plan is not None:
            return self._plan
        index = self._ensure_index()
        names = self.camera_names
        topics = [self._cameras[n] for n in names]
        valid: list[npt.NDArray[np.int64]] = []
        kept: list[npt.NDArray[np.int64]] = []  # message index in the topic of each valid one
        for _name, topic in zip(names, topics):
            self._check_monotonic(topic, index)
            t = index.stamps[topic]
            keep = np.concatenate([[True], np.diff(t) > 0]) if t.size else np.zeros(0, dtype=bool)
            valid.append(t[keep])
            kept.append(np.flatnonzero(keep))
        ref = valid[0]
        period = int(np.median(np.diff(ref))) if ref.size > 1 else 40_000_000
        tol = int(self._req_tolerance) if self._req_tolerance is not None else max(period // 4, 1)
        matched = np.ones(ref.size, dtype=bool)
        partner: list[npt.NDArray[np.int64]] = [ref]
        position: list[npt.NDArray[np.int64]] = [np.arange(ref.size)]
        refs = ref.tolist()
        for ci in range(1, len(names)):
            other = valid[ci].tolist()
            n_other = len(other)
            found = [-1] * len(refs)
            j = 0
            for i, tr in enumerate(refs):
                while j < n_other and other[j] < tr - tol:
                    j += 1
                if j < n_other and abs(other[j] - tr) <= tol:
                    found[i] = j
                    j += 1
            idx = np.array(found, dtype=np.int64)
            matched &= idx >= 0
            mate = valid[ci][np.maximum(idx, 0)] if n_other else np.full(idx.size, -1)
            partner.append(np.where(idx >= 0, mate, -1))
            position.append(np.maximum(idx, 0))
        member_stamps = (
            np.stack([p[matched] for p in partner], axis=1)
            if ref.size
            else np.zeros((0, len(names)), dtype=np.int64)
        )
        member_messages = (
            np.stack([kept[c][p[matched]] for c, p in enumerate(position)], axis=1)
            if ref.size
            else np.zeros((0, len(names)), dtype=np.int64)
        )
        set_stamps = (
            np.rint(member_stamps.mean(axis=1)).astype(np.int64)
            if member_stamps.size
            else np.zeros(0, dtype=np.int64)
        )
        for ci, (_name, topic) in enumerate(zip(names, topics)):
            unmatched = int(valid[ci].size - member_stamps.shape[0])
            if unmatched:
                first = int(valid[ci][~np.isin(valid[ci], member_stamps[:, ci])][0])
                self.warnings.add(
                    "unmatched frames",
                    f"{topic}: frame at t={_secs(first)} has no partner within {tol * 1e-6:.1f} ms",
                    unmatched,
                )
            probs = stamp_problems(index.stamps[topic])
            if probs.missing:
                self.warnings.add(
                    "dropped frames",
                    f"{topic}: {probs.missing} frame(s) missing, longest gap "
                    f"{probs.longest_gap_ns * 1e-6:.1f} ms at t={_secs(probs.longest_gap_at_ns)}",
                    probs.missing,
                )
        self._plan = _Plan(set_stamps, member_stamps, period, tol, member_messages)
        return self._plan

    def frame_sets(self, *, plan: FramePlan | None = None) -> Iterator[FrameSet]:
        """Time-ordered synchronised frame sets (one frame per camera) with wheel samples.

        Frames of different cameras are matched by stamp within the sync tolerance (a
        quarter of the first camera's frame period unless given); a frame without partners
        is skipped and counted (``unmatched frames``), and :attr:`FrameSet.skipped` tells
        the consumer how many frame periods a step spans. Frames are decoded as their set
        is yielded. If the wheel topic or joints could not be chosen, the sets carry no
        wheel samples (``wheels not used`` warning; :attr:`wheels` raises the reason).

        ``plan``, this recording's :meth:`frame_plan`, may say what frame sizes to expect
        (:meth:`FramePlan.expecting`); each camera's first frame is checked against them.
        A frame whose size differs from its camera's first is always an error.

        A recording is read by one thread at a time: iterate here and hand the frames to
        worker threads.
        """
        expect = plan
        sync = self._ensure_plan()
        names = self.camera_names
        index = self._ensure_index()
        unresolved = self._wheel_error or index.wheel_error
        if unresolved:
            # Frames do not need wheels: say why there are none rather than refuse.
            self.warnings.add("wheels not used", unresolved)
            wheels = None
        else:
            wheels = self.wheels
        n_sets = sync.set_stamps.size
        buffer: dict[int, dict[int, tuple[int, Any]]] = {}
        # per camera: frame stamp -> set (made here, not kept with the plan: a dict entry
        # per frame set would make the plan of a long recording ten times its arrays' size)
        filled = [
            {int(t): k for k, t in enumerate(sync.member_stamps[:, ci])} for ci in range(len(names))
        ]
        next_pos = 0
        shapes: dict[int, tuple[tuple[int, ...], str | _Where]] = {}
        prev_stamp: int | None = None
        for ci, msg_i, stamp, payload in self._camera_payloads(names):
            pos = filled[ci].pop(stamp, None)
            if pos is None:
                continue
            buffer.setdefault(pos, {})[ci] = (msg_i, payload)
            while next_pos in buffer and len(buffer[next_pos]) == len(names):
                parts = buffer.pop(next_pos)
                frames = []
                for c in range(len(names)):
                    mi, pl = parts[c]
                    st = int(sync.member_stamps[next_pos, c])
                    where = _Where(self.path, self._cameras[names[c]], mi, st)
                    frame = self._decode(names[c], pl, where)
                    self._check_shape(shapes, c, frame, where, expect)
                    frames.append(frame)
                stamp_ns = int(sync.set_stamps[next_pos])
                skipped = 0
                if prev_stamp is not None and sync.period_ns > 0:
                    skipped = max(round((stamp_ns - prev_stamp) / sync.period_ns) - 1, 0)
                yield FrameSet(
                    index=next_pos,
                    stamp_ns=stamp_ns,
                    cameras=names,
                    stamps_ns=tuple(int(v) for v in sync.member_stamps[next_pos]),
                    frames=tuple(frames),
                    wheels=None if wheels is None else wheels.between(prev_stamp, stamp_ns),
                    skipped=skipped,
                )
                prev_stamp = stamp_ns
                next_pos += 1
        if next_pos < n_sets:
            raise DataError(
                f"{self.path}: frame set {next_pos} of {n_sets} "
                f"(t={_secs(int(sync.set_stamps[next_pos]))}) "
                "could not be read back: the file changed or its messages are out of order"
            )

    def __iter__(self) -> Iterator[FrameSet]:
        return self.frame_sets()

    def frame_plan(self) -> FramePlan:
        """The synchronisation of the cameras into frame sets (what :meth:`frame_sets` uses)."""
        plan = self._ensure_plan()
        topics = tuple(self._cameras[n] for n in self.camera_names)
        index = self._ensure_index()
        storage = self._storage_identity()
        locations = None
        if storage and all(t in index.frames for t in topics):
            where = [index.frames[t] for t in topics]
            kind = np.dtype(
                [
                    ("message", narrow(plan.member_messages, np.uint32).dtype),
                    ("source", np.result_type(*(w.source for w in where))),
                    ("offset", np.int64),
                    ("size", np.result_type(*(w.size for w in where))),
                ]
            )
            rows = np.zeros((len(plan.set_stamps), len(topics)), dtype=kind)
            for c, (w, m) in enumerate(zip(where, plan.member_messages.T)):
                rows["message"][:, c] = m
                rows["source"][:, c] = w.source[m]
                rows["offset"][:, c] = w.offset[m]
                rows["size"][:, c] = w.size[m]
            locations = FrameLocations(storage, topics, rows)
        return FramePlan(
            cameras=tuple(self.camera_names),
            set_stamps=plan.set_stamps,
            member_stamps=plan.member_stamps,
            period_ns=plan.period_ns,
            tolerance_ns=plan.tolerance_ns,
            locations=locations,
        )

    def set_frames(
        self, camera: str, *, plan: FramePlan | None = None
    ) -> Iterator[tuple[int, int, Frame]]:
        """One camera's part of the frame sets: ``(set index, stamp_ns, frame)`` in order.

        Exactly the frames :meth:`frame_sets` would yield for ``camera``, decoded lazily, so
        that each camera can be processed on its own (in its own process). ``plan`` is the
        :meth:`frame_plan` of this recording (computed here when not given).
        """
        plan = plan or self.frame_plan()
        if camera not in plan.cameras or camera not in self.camera_topics:
            raise DataError(f"{self.path}: no camera {camera!r}; cameras are {list(plan.cameras)}")
        ci = plan.cameras.index(camera)
        topic = self._cameras[camera]
        shapes: dict[int, tuple[tuple[int, ...], str | _Where]] = {}
        located = self._located(plan, ci, topic)
        if located is not None:
            # the plan says where each frame is: read those alone, no pass over the topic
            stamps = map(int, plan.member_stamps[:, ci])
            for k, (stamp, payload) in enumerate(zip(stamps, located)):
                where = _Where(self.path, topic, payload.message, stamp)
                frame = self._decode(camera, payload, where)
                self._check_shape(shapes, 0, frame, where, plan, ci)
                yield k, stamp, frame
            return
        members = {int(t): k for k, t in enumerate(plan.member_stamps[:, ci])}
        for _, msg_i, stamp, payload in self._camera_payloads([camera]):
            pos = members.pop(stamp, None)
            if pos is None:
                continue
            where = _Where(self.path, topic, msg_i, stamp)
            frame = self._decode(camera, payload, where)
            self._check_shape(shapes, 0, frame, where, plan, ci)
            yield pos, stamp, frame
        if members:
            first = min(members.values())
            when = _secs(int(plan.set_stamps[first]))
            raise DataError(
                f"{self.path}: {topic}: frame of set {first} (t={when}) could not be read "
                "back: the file changed or its messages are out of order"
            )

    @staticmethod
    def _check_shape(
        shapes: dict[int, tuple[tuple[int, ...], str | _Where]],
        camera: int,
        frame: Frame,
        where: str | _Where,
        plan: FramePlan | None = None,
        plan_camera: int | None = None,
    ) -> None:
        """The frame's size against its camera's first frame's, and the first against
        ``plan``'s expected sizes (camera ``plan_camera`` of the plan, default ``camera``):
        an error naming the frame (file, topic, message index and stamp)."""
        first = shapes.get(camera)
        if first is None:
            if plan is not None:
                plan.check_size(camera if plan_camera is None else plan_camera, frame, where)
            shapes[camera] = (frame.shape, where)
        elif frame.shape != first[0]:
            raise DataError(
                f"{where}: image size changed from {first[0][1]}x{first[0][0]} to "
                f"{frame.shape[1]}x{frame.shape[0]} mid-stream"
            )

    def frames(self, camera: str) -> Iterator[tuple[int, Frame]]:
        """One camera's ``(stamp_ns, frame)`` in time order, decoded lazily.

        Duplicate stamps are skipped (counted warning); a backward stamp is an error.
        """
        if camera not in self.camera_topics:
            raise DataError(
                f"{self.path}: no camera {camera!r}; cameras are {list(self.camera_names)}"
            )
        topic = self._cameras[camera]
        last: int | None = None
        shapes: dict[int, tuple[tuple[int, ...], str | _Where]] = {}
        for _, msg_i, stamp, payload in self._camera_payloads([camera]):
            where = _Where(self.path, topic, msg_i, stamp)
            if last is not None and stamp < last:
                raise DataError(f"{where}: stamp goes backward ({(last - stamp) * 1e-6:.3f} ms)")
            if last is not None and stamp == last:
                self.warnings.add(
                    "duplicate stamps", f"{where}: same stamp as the previous frame; skipped"
                )
                continue
            last = stamp
            frame = self._decode(camera, payload, where)
            self._check_shape(shapes, 0, frame, where)
            yield stamp, frame

    # ------------------------------------------------------------------ summary

    def summary(self) -> RecordingSummary:
        """The recording's topics and problems, and what the toolkit would use (cheap: one
        pass over the messages' stamps, no image decoded)."""
        index = self._ensure_index()
        problems: list[str] = []
        roles: dict[str, str] = {t: f"camera {n}" for n, t in self._cameras.items()}
        if self._wheel_topic:
            roles[self._wheel_topic] = "wheels"
        if self._gt_topic:
            roles[self._gt_topic] = "ground truth"
        roles.setdefault(METADATA_TOPIC, "metadata")
        topics = []
        for s in self._streams:
            t = index.stamps.get(s.topic, np.zeros(0, dtype=np.int64))
            probs = stamp_problems(t)
            if probs.duplicates:
                problems.append(
                    f"{s.topic}: {probs.duplicates} duplicate stamp(s), first at "
                    f"{self._describe(s.topic, t, probs.first_duplicate)}"
                )
            if probs.backward:
                problems.append(
                    f"{s.topic}: {probs.backward} backward stamp(s), first at "
                    f"{self._describe(s.topic, t, probs.first_backward)}"
                )
            if probs.gaps and s.topic in roles and roles[s.topic] != "metadata":
                problems.append(
                    f"{s.topic}: {probs.gaps} gap(s), {probs.missing} message(s) missing, longest "
                    f"{probs.longest_gap_ns * 1e-6:.1f} ms at t={_secs(probs.longest_gap_at_ns)}"
                )
            off, mx = index.offsets.get(s.topic, (0.0, 0.0))
            topics.append(
                TopicSummary(
                    s.topic,
                    s.msgtype,
                    s.count,
                    probs,
                    index.sources.get(s.topic, "bag"),
                    off,
                    mx,
                    roles.get(s.topic, ""),
                )
            )
        n_sets, tol = 0, 0
        cam_problem = self._camera_error
        if self._cameras:
            try:
                plan = self._ensure_plan()
                n_sets, tol = int(plan.set_stamps.size), plan.tolerance_ns
            except DataError as err:
                cam_problem = str(err)
                problems.append(str(err))
        wheel_problem = self._wheel_error or index.wheel_error
        coverage = self._coverage(index)
        problems += [c.problem for c in coverage if c.problem]
        all_t = [t for t in index.stamps.values() if t.size]
        start = int(min(t.min() for t in all_t)) if all_t else 0
        end = int(max(t.max() for t in all_t)) if all_t else 0
        meta = self.metadata
        return RecordingSummary(
            path=str(self.path),
            format=self.format,
            start_ns=start,
            end_ns=end,
            topics=tuple(topics),
            cameras=dict(self._cameras),
            camera_problem=cam_problem,
            wheel_topic=self._wheel_topic,
            wheel_problem=wheel_problem,
            ground_truth_topic=self._gt_topic,
            ground_truth_problem=self._gt_error,
            frame_sets=n_sets,
            sync_tolerance_ns=tol,
            has_rig=meta.rig is not None,
            has_truth_rig=meta.truth_rig is not None,
            labels=len(meta.labels),
            tape_marks=0 if meta.tape_marks is None else len(meta.tape_marks),
            warnings=self.warnings,
            problems=tuple(problems),
            coverage=coverage,
        )

    def _coverage(self, index: _Index) -> tuple[StreamCoverage, ...]:
        """The time each stream the toolkit uses covers (:class:`StreamCoverage`)."""
        used = [(f"camera {n}", t) for n, t in self._cameras.items()]
        if self._wheel_topic:
            used.append(("wheels", self._wheel_topic))
        if self._gt_topic:
            used.append(("ground truth", self._gt_topic))
        # a stream whose stamps go backward has no span (that is its own problem, and an
        # error where it is used): it neither gets a coverage nor sets the recording's
        stamps = [index.stamps.get(t, np.zeros(0, dtype=np.int64)) for _, t in used]
        kept = [(u, t) for u, t in zip(used, stamps) if not np.any(np.diff(t) < 0)]
        used, stamps = [u for u, _ in kept], [t for _, t in kept]
        filled = [t for t in stamps if t.size]
        if not filled:
            return ()
        lo = int(min(int(t.min()) for t in filled))
        hi = int(max(int(t.max()) for t in filled))
        return tuple(
            StreamCoverage(
                role,
                topic,
                int(t.size),
                int(t.min()) if t.size else 0,
                int(t.max()) if t.size else 0,
                lo,
                hi,
            )
            for (role, topic), t in zip(used, stamps)
        )

    @staticmethod
    def _describe(topic: str, t: npt.NDArray[np.int64], what: str) -> str:
        try:
            i = int(what.split()[-1])
            return f"{what} (t={_secs(int(t[i]))})"
        except (ValueError, IndexError):
            return what


# =========================================================================== bags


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
            if _DIRECT and self._direct is not None and self._direct.seekable:
                self._release_reader()
        return self._direct if _DIRECT else None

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


def _why(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) < 200 else text[:197] + "..."


_DIRECT = True  # read uncompressed storage directly (tests compare with the rosbags path)


@dataclass(frozen=True, slots=True)
class _Located:
    """A camera message in a :class:`visiodometry.datasets.storage.MessageTable`, read when
    decoded."""

    table: MessageTable
    row: int


@dataclass(frozen=True, slots=True)
class _At:
    """A stored camera message (message index in its topic, storage file, payload offset
    and size), read when decoded."""

    message: int
    source: int
    offset: int
    size: int


def _ats(rows: npt.NDArray[np.void]) -> Iterator[_At]:
    """The stored frames of :attr:`FrameLocations.rows` of one camera, made as they are
    read (a list of them would be ten times the rows' size)."""
    for k in range(0, rows.size, BLOCK):
        for m, src, off, size in rows[k : k + BLOCK].tolist():
            yield _At(m, src, off, size)


class _FirstError:
    """The problem of the earliest message (storage order) among several found apart, so
    that a pass decoding streams apart reports what the message-by-message pass would."""

    def __init__(self) -> None:
        self.at: int | None = None
        self.error: DataError | None = None

    def add(self, row: int, error: DataError) -> None:
        if self.at is None or row < self.at:
            self.at, self.error = row, error

    def raise_first(self) -> None:
        if self.error is not None:
            raise self.error


@dataclass
class _Stream:
    """A topic decoded a layout at a time (:meth:`BagRecording._stream`): ``groups`` of
    ``(positions, their strings, field columns)`` and the ``single`` messages deserialised
    on their own, ``(position, message)`` in order."""

    groups: list[
        tuple[npt.NDArray[np.int64], dict[str, str | list[str]], dict[str, npt.NDArray[Any]]]
    ]
    single: list[tuple[int, Any]]


def _names(strings: dict[str, str | list[str]]) -> list[str]:
    names = strings.get("name", [])
    return [names] if isinstance(names, str) else list(names)


class _WheelDecoder:
    """Collects wheel samples from JointState or WheelTicks messages, picking the joints."""

    def __init__(
        self,
        rec: BagRecording,
        topic: str | None,
        msgtype: str | None,
        joints: tuple[str, str] | None,
        index: _Index,
    ) -> None:
        self.rec = rec
        self.topic = topic or ""
        self.ticks = msgtype == msgs.WHEEL_TICKS
        self.joints = joints
        self.index = index
        self.names: tuple[str, str] | None = None
        self.stamps: list[int] = []
        self.left: list[float] = []
        self.right: list[float] = []
        self.error = ""
        # decoded a block at a time (add_stream): the samples of each block, and the first
        # message and the count of those skipped (1: joint missing, 2: NaN)
        self._parts: list[tuple[npt.NDArray[Any], ...]] = []
        self._skipped: dict[int, tuple[int, int]] = {}

    def _pick(self, names: list[str], values: int) -> tuple[str, str] | None:
        if self.joints is not None:
            missing = [j for j in self.joints if j not in names]
            if missing:
                self.error = (
                    f"{self.rec.path}: {self.topic}: no wheel joint(s) {missing} (from "
                    f"{option_name('wheel_joints')}); joints are {names}"
                )
                return None
            return self.joints
        if not names and values == 2:
            return ("0", "1")
        lefts = [n for n in names if "left" in n.lower()]
        rights = [n for n in names if "right" in n.lower()]
        for side in (lefts, rights):
            if len(side) > 1:
                wheel = [n for n in side if "wheel" in n.lower()]
                side[:] = wheel if len(wheel) == 1 else side
        if len(lefts) == 1 and len(rights) == 1:
            return lefts[0], rights[0]
        self.error = (
            f"{self.rec.path}: {self.topic}: cannot tell the left and right wheel joints "
            f"apart among {names}; choose them with "
            f"{option_name('wheel_joints', 'wheel_joints=(left, right)')}"
        )
        return None

    def add(self, i: int, log_ns: int, msg: Any) -> None:
        if self.error:
            return
        names = [str(n) for n in msg.name]
        values = np.asarray(msg.ticks if self.ticks else msg.position)
        if self.names is None:
            self.names = self._pick(names, values.size)
            if self.names is None:
                return
        where = f"{self.topic} message {i} (t={_secs(log_ns)})"
        try:
            if self.names == ("0", "1"):
                li, ri = 0, 1
            else:
                li, ri = names.index(self.names[0]), names.index(self.names[1])
            lv, rv = values[li], values[ri]
        except (ValueError, IndexError):
            self.index.warnings.add(
                "missing wheel joint", f"{where}: joint {list(self.names)} missing; sample skipped"
            )
            return
        if not self.ticks and not (math.isfinite(float(lv)) and math.isfinite(float(rv))):
            self.index.warnings.add(
                "NaN wheel angle", f"{where}: NaN joint position; sample skipped"
            )
            return
        self.stamps.append(msgs.stamp_of(msg) or log_ns)
        self.left.append(lv)
        self.right.append(rv)

    def fields(self) -> list[str]:
        """The fields :meth:`add_stream` reads."""
        return ["header.stamp.sec", "header.stamp.nanosec", "ticks" if self.ticks else "position"]

    def add_stream(self, dec: _Stream, logs: npt.NDArray[np.int64], first: int = 0) -> None:
        """A block of the topic's messages (messages ``first``, ... of it, their bag times
        ``logs``), decoded a layout at a time: the samples, warnings and joint choice that
        :meth:`add` of each message in turn gives (blocks in order; then :meth:`finish`)."""
        n = logs.size
        field = self.fields()
        if self.error:
            return
        if first == 0:
            head: tuple[list[str], int] | None = None  # message 0's joint names and values
            for j, msg in dec.single:
                if j == 0:
                    head = (
                        [str(x) for x in msg.name],
                        np.asarray(msg.ticks if self.ticks else msg.position).size,
                    )
            for idx, strings, cols in dec.groups:
                if idx.size and idx[0] == 0:
                    head = _names(strings), int(cols[field[2]].shape[1])
            if head is None:
                return  # no messages, or message 0 could not be decoded (an error is raised)
            if self.names is None:
                self.names = self._pick(*head)
        if self.names is None:
            return
        status = np.full(n, -1, dtype=np.int8)  # 0 sample, 1 joint missing, 2 NaN
        stamps = np.zeros(n, dtype=np.int64)
        dtype = np.int64 if self.ticks else np.float64
        left, right = np.zeros(n, dtype=dtype), np.zeros(n, dtype=dtype)
        parts = [(idx, _names(strings), cols) for idx, strings, cols in dec.groups]
        for j, msg in dec.single:
            vals = np.asarray(msg.ticks if self.ticks else msg.position, dtype=dtype)
            st = msg.header.stamp
            cols = {field[0]: np.array([st.sec]), field[1]: np.array([st.nanosec])}
            cols[field[2]] = vals.reshape(1, -1)
            parts.append((np.array([j]), [str(x) for x in msg.name], cols))
        for idx, names, cols in parts:
            vals = cols[field[2]]
            st = cols[field[0]].astype(np.int64) * 1_000_000_000 + cols[field[1]].astype(np.int64)
            stamps[idx] = np.where(st == 0, logs[idx], st)  # as stamp_of(msg) or log time
            if self.names == ("0", "1"):
                li, ri = 0, 1
            elif self.names[0] in names and self.names[1] in names:
                li, ri = names.index(self.names[0]), names.index(self.names[1])
            else:
                li = ri = vals.shape[1]
            if max(li, ri) >= vals.shape[1]:
                status[idx] = 1
                continue
            lv, rv = vals[:, li], vals[:, ri]
            left[idx], right[idx] = lv, rv
            bad = np.zeros(idx.size, dtype=bool)
            if not self.ticks:
                bad = ~(np.isfinite(lv) & np.isfinite(rv))
            status[idx] = np.where(bad, 2, 0)
        for code in (1, 2):
            hit = np.flatnonzero(status == code)
            if hit.size:
                at, count = self._skipped.get(code, (first + int(hit[0]), 0))
                self._skipped[code] = (at, count + int(hit.size))
        ok = status == 0
        self._parts.append((stamps[ok], left[ok], right[ok]))

    def finish(self, logs: npt.NDArray[np.int64]) -> None:
        """The warnings of the samples :meth:`add_stream` skipped (``logs``: the bag times
        of all the topic's messages)."""
        if self.names is None:
            return
        for code, kind, what in (
            (1, "missing wheel joint", f"joint {list(self.names)} missing; sample skipped"),
            (2, "NaN wheel angle", "NaN joint position; sample skipped"),
        ):
            if code in self._skipped:
                i, count = self._skipped[code]
                where = f"{self.topic} message {i} (t={_secs(int(logs[i]))})"
                self.index.warnings.add(kind, f"{where}: {what}", count)

    def samples(self) -> WheelSamples | None:
        self.index.wheel_error = self.error
        if not self.topic or self.error:
            return None
        names = self.names if self.names and self.names != ("0", "1") else ("left", "right")
        if self._parts:  # decoded a block at a time: the arrays, joined once
            stamps = np.concatenate([b[0] for b in self._parts])
            left = np.concatenate([b[1] for b in self._parts])
            right = np.concatenate([b[2] for b in self._parts])
            self._parts = []
        else:
            stamps = np.array(self.stamps, dtype=np.int64)
            left, right = np.array(self.left), np.array(self.right)
        if not stamps.size:
            self.index.wheel_error = f"{self.rec.path}: {self.topic}: no usable wheel samples"
            return None
        return WheelSamples(
            stamps.astype(np.int64, copy=False),
            left,
            right,
            "ticks" if self.ticks else "rad",
            self.topic,
            names,
        )


# =========================================================================== folders


class FolderRecording(Recording):
    """A recording in the plain folder format (:mod:`visiodometry.datasets.folder`)."""

    def __init__(self, path: Path, **kw: Any) -> None:
        super().__init__(path, "folder", **kw)
        self.metadata = fmt_folder.read_folder_metadata(path)
        self._frame_index: dict[str, tuple[npt.NDArray[np.int64], list[Path]]] = {}
        streams = []
        for cam in self.metadata.cameras:
            stamps, files = fmt_folder.read_frame_index(path, cam)
            self._frame_index[cam] = (stamps, files)
            streams.append(Stream(f"cameras/{cam}", FOLDER_IMAGES, len(files)))
        if self.metadata.wheel_units is not None:
            n = _count_rows(path / "wheels.csv")
            streams.append(Stream("wheels.csv", FOLDER_WHEELS, n))
        if (path / "ground_truth.csv").exists():
            streams.append(
                Stream("ground_truth.csv", FOLDER_POSES, _count_rows(path / "ground_truth.csv"))
            )
        self._streams = streams
        self._resolve()

    def _build_index(self) -> _Index:
        index = _Index()
        for cam, (stamps, _) in self._frame_index.items():
            index.stamps[f"cameras/{cam}"] = stamps
            index.sources[f"cameras/{cam}"] = "file"
        if self._wheel_topic is not None:
            names = self.metadata.wheel_names or ("left", "right")
            wheels, warnings = fmt_folder.read_folder_wheels(
                self.path, self.metadata.wheel_units or "rad", names
            )
            for w in warnings:
                index.warnings.add("NaN wheel angle", w)
            index.wheels = wheels
            index.stamps["wheels.csv"] = wheels.stamps_ns
            index.sources["wheels.csv"] = "file"
        gt = fmt_folder.read_folder_poses(self.path)
        if gt is not None:
            index.stamps["ground_truth.csv"] = gt.stamps_ns
            index.sources["ground_truth.csv"] = "file"
            if self._gt_topic is not None:
                index.ground_truth = gt
        return index

    def _camera_payloads(self, cameras: Sequence[str]) -> Iterator[tuple[int, int, int, Any]]:
        # each camera in file order, cameras merged by stamp: the order a bag holds them in
        lists = []
        for ci, cam in enumerate(cameras):
            stamps, files = self._frame_index[self._cameras[cam].split("/", 1)[1]]
            lists.append([(int(t), ci, i, files[i]) for i, t in enumerate(stamps)])
        for t, ci, i, file in heapq.merge(*lists, key=lambda e: e[0]):
            yield ci, i, t, file

    def _decode(self, camera: str, payload: Any, where: str | _Where) -> Frame:
        return fmt_folder.read_png(Path(payload), str(where))

    def _read_poses(self, topic: str) -> PoseSeries:
        gt = fmt_folder.read_folder_poses(self.path)
        assert gt is not None  # poses() checked the stream exists
        return gt


def _count_rows(path: Path) -> int:
    """Data rows of a CSV file with a header, counted without decoding it (a damaged file is
    reported, with its line, where its rows are read)."""
    try:
        with open(path, "rb") as f:
            return max(sum(1 for line in f if line.strip()) - 1, 0)
    except OSError:
        return 0


# =========================================================================== opening


def detect_format(path: str | os.PathLike[str]) -> tuple[str, Path]:
    """``(format, path to open)`` of a recording path.

    ``.bag`` file: rosbag1. A folder with ``metadata.yaml``, or a ``.mcap``/``.db3`` file
    inside one: rosbag2 (storage from the metadata). A folder with ``recording.yaml``: the
    plain folder format.
    """
    p = Path(path)
    if not p.exists():
        raise DataError(f"{p}: recording not found")
    if p.is_dir():
        if (p / fmt_folder.RECORDING_FILE).exists():
            return "folder", p
        if (p / "metadata.yaml").exists():
            return _rosbag2_storage(p), p
        inner = sorted(p.glob("*.mcap")) + sorted(p.glob("*.db3"))
        if inner:
            raise DataError(
                f"{p}: a rosbag2 folder without metadata.yaml (holds {inner[0].name}); "
                "reindex it with `ros2 bag reindex`"
            )
        raise DataError(
            f"{p}: not a recording; expected a .bag file, a rosbag2 folder (metadata.yaml) "
            f"or a recording folder ({fmt_folder.RECORDING_FILE})"
        )
    if p.suffix == ".bag":
        return "rosbag1", p
    if p.suffix in (".mcap", ".db3"):
        if (p.parent / "metadata.yaml").exists():
            return _rosbag2_storage(p.parent), p.parent
        raise DataError(
            f"{p}: a {p.suffix} file without the rosbag2 metadata.yaml beside it; "
            "open its rosbag2 folder (or reindex it with `ros2 bag reindex`)"
        )
    raise DataError(
        f"{p}: unknown recording type; expected a .bag file, a rosbag2 folder, a .mcap/.db3 "
        f"file in one, or a recording folder ({fmt_folder.RECORDING_FILE})"
    )


def _rosbag2_storage(p: Path) -> str:
    return f"rosbag2-{read_rosbag2_metadata(p).storage}"


def open_recording(
    path: str | os.PathLike[str],
    *,
    camera_topics: Sequence[str] | Mapping[str, str] | None = None,
    wheel_topic: str | None = None,
    ground_truth_topic: str | None = None,
    wheel_joints: tuple[str, str] | None = None,
    sync_tolerance_ns: int | None = None,
    rig: Rig | None = None,
) -> Recording:
    """Open a recording; the format is detected from the path (:func:`detect_format`).

    Parameters
    ----------
    path
        A rosbag1 ``.bag`` file, a rosbag2 folder (or the ``.mcap``/``.db3`` file in it),
        or a folder in the plain format.
    camera_topics
        Image topics in camera order, or ``{camera name: topic}``. Default: detected. With
        a rig stored, one image topic per rig camera named like it
        (``/camera/<name>/...``); otherwise every image topic, by name.
    wheel_topic
        A ``sensor_msgs/JointState`` or ``visiodometry_msgs/WheelTicks`` topic. Default: the
        only such topic.
    ground_truth_topic
        An Odometry/PoseStamped topic. Default: the only pose topic whose name says it is
        ground truth (``ground_truth``, ``mocap``, ``vicon``, ...); wheel odometry topics
        are never taken for ground truth.
    wheel_joints
        Names of the left and right wheel joints in the JointState messages. Default: the
        only joints whose names contain ``left`` and ``right``.
    sync_tolerance_ns
        Largest stamp difference of frames of one set. Default: a quarter frame period.
    rig
        The rig to process with (e.g. from a calibration), in place of any stored one: its
        camera names and order choose the image topics.

    Notes
    -----
    When a role cannot be detected (ambiguous or missing), using it raises a one-line
    :class:`DataError` listing the topics there are, with types and counts.
    """
    fmt, p = detect_format(path)
    kw: dict[str, Any] = {
        "camera_topics": camera_topics,
        "wheel_topic": wheel_topic,
        "ground_truth_topic": ground_truth_topic,
        "wheel_joints": wheel_joints,
        "sync_tolerance_ns": sync_tolerance_ns,
        "rig": rig,
    }
    if fmt == "folder":
        return FolderRecording(p, **kw)
    return BagRecording(p, fmt, bag_paths=[p], **kw)
