"""The joint calibration as one function, :func:`calibrate_joint`, in stages of one job each:
the inputs checked, the closed-form start and its diagnoses, the robust fit, single intervals
screened, outliers removed, the model error estimated, the advice on weak parameters."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from visiodometry.calibration.joint.advice import (
    _advice,
    _content,
    _family_gains,
    _weak_parameters,
)
from visiodometry.calibration.joint.closed_form import _closed_form, _robust_sigma
from visiodometry.calibration.joint.diagnose import _diagnose, _excitation
from visiodometry.calibration.joint.kinds import (
    _about_kinds,
    _chi2_quantile,
    _kind_noise,
    _kinds,
    _model_variance,
)
from visiodometry.calibration.joint.model import (
    _group,
    _Groups,
    _jacobian,
    _residuals,
    auto_window,
    mirror_solution,
)
from visiodometry.calibration.joint.noise import _Noise, _residual_covariance
from visiodometry.calibration.joint.result import JointCalibration
from visiodometry.calibration.joint.solve import _gauss_newton_step, _optimise, _robust_fit
from visiodometry.core import se2
from visiodometry.core.checks import finite_array
from visiodometry.core.errors import CalibrationError, CalibrationWarning, InputError
from visiodometry.core.rig import Wheels

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: Mahalanobis distance squared beyond which a residual is an outlier: the chi-square
#: (3 dof) quantile at 0.999: one clean residual in a thousand is dropped, which costs little,
#: while an interval with a failed shift of a few pixels inside a group is caught.
OUTLIER_CHI2 = 16.27

#: The same for single intervals screened inside groups: the chi-square quantile at 1 - 1e-6.
#: A single interval's residual is less Gaussian (one encoder tick is a large part of it,
#: and the two wheels' ticks are correlated when they turn in lockstep), so the bound is
#: wider; a failed exteroceptive motion is far beyond it in the lateral component anyway.
SCREEN_CHI2 = 30.7

#: Most alternations of fit and model-error estimate (they settle in three or four).
MODEL_ITERATIONS = 8

#: The kinds of manoeuvre must disagree beyond their noise at this level (standard normal
#: quantile: 1 % of drives without model error) before a model error is estimated; a
#: variance from a few kinds is too noisy to be added where there is none (on clean
#: simulated drives it inflated the radii's sigma up to twelvefold in half of them).
HETEROGENEITY_Z = 2.326


def calibrate_joint(
    dphi_left_rad: npt.ArrayLike,
    dphi_right_rad: npt.ArrayLike,
    vis_motion: npt.ArrayLike,
    *,
    vis_covariance: npt.ArrayLike | None = None,
    wheel_sigma_rad: float | None = None,
    window: int | None = None,
    nominal: Wheels | None = None,
    scale_rel_sigma: float = 0.0,
    robust: bool = True,
    model_sigma: npt.ArrayLike | None = None,
    nominal_T_robot_vis: npt.ArrayLike | None = None,
) -> JointCalibration:
    """Estimate wheel radii, wheelbase and ``T_robot_vis`` from a drive (Censi et al. 2013).

    Parameters
    ----------
    dphi_left_rad, dphi_right_rad
        ``(n,)`` wheel angle increments per interval (positive: the wheel rolls the robot
        forward).
    vis_motion
        ``(n, 3)`` motion of V over each interval: pose of V at its end in V at its start,
        ``(x_m, y_m, theta_rad)``, as ``gtsam.Pose2``. Intervals with a NaN anywhere are
        skipped (a warning counts them).
    vis_covariance
        ``(3, 3)`` or ``(n, 3, 3)`` covariance of ``vis_motion`` in its tangent space (GTSAM
        convention: ``V * Exp(d)``, order x, y, theta).
    wheel_sigma_rad
        1-sigma error of one wheel angle reading (encoder quantisation: ``tick / sqrt(12)``).
        With neither this nor ``vis_covariance`` the residual covariance is estimated from
        the data; with one of them the other is taken as zero.
    window
        Consecutive intervals per residual (compose V, compose the per-interval arcs). By
        default the smallest window in which the quantisation error of the wheel readings
        is at most 0.3 % of the typical wheel motion (see :func:`auto_window`); 1 when
        ``wheel_sigma_rad`` is not given. Noisy wheel increments bias least squares
        (errors in the variables: the wheelbase comes out too large by about the relative
        variance of the increments, 2 % at 25 fps with 500-tick encoders), grouping removes
        that bias.
    nominal
        Encoder description (ticks per revolution, counter width) copied to the result's
        wheels; without it they say 1 tick per revolution and no counter wrap-around
        (``export.calibrated_rig`` keeps the rig's own encoder values either way). Its ticks
        per revolution also size the radii when wheel increments look like encoder ticks.
    scale_rel_sigma
        Relative 1-sigma of the camera scale (from the tape calibration): radii, wheelbase
        and the position of V scale with it, and the covariance includes it.
    robust
        Cauchy M-estimate first, then outliers (Mahalanobis squared over
        :data:`OUTLIER_CHI2`) removed; otherwise plain least squares over everything.
    model_sigma
        ``(3,)`` 1-sigma of the model error shared by the residuals of one kind of
        manoeuvre (``x_m, y_m, theta_rad`` at the drive's median wheel motion per residual;
        see the module docstring). By default estimated from the data (the result's
        ``model_sigma``); zeros: noise alone. Give the value of a long drive to compare a
        part of it with the whole under one noise model.
    nominal_T_robot_vis
        ``(3,)`` mounting of V as designed or roughly measured, ``(x_m, y_m, yaw_rad)``.
        Only used to name the cause among sign and handedness errors that fit the data
        equally well (they put V at different mountings).

    Returns
    -------
    JointCalibration

    Raises
    ------
    CalibrationError
        No rotation, no translation, one wheel-speed ratio throughout, too few intervals
        (the message names the manoeuvre that would provide what is missing); or inputs
        with the wrong sign, handedness or unit, named as such: one encoder counting
        backwards, both wheel increments negated, left and right swapped, V's motion
        mirrored (with the mounting each of these implies, the nominal one choosing when
        given), V's rotation in degrees, wheel increments in degrees or ticks, V
        translations in millimetres.
    InputError
        Arrays of the wrong shape, or no finite interval at all.
    """
    drive = _validated(
        dphi_left_rad,
        dphi_right_rad,
        vis_motion,
        vis_covariance=vis_covariance,
        wheel_sigma_rad=wheel_sigma_rad,
        window=window,
        scale_rel_sigma=scale_rel_sigma,
        model_sigma=model_sigma,
        nominal_T_robot_vis=nominal_T_robot_vis,
    )
    prep, messages = _prepared(drive)
    groups = _group(*prep.data, prep.good, prep.window)
    use = np.ones(len(groups.vis), dtype=bool)
    _excitation(groups, use)
    x0, _ = _closed_form(groups, use)
    ticks_per_rev = nominal.ticks_per_rev if nominal else None
    _diagnose(prep.data, prep.good, prep.window, groups, x0, drive.nominal_T, ticks_per_rev)
    covs = _noise(prep, groups, x0, use)
    if robust:
        x, iters = _robust_fit(groups, x0, covs, use)
    else:
        x, _, iters = _optimise(groups, x0, covs, use)
    screened = np.zeros(len(prep.good), dtype=bool)
    if robust and prep.window > 1 and prep.known:
        screened = _screened_intervals(prep, x)
        if screened.any():
            groups = _group(*prep.data, prep.good & ~screened, prep.window)
            use = np.ones(len(groups.vis), dtype=bool)
    kinds, scale = _kinds(groups)
    x, covs, inlier, it = _without_outliers(prep, groups, x, kinds, scale, use, robust)
    iters += it
    x, covs, model_var, cov6, it = _with_model_error(
        prep, groups, x, covs, kinds, scale, inlier, drive.fixed_model_var
    )
    iters += it
    said = _outliers_said(groups, inlier, screened)
    if said:
        messages.append(said)
    if x[2] < 0:  # never expected from a positive start, but the mirror is exact
        x = mirror_solution(x)
    if cov6 is None:
        raise CalibrationError("joint calibration: no covariance; the problem is singular")
    cov_fit = cov6
    if scale_rel_sigma > 0:
        p = np.array([x[0], x[1], x[2], x[3], x[4], 0.0])
        cov6 = cov6 + scale_rel_sigma**2 * np.outer(p, p)
    messages += _advised(groups, x, cov6, cov_fit, covs, kinds, scale, inlier)
    for m in messages:
        warnings.warn(m, CalibrationWarning, stacklevel=2)
    r = _residuals(groups, x)
    ticks, bits = (nominal.ticks_per_rev, nominal.counter_bits) if nominal else (1, 0)
    sig = np.sqrt(np.median(np.diagonal(covs.blocks[inlier], axis1=1, axis2=2), axis=0))
    return JointCalibration(
        wheels=Wheels(
            radius_left_m=float(x[0]),
            radius_right_m=float(x[1]),
            wheelbase_m=float(x[2]),
            ticks_per_rev=ticks,
            counter_bits=bits,
        ),
        T_robot_vis=np.array([x[3], x[4], se2.wrap_angle(x[5])]),
        covariance=cov6,
        initial=x0,
        groups=groups.spans,
        residuals=r,
        mahalanobis2=covs.mahalanobis2(r),
        inlier=inlier,
        screened=np.flatnonzero(screened).astype(np.int64),
        window=prep.window,
        noise_estimated=not prep.known,
        residual_sigma=sig,
        model_sigma=np.sqrt(model_var),
        scale_rel_sigma=float(scale_rel_sigma),
        iterations=iters,
        warnings=tuple(messages),
    )


# --------------------------------------------------------------------------- the inputs


@dataclass(frozen=True)
class _Drive:
    """The checked inputs of :func:`calibrate_joint` (NaN still in place)."""

    pl: Array  # (n,)
    pr: Array  # (n,)
    vis: Array  # (n, 3)
    vis_cov: Array | None  # (n, 3, 3)
    wheel_sigma_rad: float | None
    window: int | None
    nominal_T: Array | None  # (3,)
    fixed_model_var: Array | None  # (3,): the square of a given model_sigma


def _validated(
    dphi_left_rad: npt.ArrayLike,
    dphi_right_rad: npt.ArrayLike,
    vis_motion: npt.ArrayLike,
    *,
    vis_covariance: npt.ArrayLike | None,
    wheel_sigma_rad: float | None,
    window: int | None,
    scale_rel_sigma: float,
    model_sigma: npt.ArrayLike | None,
    nominal_T_robot_vis: npt.ArrayLike | None,
) -> _Drive:
    """The inputs of :func:`calibrate_joint` checked for shape and range (InputError)."""
    vis_raw = np.asarray(vis_motion, dtype=float)
    if vis_raw.ndim != 2 or vis_raw.shape[1] != 3:
        raise InputError(f"vis_motion: expected shape (n, 3), got {vis_raw.shape}")
    n = len(vis_raw)
    pl = np.asarray(dphi_left_rad, dtype=float).reshape(-1)
    pr = np.asarray(dphi_right_rad, dtype=float).reshape(-1)
    if pl.shape != (n,) or pr.shape != (n,):
        raise InputError(
            f"wheel increments: expected {n} values each (one per vis_motion row), got "
            f"{pl.shape[0]} left and {pr.shape[0]} right"
        )
    if window is not None:
        if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 1:
            raise InputError(f"window: expected a positive integer, got {window!r}")
        window = int(window)
    if not (math.isfinite(scale_rel_sigma) and scale_rel_sigma >= 0):
        raise InputError(f"scale_rel_sigma: expected a number >= 0, got {scale_rel_sigma!r}")
    cov_in: Array | None = None
    if vis_covariance is not None:
        c = np.asarray(vis_covariance, dtype=float)
        if c.shape == (3, 3):
            c = np.broadcast_to(c, (n, 3, 3)).copy()
        if c.shape != (n, 3, 3):
            raise InputError(f"vis_covariance: expected shape (3, 3) or ({n}, 3, 3), got {c.shape}")
        cov_in = c
    nominal_T = (
        None
        if nominal_T_robot_vis is None
        else finite_array("nominal_T_robot_vis", nominal_T_robot_vis, (3,))
    )
    fixed_model_var: Array | None = None
    if model_sigma is not None:
        ms = finite_array("model_sigma", model_sigma, (3,))
        if np.any(ms < 0):
            raise InputError(f"model_sigma: expected three numbers >= 0, got {ms.tolist()}")
        fixed_model_var = ms**2
    if wheel_sigma_rad is not None:
        finite_array("wheel_sigma_rad", [wheel_sigma_rad], (1,))
        if wheel_sigma_rad < 0:
            raise InputError(f"wheel_sigma_rad: expected a number >= 0, got {wheel_sigma_rad}")
    return _Drive(pl, pr, vis_raw, cov_in, wheel_sigma_rad, window, nominal_T, fixed_model_var)


@dataclass(frozen=True)
class _Prepared:
    """The usable intervals and the noise setting: ``data`` holds the wheel increments, V
    motions and their covariance (None: estimated) with zeros where ``good`` is False."""

    data: tuple[Array, Array, Array, Array | None]
    good: npt.NDArray[np.bool_]
    window: int
    known: bool  # the noise is propagated (given), not estimated from the data
    sigma_w: float  # wheel_sigma_rad, 0 when not given


def _prepared(drive: _Drive) -> tuple[_Prepared, list[str]]:
    """The finite intervals of ``drive`` and the window; with the warning on skipped ones."""
    n = len(drive.vis)
    pl, pr, vis_raw, cov_in = drive.pl, drive.pr, drive.vis, drive.vis_cov
    known = cov_in is not None or drive.wheel_sigma_rad is not None
    good = np.isfinite(pl) & np.isfinite(pr) & np.all(np.isfinite(vis_raw), axis=1)
    if cov_in is not None:
        good &= np.all(np.isfinite(cov_in.reshape(n, 9)), axis=1)
    messages: list[str] = []
    if not good.any():
        raise InputError(
            f"joint calibration: all {n} intervals hold NaN or infinite values; "
            "expected finite wheel increments and V motions"
        )
    if not good.all():
        bad = np.flatnonzero(~good)
        messages.append(
            f"joint calibration: skipped {len(bad)} of {n} intervals with NaN or infinite "
            f"values (first at index {int(bad[0])})"
        )
    if cov_in is None and known:
        cov_in = np.zeros((n, 3, 3))
    sigma_w = float(drive.wheel_sigma_rad or 0.0)
    window = drive.window
    if window is None:
        window = auto_window(pl[good], pr[good], sigma_w)
    data = (
        np.where(good, pl, 0.0),
        np.where(good, pr, 0.0),
        np.where(good[:, None], vis_raw, 0.0),
        None if cov_in is None else np.where(good[:, None, None], cov_in, 0.0),
    )
    return _Prepared(data, good, window, known, sigma_w), messages


# --------------------------------------------------------------------------- the stages


def _noise(prep: _Prepared, grp: _Groups, x: Array, sel: npt.NDArray[np.bool_]) -> _Noise:
    """The residual covariance at ``x``: propagated, or (unknown noise) a robust diagonal
    estimate from the residuals of ``sel``."""
    fallback = None
    if not prep.known:
        r = _residuals(grp, x)[sel]
        fallback = np.diag([max(_robust_sigma(r[:, i]), 1e-12) ** 2 for i in range(3)])
    return _residual_covariance(grp, x, prep.sigma_w, fallback)


def _screened_intervals(prep: _Prepared, x: Array) -> npt.NDArray[np.bool_]:
    """Single intervals beyond :data:`SCREEN_CHI2` at ``x`` (per interval of the drive).

    A failed exteroceptive motion that hides in the wheel noise of its group still stands
    out in the interval's own residual (mostly the lateral part, which wheels cannot
    produce). Screened intervals end groups. This needs the propagated noise model: one
    diagonal estimate does not fit intervals of spot rotations and straight runs alike.
    """
    screened = np.zeros(len(prep.good), dtype=bool)
    singles = _group(*prep.data, prep.good, 1)
    all1 = np.ones(len(singles.vis), dtype=bool)
    k1, s1 = _kinds(singles)
    r1 = _about_kinds(_residuals(singles, x), k1, s1, all1)
    d1 = _noise(prep, singles, x, all1).mahalanobis2(r1)
    screened[singles.spans[d1 > SCREEN_CHI2, 0]] = True
    return screened


def _without_outliers(
    prep: _Prepared,
    groups: _Groups,
    x: Array,
    kinds: IntArray,
    scale: Array,
    use: npt.NDArray[np.bool_],
    robust: bool,
) -> tuple[Array, _Noise, npt.NDArray[np.bool_], int]:
    """Alternate outlier removal (Mahalanobis squared about the kind's offset over
    :data:`OUTLIER_CHI2`) and the fit until the inliers settle; ``(x, noise, inlier,
    iterations)``."""
    inlier = use.copy()
    iters = 0
    for _ in range(6):
        covs = _noise(prep, groups, x, inlier)
        d2 = covs.mahalanobis2(_about_kinds(_residuals(groups, x), kinds, scale, inlier))
        new_inlier = d2 <= OUTLIER_CHI2 if robust else use.copy()
        if np.count_nonzero(new_inlier) < 10:
            raise CalibrationError(
                f"joint calibration: only {int(np.count_nonzero(new_inlier))} of {len(d2)} "
                "residuals agree with the model; the wheel and V data disagree throughout "
                "(check the time alignment, the wheel signs and the V-frame convention)"
            )
        changed = not np.array_equal(new_inlier, inlier)
        inlier = new_inlier
        x, _, it = _optimise(groups, x, covs, inlier)
        iters += it
        if not changed:
            break
    return x, covs, inlier, iters


def _with_model_error(
    prep: _Prepared,
    groups: _Groups,
    x: Array,
    covs: _Noise,
    kinds: IntArray,
    scale: Array,
    inlier: npt.NDArray[np.bool_],
    fixed_model_var: Array | None,
) -> tuple[Array, _Noise, Array, Array | None, int]:
    """The final noise model and fit; ``(x, noise, model_var, cov6, iterations)``.

    Estimated noise: per manoeuvre kind, about the kind's own offset. Both: the model error
    shared by the residuals of one kind, estimated from how far the kinds disagree beyond
    their noise (or as given), alternating with the fit.
    """
    model_var = np.zeros(3) if fixed_model_var is None else fixed_model_var
    # the propagated noise hardly moves in the last fit after outlier removal
    propagated = covs if prep.known else None

    def base_noise(x: Array) -> _Noise:
        if propagated is not None:
            return propagated
        return _Noise(_kind_noise(_residuals(groups, x), kinds, scale, inlier), None)

    for step in range(0 if fixed_model_var is not None else MODEL_ITERATIONS):
        covs = base_noise(x).with_model(kinds, scale, model_var)
        x, cov_local = _gauss_newton_step(groups, x, covs, inlier)
        new_var, q, dof = _model_variance(
            covs, kinds, scale, _residuals(groups, x), _jacobian(groups, x), inlier, cov_local
        )
        if step == 0 and q <= _chi2_quantile(dof, HETEROGENEITY_Z):
            break  # the kinds agree within their noise: no model error
        settled = np.all(np.abs(new_var - model_var) <= 0.02 * np.maximum(new_var, model_var))
        model_var = new_var
        if settled:
            break
    covs = base_noise(x).with_model(kinds, scale, model_var)
    x, cov6, iters = _optimise(groups, x, covs, inlier)
    return x, covs, model_var, cov6, iters


def _outliers_said(
    groups: _Groups, inlier: npt.NDArray[np.bool_], screened: npt.NDArray[np.bool_]
) -> str | None:
    """The warning that names the excluded intervals; None when there are none."""
    n_screened = int(np.count_nonzero(screened))
    if not (n_screened or np.count_nonzero(~inlier)):
        return None
    spans = groups.spans[~inlier]
    listed = [f"{a}-{b - 1}" if b - a > 1 else f"{a}" for a, b in spans]
    listed = [str(k) for k in np.flatnonzero(screened)] + listed
    shown = ", ".join(listed[:6]) + ("" if len(listed) <= 6 else f" and {len(listed) - 6} more")
    parts = []
    if n_screened:
        parts.append(f"{n_screened} single intervals")
    if len(spans):
        parts.append(f"{len(spans)} of {len(inlier)} residuals")
    return (
        f"joint calibration: excluded {' and '.join(parts)} as outliers (intervals "
        f"{shown}): wheel slip or failed exteroceptive motion"
    )


def _advised(
    groups: _Groups,
    x: Array,
    cov6: Array,
    cov_fit: Array,
    covs: _Noise,
    kinds: IntArray,
    scale: Array,
    inlier: npt.NDArray[np.bool_],
) -> list[str]:
    """One warning per poorly determined parameter of ``cov6`` (the fit's ``cov_fit`` plus
    the camera scale's share), naming the manoeuvre that would help it most."""
    weak = _weak_parameters(x, cov6)
    if not weak:
        return []
    fit_weak = {i for i, _ in _weak_parameters(x, cov_fit)}
    gains = _family_gains(groups, x, covs, inlier)
    content = _content(kinds, scale, inlier)
    return _advice(weak, fit_weak, gains, content, kinds, inlier)
