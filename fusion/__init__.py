"""Fusion of wheel odometry with any exteroceptive odometry: noise models, the iSAM2
smoother, slip detection, metrics and reports. Knows nothing about cameras or images;
imports only ``calibration`` and ``datasets``."""
