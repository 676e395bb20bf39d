"""Tape-measure marks: the input of the tape camera calibration (paper §3.1), and their CSV file.

A mark is one graduation of a tape measure seen in one camera image: the pixel ``(u_px,
v_px)`` where the graduation's centre line meets the tape's straight edge (u right, v down,
pixel centres at integers, as in :class:`calibration.rig.Camera`), and the graduation's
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
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from calibration.atomic import write_text_atomic
from calibration.errors import InputError
from datasets.errors import DataError

Array = npt.NDArray[np.float64]

MARKS_HEADER = ("placement", "camera", "u_px", "v_px", "reading_m")


@dataclass(frozen=True, eq=False)
class TapeMarks:
    """Tape marks as parallel arrays, one entry per mark (see the module docstring)."""

    placement: npt.NDArray[np.int64]
    camera: tuple[str, ...]
    u_px: Array
    v_px: Array
    reading_m: Array

    def __post_init__(self) -> None:
        placement = np.asarray(self.placement, dtype=np.int64).reshape(-1)
        n = placement.size
        cols = {}
        for key in ("u_px", "v_px", "reading_m"):
            a = np.asarray(getattr(self, key), dtype=float).reshape(-1)
            if a.size != n:
                raise InputError(f"tape marks: {key} has {a.size} entries, placement has {n}")
            if not np.all(np.isfinite(a)):
                raise InputError(f"tape marks: {key} holds NaN or infinite values")
            a.setflags(write=False)
            cols[key] = a
        camera = tuple(str(c) for c in self.camera)
        if len(camera) != n:
            raise InputError(f"tape marks: camera has {len(camera)} entries, placement has {n}")
        if n and placement.min() < 0:
            raise InputError("tape marks: placement numbers must be >= 0")
        placement.setflags(write=False)
        object.__setattr__(self, "placement", placement)
        object.__setattr__(self, "camera", camera)
        for key, a in cols.items():
            object.__setattr__(self, key, a)

    def __len__(self) -> int:
        return int(self.placement.size)

    @property
    def uv_px(self) -> Array:
        """``(n, 2)`` pixel positions."""
        return np.stack([self.u_px, self.v_px], axis=-1)

    @classmethod
    def empty(cls) -> TapeMarks:
        """No marks."""
        z = np.zeros(0)
        return cls(np.zeros(0, dtype=np.int64), (), z, z, z)

    @classmethod
    def concatenate(cls, parts: Sequence[TapeMarks]) -> TapeMarks:
        """All marks of ``parts`` in order."""
        if not parts:
            return cls.empty()
        return cls(
            np.concatenate([p.placement for p in parts]),
            tuple(c for p in parts for c in p.camera),
            np.concatenate([p.u_px for p in parts]),
            np.concatenate([p.v_px for p in parts]),
            np.concatenate([p.reading_m for p in parts]),
        )

    def select(self, *, placement: int | None = None, camera: str | None = None) -> TapeMarks:
        """The marks of one placement and/or one camera."""
        keep = np.ones(len(self), dtype=bool)
        if placement is not None:
            keep &= self.placement == placement
        if camera is not None:
            keep &= np.array([c == camera for c in self.camera], dtype=bool)
        idx = np.flatnonzero(keep)
        return TapeMarks(
            self.placement[idx],
            tuple(self.camera[i] for i in idx),
            self.u_px[idx],
            self.v_px[idx],
            self.reading_m[idx],
        )

    def to_rows(self) -> list[dict[str, str]]:
        """Rows of the CSV file, numbers printed with enough digits to round-trip."""
        return [
            {
                "placement": str(int(p)),
                "camera": c,
                "u_px": f"{u:.6f}",
                "v_px": f"{v:.6f}",
                "reading_m": f"{r:.6f}",
            }
            for p, c, u, v, r in zip(
                self.placement, self.camera, self.u_px, self.v_px, self.reading_m
            )
        ]


def marks_to_csv(marks: TapeMarks) -> str:
    """The marks as CSV text (header ``placement,camera,u_px,v_px,reading_m``)."""
    lines = [",".join(MARKS_HEADER)]
    for row in marks.to_rows():
        lines.append(",".join(row[k] for k in MARKS_HEADER))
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
        values = []
        for name, t in (("u_px", u_text), ("v_px", v_text), ("reading_m", r_text)):
            try:
                x = float(t)
            except ValueError:
                raise DataError(
                    f"{source}: line {lineno}: {name} must be a number, got {t!r}"
                ) from None
            if not math.isfinite(x):
                raise DataError(f"{source}: line {lineno}: {name} must be finite, got {t!r}")
            values.append(x)
        placement.append(p)
        camera.append(cam)
        u.append(values[0])
        v.append(values[1])
        r.append(values[2])
    return TapeMarks(
        np.array(placement, dtype=np.int64), tuple(camera), np.array(u), np.array(v), np.array(r)
    )


def read_marks(path: str | os.PathLike[str]) -> TapeMarks:
    """Read a marks CSV file (see the module docstring for the format)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DataError(f"{p}: marks file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise DataError(f"{p}: cannot read marks file ({err})") from err
    return parse_marks(text, source=str(p))
