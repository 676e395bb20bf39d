"""Tape marks: the graduations seen on a measuring tape, one row per mark.

The plain data of the tape calibration (paper §3.1), shared by the layers that read, write and
simulate marks (``visiodometry.datasets``) and the one that solves for the cameras
(:mod:`visiodometry.calibration.tape`, which re-exports these names).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from visiodometry.core.checks import finite_array
from visiodometry.core.errors import InputError

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True, eq=False)
class TapeMarks:
    """Graduation marks seen on the tape: one row per mark.

    The arrays are the columns of the marks CSV (``placement,camera,u_px,v_px,reading_m``):
    ``placement`` labels the tape placement, ``camera`` is the camera's name in the rig,
    ``(u_px, v_px)`` the pixel where the graduation's centre line meets the tape's straight
    edge (u right, v down, pixel centres at integers), ``reading_m`` its tape reading.
    """

    placement: npt.NDArray[np.str_]
    camera: npt.NDArray[np.str_]
    u_px: Array
    v_px: Array
    reading_m: Array

    def __post_init__(self) -> None:
        n = len(np.atleast_1d(np.asarray(self.u_px)))
        u = finite_array("marks u_px", np.atleast_1d(np.asarray(self.u_px)), (None,))
        v = finite_array("marks v_px", np.atleast_1d(np.asarray(self.v_px)), (n,))
        r = finite_array("marks reading_m", np.atleast_1d(np.asarray(self.reading_m)), (n,))
        labels = {}
        for name in ("placement", "camera"):
            raw = np.atleast_1d(np.asarray(getattr(self, name)))
            if raw.ndim != 1 or len(raw) != n:
                raise InputError(f"marks {name}: expected {n} labels, got shape {raw.shape}")
            labels[name] = np.array([str(x).strip() for x in raw], dtype=str)
            if np.any(labels[name] == ""):
                first = int(np.flatnonzero(labels[name] == "")[0])
                raise InputError(f"marks {name}: empty label in row {first}")
        for arr in (u, v, r, labels["placement"], labels["camera"]):
            arr.setflags(write=False)
        object.__setattr__(self, "u_px", u)
        object.__setattr__(self, "v_px", v)
        object.__setattr__(self, "reading_m", r)
        object.__setattr__(self, "placement", labels["placement"])
        object.__setattr__(self, "camera", labels["camera"])

    def __len__(self) -> int:
        return len(self.u_px)

    @property
    def uv_px(self) -> Array:
        """``(n, 2)`` pixel positions."""
        return np.stack([self.u_px, self.v_px], axis=-1)

    @classmethod
    def empty(cls) -> TapeMarks:
        """No marks."""
        z = np.zeros(0)
        return cls(
            placement=np.zeros(0, dtype=str),
            camera=np.zeros(0, dtype=str),
            u_px=z,
            v_px=z,
            reading_m=z,
        )

    def select(
        self,
        rows: npt.NDArray[np.bool_] | IntArray | None = None,
        *,
        placement: str | int | None = None,
        camera: str | None = None,
    ) -> TapeMarks:
        """The marks of ``rows`` (boolean mask or indices; default all), of one
        ``placement`` (label, or the number of a marks file) and/or one ``camera``."""
        if rows is None:
            rows = np.ones(len(self), dtype=bool)
        if placement is not None or camera is not None:
            keep = np.zeros(len(self), dtype=bool)
            keep[rows] = True
            if placement is not None:
                keep &= self.placement == str(placement)
            if camera is not None:
                keep &= self.camera == str(camera)
            rows = keep
        return TapeMarks(
            placement=self.placement[rows],
            camera=self.camera[rows],
            u_px=self.u_px[rows],
            v_px=self.v_px[rows],
            reading_m=self.reading_m[rows],
        )

    @staticmethod
    def concatenate(parts: Sequence[TapeMarks]) -> TapeMarks:
        """All marks of ``parts`` in order (none: :meth:`empty`)."""
        if not parts:
            return TapeMarks.empty()
        return TapeMarks(
            placement=np.concatenate([p.placement for p in parts]),
            camera=np.concatenate([p.camera for p in parts]),
            u_px=np.concatenate([p.u_px for p in parts]),
            v_px=np.concatenate([p.v_px for p in parts]),
            reading_m=np.concatenate([p.reading_m for p in parts]),
        )


class MarksLike(Protocol):
    """Anything with the five columns of a marks CSV (placement, camera, u_px, v_px,
    reading_m)."""

    @property
    def placement(self) -> Any: ...

    @property
    def camera(self) -> Any: ...

    @property
    def u_px(self) -> Any: ...

    @property
    def v_px(self) -> Any: ...

    @property
    def reading_m(self) -> Any: ...


def as_tape_marks(marks: TapeMarks | MarksLike) -> TapeMarks:
    """``marks`` as :class:`TapeMarks` (validated), from any object with the five columns."""
    if isinstance(marks, TapeMarks):
        return marks
    try:
        columns = {
            k: getattr(marks, k) for k in ("placement", "camera", "u_px", "v_px", "reading_m")
        }
    except AttributeError as err:
        raise InputError(
            f"tape marks: expected the columns placement, camera, u_px, v_px, reading_m; "
            f"{type(marks).__name__} has no {err.name!r}"
        ) from err
    return TapeMarks(**columns)
