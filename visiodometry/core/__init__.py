"""The core every layer shares (layer 0; imports nothing else of the project).

Errors (:mod:`~visiodometry.core.errors`), SE(2) maths (:mod:`~visiodometry.core.se2`),
differential-drive kinematics (:mod:`~visiodometry.core.kinematics`), the rig model
(:mod:`~visiodometry.core.rig`: cameras, wheels, ``T_robot_vis``), atomic outputs
(:mod:`~visiodometry.core.atomic`, :mod:`~visiodometry.core.fileio`), plain-data conversion
(:mod:`~visiodometry.core.plain`), value checks (:mod:`~visiodometry.core.checks`), and the
per-step columns kept in memory or on disk (:mod:`~visiodometry.core.columns`,
:mod:`~visiodometry.core.spool`).
"""
