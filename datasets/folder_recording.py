"""Reading recordings in the plain folder format."""

from __future__ import annotations

import heapq
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.datasets import folder as fmt_folder
from visiodometry.datasets.model import Frame, PoseSeries
from visiodometry.datasets.plan import _Index
from visiodometry.datasets.recording import Recording
from visiodometry.datasets.summary import Stream
from visiodometry.datasets.topics import FOLDER_IMAGES, FOLDER_POSES, FOLDER_WHEELS, _Where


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
