"""What a recording stores beside its streams: rigs, labels, calibration inputs, notes.

In a bag it is one JSON document in a ``std_msgs/String`` message on
``/visiodometry/metadata``; in the folder format it is ``recording.yaml`` plus CSV and rig
files (see :mod:`visiodometry.datasets.folder`). Both hold the same :class:`RecordingMetadata`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from visiodometry.core.errors import VisiodometryError
from visiodometry.core.plain import plain
from visiodometry.core.rig import Rig, rig_from_dict, rig_to_dict
from visiodometry.core.tape_marks import TapeMarks
from visiodometry.datasets.errors import DataError
from visiodometry.datasets.model import SlipLabel, TapeNote
from visiodometry.datasets.survey import PAIRS, SurveyLengths

METADATA_FORMAT = "visiodometry-metadata/1"


@dataclass
class RecordingMetadata:
    """Everything a recording stores besides its message streams.

    ``rig`` is the rig to process the recording with (for the simulator: the *nominal*
    rig, what a user would have before calibrating); ``truth_rig`` is the simulator's true
    rig, for evaluation only. ``labels`` are the injected slip intervals; ``tape_marks``
    and ``tape_notes`` the tape calibration inputs (true marks and the per-image noted
    readings) of a tape recording; ``survey`` the six end-pose survey lengths (paper §4.1);
    ``extra`` free-form information (the simulator's configuration, for one).
    """

    cameras: tuple[str, ...] = ()
    wheel_units: str | None = None
    wheel_names: tuple[str, str] | None = None
    rig: Rig | None = None
    truth_rig: Rig | None = None
    labels: tuple[SlipLabel, ...] = ()
    tape_marks: TapeMarks | None = None
    tape_notes: tuple[TapeNote, ...] = ()
    survey: SurveyLengths | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self, *, tables: bool = True) -> dict[str, Any]:
        """Plain data (JSON/YAML); ``tables=False`` leaves out rigs, labels, marks, notes
        and the survey, which the folder format keeps in their own files."""
        out: dict[str, Any] = {"format": METADATA_FORMAT, "cameras": list(self.cameras)}
        if self.wheel_units is not None:
            out["wheels"] = {"units": self.wheel_units, "names": list(self.wheel_names or ())}
        if tables:
            if self.rig is not None:
                out["rig"] = rig_to_dict(self.rig)
            if self.truth_rig is not None:
                out["truth_rig"] = rig_to_dict(self.truth_rig)
            if self.labels:
                out["labels"] = [
                    {
                        "start_ns": lb.start_ns,
                        "end_ns": lb.end_ns,
                        "wheel": lb.wheel,
                        "kind": lb.kind,
                        "slip_ratio": lb.slip_ratio,
                    }
                    for lb in self.labels
                ]
            if self.tape_marks is not None:
                m = self.tape_marks
                out["tape_marks"] = {
                    "placement": [str(v) for v in m.placement],
                    "camera": list(m.camera),
                    "u_px": [float(v) for v in m.u_px],
                    "v_px": [float(v) for v in m.v_px],
                    "reading_m": [float(v) for v in m.reading_m],
                }
            if self.tape_notes:
                out["tape_notes"] = [
                    {
                        "placement": n.placement,
                        "camera": n.camera,
                        "stamp_ns": n.stamp_ns,
                        "reading_m": n.reading_m,
                    }
                    for n in self.tape_notes
                ]
            if self.survey is not None:
                out["survey"] = {
                    "sigma_m": self.survey.sigma_m,
                    "lengths_m": {f"{a}-{b}": self.survey.lengths_m[(a, b)] for a, b in PAIRS},
                }
        if self.extra:
            out["extra"] = plain(self.extra)
        return out

    def to_json(self) -> str:
        """The JSON document stored in bags."""
        return json.dumps(self.to_dict(), separators=(",", ":"))

    @classmethod
    def from_dict(cls, data: Any, *, source: str) -> RecordingMetadata:
        """Validate and build from plain data; errors name ``source`` and the key."""
        if not isinstance(data, Mapping):
            raise DataError(f"{source}: metadata must be a mapping")
        fmt = data.get("format")
        if fmt != METADATA_FORMAT:
            raise DataError(f"{source}: format: expected {METADATA_FORMAT!r}, got {fmt!r}")
        try:
            meta = cls(cameras=tuple(str(c) for c in data.get("cameras", ())))
            wheels = data.get("wheels")
            if wheels is not None:
                meta.wheel_units = str(wheels["units"])
                names = tuple(str(n) for n in wheels.get("names", ()))
                meta.wheel_names = (names[0], names[1]) if len(names) == 2 else None
            if "rig" in data:
                meta.rig = rig_from_dict(data["rig"], source=f"{source}: rig")
            if "truth_rig" in data:
                meta.truth_rig = rig_from_dict(data["truth_rig"], source=f"{source}: truth_rig")
            meta.labels = tuple(
                SlipLabel(
                    int(d["start_ns"]),
                    int(d["end_ns"]),
                    str(d["wheel"]),
                    str(d["kind"]),
                    float(d["slip_ratio"]),
                )
                for d in data.get("labels", ())
            )
            if "tape_marks" in data:
                m = data["tape_marks"]
                meta.tape_marks = TapeMarks(
                    np.array([str(v) for v in m["placement"]], dtype=str),
                    np.array([str(c) for c in m["camera"]], dtype=str),
                    np.array(m["u_px"], dtype=float),
                    np.array(m["v_px"], dtype=float),
                    np.array(m["reading_m"], dtype=float),
                )
            meta.tape_notes = tuple(
                TapeNote(
                    int(d["placement"]), str(d["camera"]), int(d["stamp_ns"]), float(d["reading_m"])
                )
                for d in data.get("tape_notes", ())
            )
            if "survey" in data:
                s = data["survey"]
                lengths = {}
                for key, value in s["lengths_m"].items():
                    a, b = str(key).split("-")
                    lengths[(a, b)] = float(value)
                meta.survey = SurveyLengths(lengths, float(s.get("sigma_m", 1e-3)))
            extra = data.get("extra", {})
            meta.extra = dict(extra) if isinstance(extra, Mapping) else {}
        except DataError:
            raise
        except VisiodometryError as err:
            raise DataError(f"{source}: {err}") from err
        except (KeyError, TypeError, ValueError, IndexError) as err:
            raise DataError(f"{source}: malformed metadata ({type(err).__name__}: {err})") from err
        return meta

    @classmethod
    def from_json(cls, text: str, *, source: str) -> RecordingMetadata:
        """Parse the JSON document stored in bags."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise DataError(
                f"{source}: metadata is not valid JSON ({err.msg} at {err.pos})"
            ) from err
        return cls.from_dict(data, source=source)
