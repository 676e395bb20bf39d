"""Topic roles: which stream types are images, wheels and poses, ground-truth names
and camera names of image topics.
"""

from __future__ import annotations

import re
from pathlib import Path

from visiodometry.datasets import messages as msgs

# Stream types of the folder format, so that role detection treats all formats alike.
FOLDER_IMAGES = "folder/png"
FOLDER_WHEELS = "folder/wheels"
FOLDER_POSES = "folder/poses"

_IMAGE_TYPES = (*msgs.IMAGE_TYPES, FOLDER_IMAGES)
_WHEEL_TYPES = (*msgs.WHEEL_TYPES, FOLDER_WHEELS)
_POSE_TYPES = (*msgs.POSE_TYPES, FOLDER_POSES)
_IMAGE_SUFFIXES = {
    "image_raw",
    "image",
    "image_rect",
    "image_mono",
    "image_color",
    "compressed",
    "raw",
}
_TRUTH_WORDS = ("ground_truth", "groundtruth", "truth", "mocap", "vicon", "optitrack")


def is_truth_topic(topic: str) -> bool:
    """Whether a pose topic's name says it is ground truth (``/ground_truth/pose``,
    ``/mocap/robot``, ``/gt/odom``, ...)."""
    name = topic.lower().replace("-", "_")
    return any(w in name for w in _TRUTH_WORDS) or "gt" in re.split(r"[/_.]", name)


def _secs(stamp_ns: int) -> str:
    return f"{stamp_ns * 1e-9:.3f} s"


class _Where:
    """``<path>: <topic> message <i> (t=<s>)`` for error messages, formatted only when one
    is raised (a frame is decoded in a few microseconds; formatting would be a third)."""

    __slots__ = ("i", "path", "stamp", "topic")

    def __init__(self, path: Path, topic: str, i: int, stamp: int) -> None:
        self.path, self.topic, self.i, self.stamp = path, topic, i, stamp

    def __str__(self) -> str:
        return f"{self.path}: {self.topic} message {self.i} (t={_secs(self.stamp)})"

    def __format__(self, spec: str) -> str:
        return format(str(self), spec)


def camera_name_of(topic: str) -> str:
    """Camera name of an image topic: ``/camera/left/image_raw`` -> ``left``."""
    parts = [p for p in topic.split("/") if p]
    while len(parts) > 1 and parts[-1] in _IMAGE_SUFFIXES:
        parts.pop()
    return parts[-1] if parts else topic
