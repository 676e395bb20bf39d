"""Tape calibration from a recording of tape-measure images or a marks CSV (paper §3.1):
the graduation marks found by :func:`visiodometry.calibration.tape_detect.detect_marks`
from the one reading noted per image, or read from the CSV, then
:func:`visiodometry.calibration.tape.calibrate_tape`."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.calibration.export import calibrated_rig
from visiodometry.calibration.tape import TapeCalibration, calibrate_tape
from visiodometry.calibration.tape_detect import detect_marks
from visiodometry.core.errors import CalibrationError, CalibrationWarning
from visiodometry.core.rig import Rig
from visiodometry.datasets.recording import Recording

Array = npt.NDArray[np.float64]


@dataclass
class TapeResult:
    """The tape calibration and where its marks came from."""

    calibration: TapeCalibration
    rig: Rig
    marks_source: str  # "detected" or the marks file
    notes: tuple[str, ...]  # images without a tape, and other remarks
    warnings: tuple[str, ...]


def tape_marks_from_recording(rec: Recording, rig: Rig) -> tuple[Any, tuple[str, ...]]:
    """Detect the graduation marks in a recording of tape images.

    Each image must have a tape note (the reading of the graduation nearest the image
    centre, as a person notes it when taking the photographs); images without a note are
    skipped.
    """
    notes = {(n.camera, n.stamp_ns): n for n in rec.tape_notes}
    if not notes:
        raise CalibrationError(
            f"{rec.path}: no tape notes; each tape image needs the reading of the graduation "
            "nearest its centre (tape_notes.csv: placement,camera,stamp_ns,reading_m)"
        )
    images, cameras, readings, placements = [], [], [], []
    for cam in rig.cameras:
        if cam.name not in rec.camera_names:
            continue
        for stamp, frame in rec.frames(cam.name):
            note = notes.get((cam.name, stamp))
            if note is None:
                continue
            images.append(frame)
            cameras.append(cam)
            readings.append(note.reading_m)
            placements.append(note.placement)
    if not images:
        raise CalibrationError(
            f"{rec.path}: none of the tape notes matches an image of cameras "
            f"{[c.name for c in rig.cameras]} (check the stamps and camera names)"
        )
    return detect_marks(images, cameras, readings, placements)


def calibrate_tape_source(
    source: str | Path, nominal: Rig, *, estimate_aspect: bool = True
) -> TapeResult:
    """Tape calibration from a marks CSV or a recording of tape images."""
    from visiodometry.datasets import open_recording, read_marks

    path = Path(source)
    notes: tuple[str, ...] = ()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", CalibrationWarning)
        if path.suffix.lower() == ".csv":
            marks = read_marks(path)
            origin = str(path)
        else:
            with open_recording(path, rig=nominal) as rec:
                marks, notes = tape_marks_from_recording(rec, nominal)
            origin = "detected"
        cal = calibrate_tape(marks, nominal.cameras, estimate_aspect=estimate_aspect)
    said = tuple(str(w.message) for w in caught) + tuple(cal.warnings)
    rig = calibrated_rig(nominal, tape=cal)
    return TapeResult(cal, rig, origin, tuple(notes), tuple(dict.fromkeys(said)))
