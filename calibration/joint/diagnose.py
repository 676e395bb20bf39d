"""What is wrong with a drive before it is fitted, in one line each: manoeuvres missing
from it (excitation), wheel and V data of the wrong sign, handedness or unit, and a
mounting far from the nominal one that a double error explains."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from visiodometry.calibration.joint.closed_form import _closed_form
from visiodometry.calibration.joint.model import _group, _Groups, _residuals
from visiodometry.core import se2
from visiodometry.core.errors import CalibrationError

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: Less rotation than this (sum of |heading change|) leaves wheelbase and V's position free.
MIN_ROTATION_RAD = math.radians(5.0)

#: Below this share of the wheel motion, "no translation" / "no rotation".
MIN_SHARE = 0.02

#: Least circular spread (1 - resultant length) of the wheel ratio ``dphi_R : dphi_L`` over
#: the residuals, as a doubled angle (direction-free): less than this is one wheel-speed
#: ratio throughout (within about 5 %), which cannot separate the radii.
MIN_RATIO_SPREAD = 5e-3

#: Plausible wheel radius per wheelbase (differential-drive robots are at about 0.05-0.6:
#: small wheels under a wide cart, large ones on a narrow robot), and plausible wheelbase
#: in metres; outside them the units are wrong (wheel increments in degrees give 1/57 of
#: the ratio, encoder ticks less still, millimetres of V a 1000 times larger wheelbase).
RADIUS_PER_WHEELBASE = (0.04, 2.0)
WHEELBASE_M = (0.01, 20.0)


def _excitation(groups: _Groups, use: npt.NDArray[np.bool_]) -> None:
    """Raise a one-line CalibrationError naming the missing manoeuvre."""
    PL = groups.phi_l[use].sum(axis=1)
    PR = groups.phi_r[use].sum(axis=1)
    forward = float(np.sum(np.abs(PL + PR)))
    turning = float(np.sum(np.abs(PR - PL)))
    total = forward + turning
    rotation = float(np.sum(np.abs(groups.vis[use, 2])))
    n = int(np.count_nonzero(use))
    if total <= 0:
        raise CalibrationError(
            f"joint calibration: the wheels do not turn in any of the {n} intervals; "
            "drive the robot (spot rotations both ways and straight runs forward and back)"
        )
    if rotation < MIN_ROTATION_RAD or turning < MIN_SHARE * total:
        raise CalibrationError(
            f"joint calibration: the data hold almost no rotation ({math.degrees(rotation):.1f} "
            "degrees in total): the wheelbase and the position of V on the robot are not "
            "observable; add spot rotations or curves (a full turn each way)"
        )
    if forward < MIN_SHARE * total:
        raise CalibrationError(
            "joint calibration: the data hold almost no translation (the wheels turn in "
            "opposite directions throughout): only radius/wheelbase and the robot origin in V "
            "are observable, not the radii, the wheelbase or the heading of V; "
            "add straight runs forward and back"
        )
    # The ratio dphi_R : dphi_L as an angle, direction-free (doubled): a spot rotation and a
    # straight run are opposite on the doubled circle, a single ratio is one point on it.
    size = np.abs(PL) + np.abs(PR)
    weight = size * (size > 0.2 * np.median(size[size > 0]))  # ignore ticks at a stop
    doubled = 2.0 * np.arctan2(PR, PL)
    resultant = abs(np.sum(weight * np.exp(1j * doubled))) / np.sum(weight)
    if 1.0 - resultant < MIN_RATIO_SPREAD:
        moving = weight > 0
        left, right = np.abs(PL[moving]), np.abs(PR[moving])
        if np.all(left <= 1e-3 * right):
            ratio = "only the right wheel turns"
        elif np.all(right <= 1e-3 * left):
            ratio = "only the left wheel turns"
        else:
            ratio = f"right/left {float(np.median(PR[moving] / PL[moving])):.3g}"
        raise CalibrationError(
            f"joint calibration: the wheels keep one speed ratio throughout ({ratio}), so "
            "the left and right radii cannot be told apart; drive both straight runs and "
            "spot rotations"
        )
    if n < 10:
        raise CalibrationError(
            f"joint calibration: {n} usable residuals, at least 10 are needed; "
            "record a longer calibration drive"
        )


def _mm_deg(T: Array) -> str:
    return f"({T[0] * 1e3:.1f} mm, {T[1] * 1e3:.1f} mm, {math.degrees(T[2]):.1f} degrees)"


def _fit_volume(groups: _Groups, x: Array) -> float:
    """Log of the product over x, y, theta of the robust residual scale at ``x`` relative
    to the robust scale of the V motions (so that rescaling one component does not count
    as a better fit)."""
    r = _residuals(groups, x)
    rel = np.sqrt(np.median(r**2, axis=0)) / np.sqrt(np.median(groups.vis**2, axis=0) + 1e-300)
    return float(np.sum(np.log(rel + 1e-300)))


def _sign_hypotheses(x0: Array) -> list[tuple[str, str, Array, Array]]:
    """For a closed-form solution with both radii negative: the three repairs that fit the
    data exactly, as ``(cause, fix, radii, T_robot_vis)`` of the physical solution each
    implies.

    With free signs the model fits all three exactly (module docstring): negated wheels are
    absorbed by negative radii; swapped wheels are negated wheels of the robot turned by 180
    degrees (``T`` turned, radii swapped); a mirrored V is negated wheels seen through the
    reflection ``x -> -x`` of the robot frame.
    """
    rl, rr = float(x0[0]), float(x0[1])
    T = x0[3:]
    turned = se2.compose([0.0, 0.0, math.pi], T)
    reflected = np.array([-T[0], T[1], float(se2.wrap_angle(math.pi - T[2]))])
    return [
        (
            "both wheel increments have the wrong sign (or the V motions are inverted, start "
            "pose in end pose)",
            "negate dphi_left_rad and dphi_right_rad",
            np.array([-rl, -rr]),
            np.array(T, dtype=float),
        ),
        (
            "the left and right wheels are swapped",
            "swap dphi_left_rad and dphi_right_rad",
            np.array([-rr, -rl]),
            turned,
        ),
        (
            "V's motion is mirrored (its y and theta negated: a left-handed sensor frame, or a "
            "camera's mirrored flag set the wrong way)",
            "negate y and theta of vis_motion",
            np.array([-rl, -rr]),
            reflected,
        ),
    ]


def _nominal_distance(T: Array, nominal: Array, wheelbase_m: float) -> float:
    """Distance of a mounting from the nominal one: yaw in 10 degrees plus position in
    tenths of the wheelbase."""
    dyaw = abs(float(se2.wrap_angle(T[2] - nominal[2])))
    return dyaw / math.radians(10.0) + float(np.hypot(*(T[:2] - nominal[:2]))) / (0.1 * wheelbase_m)


def _check_nominal(x0: Array, nominal: Array) -> None:
    """Raise when a physical solution puts V far from the nominal mounting and one of the
    double errors that fit the data as well (with positive radii) puts it there."""
    T, b = x0[3:], float(x0[2])
    here = _nominal_distance(T, nominal, b)
    if here <= 2.0:
        return
    images = [
        (
            "the wheels look swapped and negated (the robot's forward is its back)",
            "swap dphi_left_rad and dphi_right_rad and negate both",
            se2.compose([0.0, 0.0, math.pi], T),
        ),
        (
            "the wheels look swapped and V's motion mirrored (its y and theta negated)",
            "swap dphi_left_rad and dphi_right_rad and negate y and theta of vis_motion",
            np.array([T[0], -T[1], -T[2]]),
        ),
        (
            "the wheels look negated and V's motion mirrored (its y and theta negated)",
            "negate dphi_left_rad, dphi_right_rad and y and theta of vis_motion",
            np.array([-T[0], T[1], float(se2.wrap_angle(math.pi - T[2]))]),
        ),
    ]
    d = np.array([_nominal_distance(img[2], nominal, b) for img in images])
    near = [images[k] for k in np.argsort(d) if 3.0 * d[k] < here and d[k] <= 3.0 * d.min()]
    if not near:
        return
    said = f"joint calibration: the data fit with V at {_mm_deg(T)}, far from the nominal "
    said += f"mounting {_mm_deg(nominal)}"
    if len(near) == 1:
        cause, fix, img = near[0]
        raise CalibrationError(
            f"{said}: {cause}, which fits as well and puts V at {_mm_deg(img)}; {fix} (or "
            "correct nominal_T_robot_vis)"
        )
    listed = "; or ".join(f"{cause}: V at {_mm_deg(img)}" for cause, _, img in near)
    raise CalibrationError(
        f"{said}; these fit as well and put V near it: {listed}; the one that matches the "
        "sensor's mounting is the cause (or correct nominal_T_robot_vis)"
    )


def _units_problem(radii: Array, wheelbase_m: float, ticks_per_rev: int | None) -> str | None:
    """What is implausible about physical radii and wheelbase, and the likely unit; None
    when they are plausible (see :data:`RADIUS_PER_WHEELBASE`, :data:`WHEELBASE_M`)."""
    lo, hi = RADIUS_PER_WHEELBASE
    r = float(np.mean(radii))
    ratio = r / wheelbase_m
    said = (
        f"the wheel radii come out {radii[0] * 1e3:.3g} mm and {radii[1] * 1e3:.3g} mm on a "
        f"wheelbase of {wheelbase_m * 1e3:.4g} mm"
    )
    if ratio < lo:
        ticks = ""
        if ticks_per_rev is not None:
            as_ticks = r * ticks_per_rev / (2.0 * math.pi)
            ticks = f", as ticks of the nominal {ticks_per_rev} per turn {as_ticks * 1e3:.3g} mm"
        if lo <= ratio * 180.0 / math.pi <= hi:
            return (
                f"{said} ({ratio:.2g} of it): the wheel increments are not in radians; as "
                f"degrees the radii would be {r * 180 / math.pi * 1e3:.3g} mm{ticks}: convert "
                "dphi_left_rad and dphi_right_rad to radians (degrees: pi / 180; encoder "
                "ticks: 2 pi / ticks per revolution)"
            )
        return (
            f"{said} ({ratio:.2g} of it): the wheel increments are neither radians nor "
            f"degrees (encoder ticks?){ticks}: convert dphi_left_rad and dphi_right_rad with "
            "2 pi / ticks per revolution"
        )
    if ratio > hi:
        if lo <= ratio / (2.0 * math.pi) <= hi:
            return (
                f"{said} ({ratio:.2g} times it): the wheel increments look like revolutions, "
                f"not radians (the radii would be {r / (2 * math.pi) * 1e3:.3g} mm); "
                "convert dphi_left_rad and dphi_right_rad with 2 pi"
            )
        return f"{said} ({ratio:.2g} times it): check the unit of the wheel increments (radians)"
    b_lo, b_hi = WHEELBASE_M
    if wheelbase_m > b_hi:
        if b_lo <= wheelbase_m / 1000.0 <= b_hi:
            return (
                f"{said}: the V translations look like millimetres, not metres (they would give "
                f"a wheelbase of {wheelbase_m:.4g} mm); convert x and y of vis_motion to metres"
            )
        return f"{said}: the V translations are not in metres; check the camera scale"
    if wheelbase_m < b_lo:
        return (
            f"{said}: the V translations are far too small for metres; check the camera "
            "scale (metres per pixel) and the unit of x and y of vis_motion"
        )
    return None


def _diagnose(
    data: tuple[Array, Array, Array, Array | None],
    good: npt.NDArray[np.bool_],
    window: int,
    groups: _Groups,
    x0: Array,
    nominal_T: Array | None,
    ticks_per_rev: int | None,
) -> None:
    """Raise a one-line CalibrationError naming the cause when the closed-form solution
    has radii of the wrong sign or implausible size.

    Tells apart: V's rotation in degrees (the repaired data fit far better), one encoder
    counting backwards (one radius negative), and, both negative, negated wheels, swapped
    wheels and a mirrored V, which fit equally well and differ in where they put V (the
    nominal mounting, when given, chooses); and, with the signs right, implausible units.
    """
    rl, rr, b = float(x0[0]), float(x0[1]), float(x0[2])
    if rl > 0 and rr > 0 and _units_problem(np.array([rl, rr]), b, ticks_per_rev) is None:
        if nominal_T is not None:
            _check_nominal(x0, nominal_T)
        return
    head = f"joint calibration: the wheel radii come out {rl * 1e3:.3g} mm and {rr * 1e3:.3g} mm"
    pl, pr, vis, _ = data
    theta = vis[good, 2]
    deg = vis.copy()
    deg[:, 2] = np.radians(vis[:, 2])
    g_deg = _group(pl, pr, deg, None, good, window)
    try:
        x_deg, _ = _closed_form(g_deg, np.ones(len(g_deg.vis), dtype=bool))
        better = _fit_volume(groups, x0) - _fit_volume(g_deg, x_deg)
    except CalibrationError:
        better = -math.inf
    if better > math.log(10.0):
        beyond = np.abs(theta) > math.pi
        seen = f" (|theta| reaches {np.max(np.abs(theta)):.3g}, beyond pi)" if beyond.any() else ""
        raise CalibrationError(
            f"{head}: the rotation of the V motions looks like degrees, not radians{seen}: "
            f"read as degrees the data fit {math.exp(better / 3):.3g} times better per "
            "component; convert theta of vis_motion with pi / 180"
        )
    if (rl > 0) != (rr > 0):
        side = "left" if rl <= 0 else "right"
        msg = (
            f"{head}: the {side} wheel increments have the wrong sign (the {side} encoder "
            f"counts backwards); negate dphi_{side}_rad"
        )
        units = _units_problem(np.abs([rl, rr]), b, ticks_per_rev)
        raise CalibrationError(msg + (f"; also {units}" if units else ""))
    if rl <= 0 and rr <= 0:
        hyps = _sign_hypotheses(x0)
        units = _units_problem(np.abs([rl, rr]), b, ticks_per_rev)
        tail = f"; also {units}" if units else ""
        if nominal_T is not None:
            d = np.array([_nominal_distance(h[3], nominal_T, b) for h in hyps])
            order = np.argsort(d)
            if d[order[1]] > 3.0 * d[order[0]]:
                cause, fix, _, T = hyps[int(order[0])]
                raise CalibrationError(
                    f"{head}, both negative: {cause}: repaired, the data put V at {_mm_deg(T)}, "
                    f"nearest the nominal mounting {_mm_deg(nominal_T)}; {fix}{tail}"
                )
            hyps = [hyps[int(k)] for k in order if d[k] <= 3.0 * d[order[0]]]
        listed = "; ".join(f"{cause}: V at {_mm_deg(T)}" for cause, _, _, T in hyps)
        raise CalibrationError(
            f"{head}, both negative: the signs or the handedness of the wheel and V data "
            f"disagree; these repairs fit equally well and differ in where they put V: "
            f"{listed}; the one that matches the sensor's mounting is the cause (or pass "
            f"nominal_T_robot_vis to choose){tail}"
        )
    units = _units_problem(np.array([rl, rr]), b, ticks_per_rev)
    raise CalibrationError(f"joint calibration: {units}")
