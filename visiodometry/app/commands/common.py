"""Options and steps the verbs share: the recording, its topics, the rig, the output."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from visiodometry.core.errors import ConfigError


def add_recording_arguments(parser: argparse.ArgumentParser) -> None:
    """``REC`` and the topic options (auto-detected when not given)."""
    parser.add_argument(
        "recording",
        metavar="REC",
        help="recording: rosbag1 .bag, rosbag2 folder (mcap or sqlite3) or plain folder",
    )
    topics = parser.add_argument_group("topics (detected when unambiguous)")
    topics.add_argument(
        "--camera-topics",
        metavar="TOPICS",
        help="image topics in camera order, comma-separated, or NAME=TOPIC pairs",
    )
    topics.add_argument("--wheel-topic", metavar="TOPIC", help="JointState or wheel ticks topic")
    topics.add_argument(
        "--wheel-joints",
        metavar="LEFT,RIGHT",
        help="names of the left and right wheel joints in the JointState messages",
    )
    topics.add_argument(
        "--ground-truth-topic", metavar="TOPIC", help="Odometry/PoseStamped ground truth topic"
    )


def add_rig_argument(parser: argparse.ArgumentParser, *, required: bool = False) -> None:
    parser.add_argument(
        "--rig",
        metavar="FILE",
        required=required,
        help="rig YAML (cameras, T_robot_vis, wheels)"
        + ("" if required else "; default: the rig stored in the recording"),
    )


def add_quiet_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars")


def add_overwrite_argument(parser: argparse.ArgumentParser, output: str = "--output") -> None:
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help=f"replace what is at {output} even when it is not an earlier output of this "
        "command (never an input of the run, the working directory or a folder holding it)",
    )


#: Options whose values are input files or folders of a run.
INPUT_OPTIONS = ("recording", "source", "rig", "survey", "config", "estimate", "gt")


def run_inputs(args: argparse.Namespace) -> list[str]:
    """The input paths of a run (its outputs may never replace, hold or lie inside them):
    the recording (and the rosbag2 folder of a ``.mcap``/``.db3`` file given as one), the
    rig, the survey, the configuration, the trajectories ``evaluate`` compares."""
    paths = []
    for name in INPUT_OPTIONS:
        value = getattr(args, name, None)
        if isinstance(value, (str, Path)) and str(value):
            paths.append(str(value))
            p = Path(value)
            if p.suffix in (".mcap", ".db3") and (p.parent / "metadata.yaml").exists():
                paths.append(str(p.parent))
    return paths


def parse_camera_topics(text: str | None) -> list[str] | dict[str, str] | None:
    """``a,b`` (topics in camera order) or ``left=/a,right=/b`` (by camera name)."""
    if not text:
        return None
    parts = [p.strip() for p in text.split(",") if p.strip()]
    if all("=" in p for p in parts):
        return {p.split("=", 1)[0].strip(): p.split("=", 1)[1].strip() for p in parts}
    if any("=" in p for p in parts):
        raise ConfigError(
            f"--camera-topics: mix of NAME=TOPIC and plain topics in {text!r}; use one form"
        )
    return parts


def parse_joints(text: str | None) -> tuple[str, str] | None:
    if not text:
        return None
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 2 or not all(parts):
        raise ConfigError(f"--wheel-joints: expected LEFT,RIGHT joint names, got {text!r}")
    return parts[0], parts[1]


def load_rig_option(path: str | None) -> Any:
    """The rig of ``--rig`` (validated), or ``None``."""
    if not path:
        return None
    from visiodometry.core.rig import load_rig

    return load_rig(path)


def open_from_args(args: argparse.Namespace, *, rig: Any = None) -> Any:
    """Open ``args.recording`` with the topic options."""
    from visiodometry.datasets import open_recording

    path = Path(args.recording)
    if not path.exists():
        raise ConfigError(f"{path}: recording not found")
    return open_recording(
        path,
        camera_topics=parse_camera_topics(getattr(args, "camera_topics", None)),
        wheel_topic=getattr(args, "wheel_topic", None),
        ground_truth_topic=getattr(args, "ground_truth_topic", None),
        wheel_joints=parse_joints(getattr(args, "wheel_joints", None)),
        rig=rig,
    )


def rig_for(rec: Any, rig: Any) -> Any:
    """The rig to process with: ``--rig`` if given, else the recording's own."""
    if rig is not None:
        return rig
    if rec.rig is not None:
        return rec.rig
    raise ConfigError(
        f"{rec.path}: no rig stored in the recording; give one with --rig FILE "
        "(see 'visiodometry calibrate')"
    )


def default_output(recording: str, verb: str) -> str:
    """``<recording name>.<verb>`` next to the working directory."""
    name = Path(recording.rstrip("/")).name or "run"
    for suffix in (".bag", ".mcap", ".db3"):
        if name.endswith(suffix):
            name = name[: -len(suffix)]
    return f"{name}.{verb}"


def config_text(args: argparse.Namespace) -> str:
    from visiodometry.app.config import dump_settings

    return dump_settings(str(args.verb), getattr(args, "_settings", {}))
