"""The plain folder format: PNG frames per camera plus CSV files, readable without ROS.

Layout::

    run/
      recording.yaml            format: visiodometry-folder/1, cameras, wheel units, extra
      rig.yaml                  the rig to process with (optional; visiodometry.core.rig YAML)
      truth_rig.yaml            the simulator's true rig (optional)
      cameras/<name>/frames.csv stamp_ns,file          one row per frame, in time order
      cameras/<name>/000000.png ...                    8- or 16-bit grey (colour allowed)
      wheels.csv                stamp_ns,left,right    ticks (integers) or rad
      ground_truth.csv          stamp_ns,x_m,y_m,theta_rad          (optional)
      labels.csv                start_ns,end_ns,wheel,kind,slip_ratio (optional)
      tape_marks.csv            placement,camera,u_px,v_px,reading_m  (optional)
      tape_notes.csv            placement,camera,stamp_ns,reading_m   (optional)
      survey.csv                from,to,length_m                      (optional)

Stamps are int64 nanoseconds. ``recording.yaml`` example::

    format: visiodometry-folder/1
    cameras: [left, right]
    wheels: {units: ticks, names: [left_wheel_joint, right_wheel_joint]}
"""

from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path
from typing import IO, Any

import cv2
import numpy as np
import numpy.typing as npt

from visiodometry.core.errors import VisiodometryError
from visiodometry.core.fileio import load_yaml
from visiodometry.core.rig import dump_rig, load_rig
from visiodometry.datasets.errors import DataError
from visiodometry.datasets.imagefile import decode_image_file
from visiodometry.datasets.marks import marks_to_csv, read_marks
from visiodometry.datasets.metadata import METADATA_FORMAT, RecordingMetadata
from visiodometry.datasets.model import PoseSeries, SlipLabel, TapeNote, WheelSamples
from visiodometry.datasets.survey import read_survey, survey_to_csv
from visiodometry.datasets.textio import csv_float, csv_int, read_text

FOLDER_FORMAT = "visiodometry-folder/1"
RECORDING_FILE = "recording.yaml"


class FolderWriter:
    """Writes the folder format (used through
    :class:`visiodometry.datasets.writers.RecordingWriter`)."""

    def __init__(self, path: Path, metadata: RecordingMetadata) -> None:
        self.path = path
        path.mkdir(parents=True)
        self.frames: dict[str, IO[str]] = {}
        self.index: dict[str, int] = {}
        for cam in metadata.cameras:
            d = path / "cameras" / cam
            d.mkdir(parents=True)
            f = open(d / "frames.csv", "w", encoding="utf-8", newline="")  # noqa: SIM115
            f.write("stamp_ns,file\n")
            self.frames[cam] = f
            self.index[cam] = 0
        self.wheels: IO[str] | None = None
        if metadata.wheel_units is not None:
            self.wheels = open(path / "wheels.csv", "w", encoding="utf-8", newline="")  # noqa: SIM115
            self.wheels.write("stamp_ns,left,right\n")
        self.ticks = metadata.wheel_units == "ticks"
        self.poses: IO[str] | None = None

    def write_frame(
        self, camera: str, stamp_ns: int, image: npt.NDArray[np.generic], log_ns: int
    ) -> None:
        name = f"{self.index[camera]:06d}.png"
        img = np.ascontiguousarray(image)
        if img.ndim == 3:  # RGB(A) in, OpenCV writes BGR(A)
            img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR if img.shape[2] == 3 else cv2.COLOR_RGBA2BGRA)
        ok, png = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            raise DataError(f"{self.path}: cannot encode frame {name} of camera {camera!r}")
        # written here, not by cv2.imwrite: a full disk is then an OSError with its errno
        (self.path / "cameras" / camera / name).write_bytes(png.data)
        self.frames[camera].write(f"{stamp_ns},{name}\n")
        self.index[camera] += 1

    def write_wheels(self, stamp_ns: int, left: float, right: float, log_ns: int) -> None:
        assert self.wheels is not None  # RecordingWriter checks wheel_units first
        if self.ticks:
            self.wheels.write(f"{stamp_ns},{int(left)},{int(right)}\n")
        else:
            self.wheels.write(f"{stamp_ns},{float(left)!r},{float(right)!r}\n")

    def write_pose(self, stamp_ns: int, pose: npt.NDArray[np.float64], log_ns: int) -> None:
        if self.poses is None:
            self.poses = open(self.path / "ground_truth.csv", "w", encoding="utf-8", newline="")  # noqa: SIM115
            self.poses.write("stamp_ns,x_m,y_m,theta_rad\n")
        x, y, th = (float(v) for v in pose)
        self.poses.write(f"{stamp_ns},{x!r},{y!r},{th!r}\n")

    def _close_files(self) -> None:
        for f in [*self.frames.values(), self.wheels, self.poses]:
            if f is not None and not f.closed:
                f.close()

    def close(self, metadata: RecordingMetadata, last_log_ns: int) -> None:
        import yaml

        self._close_files()
        doc: dict[str, Any] = {"format": FOLDER_FORMAT}
        doc.update({k: v for k, v in metadata.to_dict(tables=False).items() if k != "format"})
        (self.path / RECORDING_FILE).write_text(
            yaml.safe_dump(doc, sort_keys=False), encoding="utf-8"
        )
        if metadata.rig is not None:
            (self.path / "rig.yaml").write_text(dump_rig(metadata.rig), encoding="utf-8")
        if metadata.truth_rig is not None:
            (self.path / "truth_rig.yaml").write_text(
                dump_rig(metadata.truth_rig), encoding="utf-8"
            )
        if metadata.labels:
            lines = ["start_ns,end_ns,wheel,kind,slip_ratio"]
            lines += [
                f"{lb.start_ns},{lb.end_ns},{lb.wheel},{lb.kind},{lb.slip_ratio!r}"
                for lb in metadata.labels
            ]
            (self.path / "labels.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")
        if metadata.tape_marks is not None:
            (self.path / "tape_marks.csv").write_text(
                marks_to_csv(metadata.tape_marks), encoding="utf-8"
            )
        if metadata.tape_notes:
            lines = ["placement,camera,stamp_ns,reading_m"]
            lines += [
                f"{n.placement},{n.camera},{n.stamp_ns},{n.reading_m!r}"
                for n in metadata.tape_notes
            ]
            (self.path / "tape_notes.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")
        if metadata.survey is not None:
            (self.path / "survey.csv").write_text(survey_to_csv(metadata.survey), encoding="utf-8")

    def abort(self) -> None:
        self._close_files()


