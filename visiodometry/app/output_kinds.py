"""What each command writes, as :func:`visiodometry.core.atomic.claim_output` recognises it:
one :class:`~visiodometry.core.atomic.OutputKind` per kind of output (the closed set of
output kinds), so that only an earlier output of the same kind is replaced without
``--overwrite``."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from visiodometry.calibration.export import ROS_DIFF_DRIVE_HEADER
from visiodometry.core.atomic import OutputKind
from visiodometry.core.rig import RIG_FORMAT

Array = npt.NDArray[np.float64]

#: The output folders of ``track``, ``smooth`` and ``slip``, by command.
RUN_KINDS = {
    verb: OutputKind(verb, f"a '{verb}' output folder", folder=True)
    for verb in ("track", "smooth", "slip")
}
#: The report folder of ``demo``.
DEMO = OutputKind("demo", "a 'demo' report folder", folder=True)
#: A rig YAML file (``calibrate``), recognised by its format line.
RIG_FILE = OutputKind("rig", "a rig YAML file", folder=False, signature=f"format: {RIG_FORMAT}")
#: The ``diff_drive_controller`` parameters of ``calibrate joint``, by their first line.
DIFF_DRIVE_FILE = OutputKind(
    "diff-drive",
    "a diff_drive_controller YAML file of 'calibrate joint'",
    folder=False,
    signature=ROS_DIFF_DRIVE_HEADER,
)
#: Format of the metrics JSON of ``evaluate -o``.
EVALUATION_FORMAT = "visiodometry-evaluation/1"
#: The metrics JSON of ``evaluate -o``, by its format field.
EVALUATION_FILE = OutputKind(
    "evaluation",
    "a metrics JSON file of 'evaluate'",
    folder=False,
    signature=f'"format": "{EVALUATION_FORMAT}"',
)
