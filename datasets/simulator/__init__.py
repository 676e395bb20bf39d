"""The simulator: recordings with exact ground truth.

- :mod:`datasets.simulator.ground`: the infinite, seeded ground texture (photographs and
  procedural carpet), generated tile by tile.
- :mod:`datasets.simulator.camera`: rendering the ground through the rig's camera model,
  with motion blur, sensor noise, lighting change and optional tilt.
- :mod:`datasets.simulator.tape`: tape-measure calibration images with their true marks.
"""

from __future__ import annotations

from datasets.simulator.camera import CameraRenderer, Sensor, SensorModel, image_motion_px
from datasets.simulator.ground import GROUND_KINDS, GroundTexture
from datasets.simulator.tape import (
    TapePlacement,
    TapeStyle,
    TapeViews,
    default_placements,
    render_tape_views,
)

__all__ = [
    "GROUND_KINDS",
    "CameraRenderer",
    "GroundTexture",
    "Sensor",
    "SensorModel",
    "TapePlacement",
    "TapeStyle",
    "TapeViews",
    "default_placements",
    "image_motion_px",
    "render_tape_views",
]