# --------------------------------------------------------------------------- reading


def _csv_rows(
    path: Path, header: tuple[str, ...], *, required: bool = True
) -> list[tuple[int, list[str]]]:
    """``(line number, cells)`` of a CSV file with exactly ``header``."""
    if not path.exists():
        if required:
            raise DataError(f"{path}: missing; expected a CSV file with header {','.join(header)}")
        return []
    text = read_text(path, "CSV")
    reader = csv.reader(io.StringIO(text))
    first = next(reader, None)
    if first is None or tuple(c.strip() for c in first) != header:
        raise DataError(f"{path}: line 1: expected the header {','.join(header)}")
    # a last line without its newline may be one cut short (a copy or disk gone wrong)
    unterminated = None if text.endswith(("\n", "\r")) else text.count("\n") + 1
    rows = []
    for lineno, row in enumerate(reader, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header):
            cut = "; the file ends in this line: cut short?" if lineno == unterminated else ""
            raise DataError(
                f"{path}: line {lineno}: expected {len(header)} entries "
                f"({','.join(header)}), got {len(row)}{cut}"
            )
        rows.append((lineno, [c.strip() for c in row]))
    return rows


def read_folder_metadata(path: Path) -> RecordingMetadata:
    """The metadata of a folder recording (``recording.yaml`` plus the table files)."""
    doc_path = path / RECORDING_FILE
    if not doc_path.exists():
        raise DataError(f"{path}: not a recording folder (no {RECORDING_FILE})")
    doc = load_yaml(doc_path, "recording", error=DataError)
    if not isinstance(doc, dict) or doc.get("format") != FOLDER_FORMAT:
        raise DataError(f"{doc_path}: format: expected {FOLDER_FORMAT!r}")
    doc = dict(doc)
    doc["format"] = METADATA_FORMAT
    meta = RecordingMetadata.from_dict(doc, source=str(doc_path))
    if not meta.cameras:
        raise DataError(f"{doc_path}: cameras: expected a list of camera names")
    for i, name in enumerate(meta.cameras):
        # each names a folder in cameras/: never a path out of the recording
        if name in ("", ".", "..") or any(c in name for c in "/\\\0"):
            raise DataError(
                f"{doc_path}: cameras[{i}]: expected a camera name (a folder in "
                f"{path / 'cameras'}), got {name!r}"
            )
    try:
        if (path / "rig.yaml").exists():
            meta.rig = load_rig(path / "rig.yaml")
        if (path / "truth_rig.yaml").exists():
            meta.truth_rig = load_rig(path / "truth_rig.yaml")
    except VisiodometryError as err:
        raise DataError(str(err)) from err
    labels_path = path / "labels.csv"
    labels = []
    for lineno, (a, b, wheel, kind, ratio) in _csv_rows(
        labels_path, ("start_ns", "end_ns", "wheel", "kind", "slip_ratio"), required=False
    ):
        try:
            labels.append(
                SlipLabel(
                    csv_int(labels_path, lineno, "start_ns", a),
                    csv_int(labels_path, lineno, "end_ns", b),
                    wheel,
                    kind,
                    csv_float(labels_path, lineno, "slip_ratio", ratio),
                )
            )
        except VisiodometryError as err:
            if isinstance(err, DataError):
                raise
            raise DataError(f"{labels_path}: line {lineno}: {err}") from err
    meta.labels = tuple(labels)
    if (path / "tape_marks.csv").exists():
        meta.tape_marks = read_marks(path / "tape_marks.csv")
    notes_path = path / "tape_notes.csv"
    meta.tape_notes = tuple(
        TapeNote(
            csv_int(notes_path, n, "placement", p),
            cam,
            csv_int(notes_path, n, "stamp_ns", t),
            csv_float(notes_path, n, "reading_m", r),
        )
        for n, (p, cam, t, r) in _csv_rows(
            notes_path, ("placement", "camera", "stamp_ns", "reading_m"), required=False
        )
    )
    if (path / "survey.csv").exists():
        meta.survey = read_survey(path / "survey.csv")
    return meta


