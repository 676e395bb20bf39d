"""Tape-measure marks: the input of the tape camera calibration (paper §3.1), and their CSV file.

A mark is one graduation of a tape measure seen in one camera image: the pixel ``(u_px,
v_px)`` where the graduation's centre line meets the tape's straight edge (u right, v down,
pixel centres at integers, as in :class:`visiodometry.core.rig.Camera`), and the graduation's
reading in metres. Marks are grouped by *placement*: one laying of the tape on the ground,
seen by one or more cameras at once.

The CSV file has exactly this header and one row per mark::

    placement,camera,u_px,v_px,reading_m
    0,left,131.52,12.07,0.412
    0,left,131.49,22.95,0.413
    0,right,119.80,240.31,0.891

``placement`` is a non-negative integer, ``camera`` a camera name of the rig, ``reading_m``
the tape reading in metres (a 1 mm graduation reading 41.2 cm is ``0.412``). Readings
increase along the tape; seen from above, the tape body lies to the right when facing the
direction of increasing readings (the graduations run from the straight edge into the body).

In memory the marks are a :class:`visiodometry.core.tape_marks.TapeMarks` (what the tape
calibration
takes), whose placement labels are text: the file's numbers read as ``"0"``, ``"1"``, ...;
writing needs labels that are such numbers.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np
import numpy.typing as npt

from visiodometry.core.atomic import write_text_atomic
from visiodometry.core.errors import InputError
from visiodometry.core.tape_marks import TapeMarks
from visiodometry.datasets.errors import DataError
from visiodometry.datasets.textio import csv_float, read_text

Array = npt.NDArray[np.float64]

MARKS_HEADER = ("placement", "camera", "u_px", "v_px", "reading_m")


def _label_number(label: str) -> int:
    """A placement label as the non-negative integer the marks file holds."""
    try:
        p = int(label)
    except ValueError:
        p = -1
    if p < 0 or str(p) != label:
        raise InputError(
            f"tape marks: placement {label!r} is not a non-negative integer, which the marks "
            "file needs; number the placements 0, 1, ..."
        )
    return p


def marks_to_csv(marks: TapeMarks) -> str:
    """The marks as CSV text (header ``placement,camera,u_px,v_px,reading_m``), numbers
    printed with enough digits to round-trip."""
    lines = [",".join(MARKS_HEADER)]
    for p, c, u, v, r in zip(
        marks.placement, marks.camera, marks.u_px, marks.v_px, marks.reading_m
    ):
        lines.append(f"{_label_number(str(p))},{c},{u:.6f},{v:.6f},{r:.6f}")
    return "\n".join(lines) + "\n"


def write_marks(path: str | os.PathLike[str], marks: TapeMarks) -> None:
    """Write a marks CSV file atomically."""
    write_text_atomic(Path(path), marks_to_csv(marks))


def parse_marks(text: str, *, source: str = "marks") -> TapeMarks:
    """Parse marks CSV text; errors name ``source``, the line and the column."""
    reader = csv.reader(text.splitlines())
    try:
        header = next(reader)
    except StopIteration:
        raise DataError(
            f"{source}: empty file; expected the header {','.join(MARKS_HEADER)}"
        ) from None
    header = [h.strip() for h in header]
    if tuple(header) != MARKS_HEADER:
        raise DataError(
            f"{source}: line 1: expected the header {','.join(MARKS_HEADER)}, "
            f"got {','.join(header)}"
        )
    placement: list[int] = []
    camera: list[str] = []
    u: list[float] = []
    v: list[float] = []
    r: list[float] = []
    for lineno, row in enumerate(reader, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(MARKS_HEADER):
            raise DataError(
                f"{source}: line {lineno}: marks files must have {len(MARKS_HEADER)} entries "
                f"per row ({','.join(MARKS_HEADER)}), got {len(row)}"
            )
        p_text, cam, u_text, v_text, r_text = (c.strip() for c in row)
        try:
            p = int(p_text)
        except ValueError:
            raise DataError(
                f"{source}: line {lineno}: placement must be a non-negative integer, got {p_text!r}"
            ) from None
        if p < 0:
            raise DataError(
                f"{source}: line {lineno}: placement must be a non-negative integer, got {p}"
            )
        if not cam:
            raise DataError(f"{source}: line {lineno}: camera name is empty")
        placement.append(p)
        camera.append(cam)
        u.append(csv_float(source, lineno, "u_px", u_text))
        v.append(csv_float(source, lineno, "v_px", v_text))
        r.append(csv_float(source, lineno, "reading_m", r_text))
    return TapeMarks(
        placement=np.array([str(p) for p in placement], dtype=str),
        camera=np.array(camera, dtype=str),
        u_px=np.array(u),
        v_px=np.array(v),
        reading_m=np.array(r),
    )


def read_marks(path: str | os.PathLike[str]) -> TapeMarks:
    """Read a marks CSV file (see the module docstring for the format)."""
    return parse_marks(read_text(path, "marks"), source=str(Path(path)))
