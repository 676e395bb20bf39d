"""visiodometry: dual ground-camera odometry fused with wheel encoders (top layer).

Images to shift vectors (:mod:`visiodometry.vision.shifts`), shift pairs to motion steps
(:mod:`visiodometry.vision.motion`), and the application: the pipeline and the command line.
"""

from visiodometry._version import __version__

__all__ = ["__version__"]
