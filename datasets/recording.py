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

Modules: this one holds the :class:`Recording` base, :func:`detect_format` and
:func:`open_recording`; topic roles are in :mod:`visiodometry.datasets.topics`, the summary
in :mod:`visiodometry.datasets.summary`, frame planning in :mod:`visiodometry.datasets.plan`,
the bag reader in :mod:`visiodometry.datasets.bag` (with :mod:`visiodometry.datasets.stored`
and :mod:`visiodometry.datasets.wheel_decoder`) and the folder reader in
:mod:`visiodometry.datasets.folder_recording`. The names imported from here before the split
are still importable from here. The module is over 500 lines because :class:`Recording` is
one class of about 720 lines (role resolution, the index pass, synchronisation, frame
iteration and the summary share its state); dividing the class is left to a later change.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.core.errors import option_name
from visiodometry.core.rig import Rig
from visiodometry.core.tape_marks import TapeMarks
from visiodometry.datasets import folder as fmt_folder
from visiodometry.datasets.errors import DataError
from visiodometry.datasets.metadata import RecordingMetadata
from visiodometry.datasets.model import (
    Frame,
    FrameSet,
    PoseSeries,
    SlipLabel,
    TapeNote,
    WarningCounter,
    WheelSamples,
    stamp_problems,
)
from visiodometry.datasets.plan import FrameLocations, _Index, _Plan
from visiodometry.datasets.plan import FramePlan as FramePlan
from visiodometry.datasets.storage import narrow, read_rosbag2_metadata
from visiodometry.datasets.stored import _At
from visiodometry.datasets.summary import RecordingSummary as RecordingSummary
from visiodometry.datasets.summary import Stream as Stream
from visiodometry.datasets.summary import StreamCoverage as StreamCoverage
from visiodometry.datasets.summary import TopicSummary, _listing
from visiodometry.datasets.survey import SurveyLengths
from visiodometry.datasets.topics import _IMAGE_TYPES, _POSE_TYPES, _WHEEL_TYPES, _secs, _Where
from visiodometry.datasets.topics import camera_name_of as camera_name_of
from visiodometry.datasets.topics import is_truth_topic as is_truth_topic
from visiodometry.datasets.writers import METADATA_TOPIC

# The "X as X" imports keep the names importers took from this module before it was split.
__all__ = ["Recording", "detect_format", "open_recording"]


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


#: Read uncompressed bag storage directly rather than through rosbags (tests compare the two
#: paths). :class:`visiodometry.datasets.bag.BagRecording` looks it up here at each use, so
#: that setting ``visiodometry.datasets.recording._DIRECT`` takes effect.
_DIRECT = True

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
    from visiodometry.datasets.bag import BagRecording
    from visiodometry.datasets.folder_recording import FolderRecording

    if fmt == "folder":
        return FolderRecording(p, **kw)
    return BagRecording(p, fmt, bag_paths=[p], **kw)
