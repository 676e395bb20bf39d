"""Vision (layer 4): ground-camera images to shift vectors to motion steps.

:mod:`~visiodometry.vision.shifts` tracks each camera's image shift between consecutive
frames by phase correlation (its compiled kernels in :mod:`~visiodometry.vision._kernels`);
:mod:`~visiodometry.vision.motion` solves a pair of shifts for the robot's motion (the
midpoint model, paper eq. 5) with its covariance. Imports only the core and calibration.
"""
