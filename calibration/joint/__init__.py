"""Joint kinematic-extrinsic calibration: wheel radii, wheelbase and ``T_robot_vis`` at once.

From any drive that excites them: per interval the wheel angle increments and the motion of
the exteroceptive frame V (pose of V at the interval's end in V at its start). The robot
motion the wheels predict is the exact arc ``W_k`` of ``visiodometry.core.kinematics``; the one V
implies is ``T V_k T^-1`` with ``T = T_robot_vis`` (paper eq. 5). The residual of interval
(or group of consecutive intervals) ``k`` is::

    r_k = Log(W_k^-1 * T V_k T^-1)          (robot-frame twist: x_m, y_m, theta_rad)

Method (Censi, Franchi, Marchionni, Oriolo, "Simultaneous calibration of odometry and sensor
parameters for mobile robots", IEEE T-RO 29(2), 2013):

1. Closed-form start. The heading change is linear in ``J21 = -r_L / b`` and
   ``J22 = r_R / b``: ``theta_k = J21 dphi_L + J22 dphi_R`` (linear least squares). With
   those fixed the robot translation is ``b`` times a known vector, so ``W_k T = T V_k`` is
   linear in ``(b, x, y, cos yaw, sin yaw)``; minimising it on ``cos^2 + sin^2 = 1`` reduces
   to the smallest eigenvector of a 2x2 Schur complement. Both steps trim outliers.
2. Nonlinear refinement with GTSAM (one ``CustomFactor`` holding all whitened residuals,
   Levenberg-Marquardt): first reweighted as a Cauchy M-estimate (outlier intervals do not
   pull), then, with the outliers found by their Mahalanobis distance removed, with the
   Gaussian model below, whose marginals give the covariance of the result.

Noise: either known (``vis_covariance`` of the V motions and ``wheel_sigma_rad``, the
quantisation sigma of one wheel angle reading), propagated to every residual; or, when
neither is given, estimated from the data (what Censi et al. do): a diagonal covariance per
kind of manoeuvre (spot rotations, straight runs, turns about one wheel, each way: the
noise of a spot rotation is not that of a straight run).

Model error. On real data the residuals of one kind of manoeuvre share an offset that does
not average out: on Censi's l90 drive the mean heading residual of the two runs of
clockwise spot rotations is -0.061 and -0.052 degrees, of counter-clockwise ones -0.016 and
-0.011 degrees, each with a standard error of 0.009. Fitted from the spot rotations and one
kind of turn about one wheel, the wheelbase comes out between 85.8 and 90.4 mm, where
independent noise gives each fit a 1-sigma of 0.7 %. So the covariance holds, besides the
noise, one random offset per kind (sectors of the direction of ``(dphi_L, dphi_R)``,
:data:`KIND_SECTORS`), of size proportional to the group's wheel motion, with a diagonal
variance estimated from how far the kinds disagree beyond their noise (``model_sigma``;
only when they disagree beyond it at the 1 % level, :data:`HETEROGENEITY_Z`: on simulated
drives without model error there is none). More of one manoeuvre then stops helping once
its offset dominates: a parameter is as good as the variety of manoeuvres that determine
it, and the advice for a poorly determined one is the manoeuvre that would cut its
variance most, judged from this covariance.

Symmetries. Besides the mirror below, wheel data ``(-dphi_R, -dphi_L)`` fit exactly as
well as ``(dphi_L, dphi_R)``, with the radii exchanged and ``T`` turned by 180 degrees: the
robot's forward taken as its back. With the radii free in sign, negated wheels, swapped
wheels and a mirrored V (its y and theta negated) all fit exactly, with both radii negative
and V put at three different mountings; only a nominal mounting tells them apart. One
negative radius is one encoder counting backwards. Radii of implausible size are units:
increments in degrees or ticks, V translations in millimetres (see :func:`_diagnose`).

The model has an exact mirror ambiguity: negative radii and wheelbase with ``T`` turned by
180 degrees about the robot origin predict the same motions; the physical solution
(positive wheelbase) is returned. The camera scale (from the tape calibration) and the
wheel radii are not both observable from driving: scaling V by ``k`` scales the radii,
wheelbase and the position of V by ``k`` and fits equally well. The radii are therefore
exactly as good as the tape scale; ``scale_rel_sigma`` adds its uncertainty.

Quantised encoders: one tick error on an interval of a 25 fps recording is 15 % of the wheel
motion, but it does not accumulate (the count is exact up to the last tick). Grouping
``window`` consecutive intervals into one residual (compose the V motions, compose the
per-interval arcs) keeps the error of one tick while the motion grows: use about one second.

This package is the public face; each job is a module of its own: ``result``
(:class:`JointCalibration`), ``model`` (grouped residuals and their Jacobians), ``noise``
(residual covariance and whitening), ``kinds`` (manoeuvre kinds and their model error),
``closed_form`` (the start), ``diagnose`` (missing manoeuvres; inputs of the wrong sign,
handedness or unit), ``solve`` (the GTSAM refinement), ``advice`` (the manoeuvre that helps a
poorly determined parameter) and ``calibrate`` (:func:`calibrate_joint`, in stages).
"""

from __future__ import annotations

from visiodometry.calibration.joint.advice import (
    FAMILIES,
    MIN_GAIN,
    WEAK_POSITION_M,
    WEAK_RELATIVE,
    WEAK_YAW_RAD,
)
from visiodometry.calibration.joint.calibrate import (
    HETEROGENEITY_Z,
    MODEL_ITERATIONS,
    OUTLIER_CHI2,
    SCREEN_CHI2,
    calibrate_joint,
)
from visiodometry.calibration.joint.diagnose import (
    MIN_RATIO_SPREAD,
    MIN_ROTATION_RAD,
    MIN_SHARE,
    RADIUS_PER_WHEELBASE,
    WHEELBASE_M,
)
from visiodometry.calibration.joint.kinds import KIND_SECTORS, MIN_KIND_OFFSET, MIN_KIND_RESIDUALS
from visiodometry.calibration.joint.model import auto_window, mirror_solution
from visiodometry.calibration.joint.result import PARAMETER_NAMES, JointCalibration
from visiodometry.calibration.joint.solve import ROBUST_ROUNDS

__all__ = [
    "FAMILIES",
    "HETEROGENEITY_Z",
    "KIND_SECTORS",
    "MIN_GAIN",
    "MIN_KIND_OFFSET",
    "MIN_KIND_RESIDUALS",
    "MIN_RATIO_SPREAD",
    "MIN_ROTATION_RAD",
    "MIN_SHARE",
    "MODEL_ITERATIONS",
    "OUTLIER_CHI2",
    "PARAMETER_NAMES",
    "RADIUS_PER_WHEELBASE",
    "ROBUST_ROUNDS",
    "SCREEN_CHI2",
    "WEAK_POSITION_M",
    "WEAK_RELATIVE",
    "WEAK_YAW_RAD",
    "WHEELBASE_M",
    "JointCalibration",
    "auto_window",
    "calibrate_joint",
    "mirror_solution",
]
