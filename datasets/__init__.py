"""Recordings: the data model, rosbag1/rosbag2/folder readers and writers, trajectory
files, the ground-truth survey, and the simulator. Imports only ``visiodometry.core``.

The interfaces the rest of the toolkit builds on:

- :func:`open_recording` -> :class:`Recording` (rosbag1 ``.bag``, rosbag2 folder with mcap
  or sqlite3 storage, or the plain folder format; a context manager).
- :class:`RecordingWriter` (the same three formats, streaming).
- :class:`FrameSet`, :class:`WheelSamples`, :class:`PoseSeries`, :class:`SlipLabel`,
  :class:`TapeNote`, :class:`RecordingSummary`: what a recording yields.
- :mod:`visiodometry.datasets.trajectory` (TUM and CSV with covariance),
  :mod:`visiodometry.datasets.marks` (tape
  marks CSV), :mod:`visiodometry.datasets.survey` (the end-pose survey, paper §4.1).
- :mod:`visiodometry.datasets.simulator`: simulated recordings with exact ground truth.
"""

from __future__ import annotations

from visiodometry.core.tape_marks import TapeMarks
from visiodometry.datasets.errors import DataError
from visiodometry.datasets.marks import read_marks, write_marks
from visiodometry.datasets.metadata import RecordingMetadata
from visiodometry.datasets.model import (
    FrameSet,
    PoseSeries,
    SlipLabel,
    TapeNote,
    WarningCounter,
    WheelSamples,
)
from visiodometry.datasets.recording import (
    FramePlan,
    Recording,
    RecordingSummary,
    Stream,
    detect_format,
    open_recording,
)
from visiodometry.datasets.survey import (
    SurveyLengths,
    SurveyResult,
    read_survey,
    survey_end_pose,
    write_survey,
)
from visiodometry.datasets.trajectory import (
    Trajectory,
    read_trajectory,
    read_trajectory_csv,
    read_tum,
    write_trajectory_csv,
    write_tum,
)
from visiodometry.datasets.writers import FORMATS, RecordingWriter, camera_topic

__all__ = [
    "FORMATS",
    "DataError",
    "FramePlan",
    "FrameSet",
    "PoseSeries",
    "Recording",
    "RecordingMetadata",
    "RecordingSummary",
    "RecordingWriter",
    "SlipLabel",
    "Stream",
    "SurveyLengths",
    "SurveyResult",
    "TapeMarks",
    "TapeNote",
    "Trajectory",
    "WarningCounter",
    "WheelSamples",
    "camera_topic",
    "detect_format",
    "open_recording",
    "read_marks",
    "read_survey",
    "read_trajectory",
    "read_trajectory_csv",
    "read_tum",
    "survey_end_pose",
    "write_marks",
    "write_survey",
    "write_trajectory_csv",
    "write_tum",
]
