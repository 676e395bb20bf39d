"""Fusion of wheel odometry with any exteroceptive odometry: noise models, the iSAM2
smoother, slip detection, metrics and reports. Knows nothing about cameras or images;
imports only ``calibration`` and ``datasets``.

Modules: ``steps`` (exteroceptive motion steps), ``wheels`` (wheel odometry and its noise
model), ``smoother`` (fixed-lag and full iSAM2, batch Levenberg-Marquardt), ``slip`` (slip
detection), ``fuse`` (the streaming :class:`visiodometry.fusion.fuse.Fuser` wiring them together),
``metrics``, ``report`` (the slip report folder), ``synthetic`` (labelled generated runs),
``stats`` (chi-square in closed form).
"""