def read_frame_index(path: Path, camera: str) -> tuple[npt.NDArray[np.int64], list[Path]]:
    """Stamps and files of one camera of a folder recording."""
    csv_path = path / "cameras" / camera / "frames.csv"
    stamps, files = [], []
    rows = _csv_rows(csv_path, ("stamp_ns", "file"))
    for lineno, (t, name) in rows:
        stamps.append(csv_int(csv_path, lineno, "stamp_ns", t))
        if not name or "/" in name or "\\" in name or "\0" in name:
            raise DataError(
                f"{csv_path}: line {lineno}: file must be a file name in the same folder, "
                f"got {name!r}"
            )
        files.append(csv_path.parent / name)
    if rows and not files[-1].exists() and not _ends_with_newline(csv_path):
        raise DataError(
            f"{csv_path}: line {rows[-1][0]}: the file is cut short in its last line "
            f"(file {rows[-1][1][1]!r} does not exist); expected complete stamp_ns,file rows"
        )
    return np.array(stamps, dtype=np.int64), files


def _ends_with_newline(path: Path) -> bool:
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        if f.tell() == 0:
            return True
        f.seek(-1, os.SEEK_END)
        return f.read(1) in (b"\n", b"\r")


def read_folder_wheels(
    path: Path, units: str, names: tuple[str, str]
) -> tuple[WheelSamples, list[str]]:
    """All wheel samples of a folder recording, and warnings for rows dropped (NaN)."""
    csv_path = path / "wheels.csv"
    stamps, left, right, warnings = [], [], [], []
    ticks = units == "ticks"
    for lineno, (t, lv, rv) in _csv_rows(csv_path, ("stamp_ns", "left", "right")):
        stamp = csv_int(csv_path, lineno, "stamp_ns", t)
        if ticks:
            lval: float = csv_int(csv_path, lineno, "left", lv)
            rval: float = csv_int(csv_path, lineno, "right", rv)
        else:
            lval = csv_float(csv_path, lineno, "left", lv, allow_nan=True)
            rval = csv_float(csv_path, lineno, "right", rv, allow_nan=True)
            if not (math.isfinite(lval) and math.isfinite(rval)):
                warnings.append(f"{csv_path}: line {lineno}: NaN wheel angle; sample dropped")
                continue
        stamps.append(stamp)
        left.append(lval)
        right.append(rval)
    samples = WheelSamples(
        np.array(stamps, dtype=np.int64),
        np.array(left),
        np.array(right),
        "ticks" if ticks else "rad",
        str(csv_path.name),
        names,
    )
    return samples, warnings


def read_folder_poses(path: Path) -> PoseSeries | None:
    """Ground truth of a folder recording, or ``None``."""
    csv_path = path / "ground_truth.csv"
    rows = _csv_rows(csv_path, ("stamp_ns", "x_m", "y_m", "theta_rad"), required=False)
    if not rows and not csv_path.exists():
        return None
    stamps = [csv_int(csv_path, n, "stamp_ns", r[0]) for n, r in rows]
    poses = [
        [csv_float(csv_path, n, k, v) for k, v in zip(("x_m", "y_m", "theta_rad"), r[1:])]
        for n, r in rows
    ]
    return PoseSeries(
        np.array(stamps, dtype=np.int64), np.array(poses).reshape(-1, 3), csv_path.name
    )


def read_png(path: Path, where: str) -> npt.NDArray[np.generic]:
    """A PNG frame as a 2-D grey array (colour converted).

    The file is read here and checked before it is decoded
    (:func:`visiodometry.datasets.imagefile.decode_image_file`), so that a missing or damaged frame
    is
    one line naming it, with no decoder's own message before it.
    """
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DataError(
            f"{where}: {path.name} is missing (frames.csv lists it, {path.parent} has no such file)"
        ) from None
    except OSError as err:
        raise DataError(f"{where}: cannot read {path.name} ({err.strerror or err})") from err
    img, problem = decode_image_file(data)
    if img is None:
        raise DataError(f"{where}: {path.name} is not a readable image: {problem}")
    return img
