"""Frame planning: the index pass's stamps and the synchronised frame sets planned
from them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.datasets.errors import DataError
from visiodometry.datasets.model import Frame, PoseSeries, WarningCounter, WheelSamples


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
