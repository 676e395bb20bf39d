"""The simulator: recordings with exact ground truth.

- :func:`simulate` (:mod:`visiodometry.datasets.simulator.run`): a preset or configuration to a
  recording
  in any format, streamed to disk, with the nominal and the true rig stored.
- :mod:`visiodometry.datasets.simulator.presets`: ``paper-run1``, ``paper-run2``, ``slip``,
  ``calibration``, ``tape``, ``random``.
- :mod:`visiodometry.datasets.simulator.robot`: the differential drive with imperfect wheels,
  encoders and
  injected slip; the true rig (:func:`true_rig`, :class:`RigErrors`).
- :mod:`visiodometry.datasets.simulator.ground`: the infinite, seeded ground texture (photographs
  and
  procedural carpet), generated tile by tile.
- :mod:`visiodometry.datasets.simulator.camera`: rendering the ground through the rig's camera
  model,
  with motion blur, sensor noise, lighting change and optional tilt.
- :mod:`visiodometry.datasets.simulator.tape`: tape-measure calibration images with their true
  marks.
"""

from __future__ import annotations

from visiodometry.datasets.simulator.camera import (
    CameraRenderer,
    Sensor,
    SensorModel,
    image_motion_px,
)
from visiodometry.datasets.simulator.ground import GROUND_KINDS, GroundTexture
from visiodometry.datasets.simulator.presets import PRESETS, SimConfig, preset
from visiodometry.datasets.simulator.robot import NO_ERRORS, RigErrors, Segment, SlipEvent, true_rig
from visiodometry.datasets.simulator.run import SimResult, prepare, simulate
from visiodometry.datasets.simulator.tape import (
    TapePlacement,
    TapeStyle,
    TapeViews,
    default_placements,
    render_tape_views,
)

__all__ = [
    "GROUND_KINDS",
    "NO_ERRORS",
    "PRESETS",
    "CameraRenderer",
    "GroundTexture",
    "RigErrors",
    "Segment",
    "Sensor",
    "SensorModel",
    "SimConfig",
    "SimResult",
    "SlipEvent",
    "TapePlacement",
    "TapeStyle",
    "TapeViews",
    "default_placements",
    "image_motion_px",
    "prepare",
    "preset",
    "render_tape_views",
    "simulate",
    "true_rig",
]
