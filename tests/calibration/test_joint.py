"""Joint kinematic-extrinsic calibration on drives with known truth.

The drives (``visiodometry.calibration.calibration_drive``) are the paper's robot at 25
fps:
500-tick encoders (1.2 mm per tick), shift noise 0.03 px at 0.1 mm/px over cameras 0.48 m
apart, 4 failed shifts and 2 slipping intervals. From that noise the solver's 1-sigma is
about 0.06 % on the radii, 0.1 % on the wheelbase, 0.05-0.15 mm on the position of V and
0.01 degrees on its yaw; the tests ask for the issue's targets (0.1 %, 0.1 %, 0.5 mm,
0.05 degrees) and for agreement within 4 sigma.
"""

from __future__ import annotations

import math
import re
import warnings
from dataclasses import replace

import numpy as np
import pytest

from visiodometry.calibration.joint import (
    PARAMETER_NAMES,
    auto_window,
    calibrate_joint,
    mirror_solution,
)
from visiodometry.calibration.joint.kinds import _kinds
from visiodometry.calibration.joint.model import _group, _residuals
from visiodometry.calibration.joint.noise import _Noise, _residual_covariance, _Whitener
from visiodometry.core import se2
from visiodometry.core.errors import CalibrationError, CalibrationWarning, InputError
from visiodometry.core.rig import Rig, default_rig
from visiodometry.datasets.simulator.calibration_drive import (
    SyntheticDrive,
    calibration_drive,
    perturbed_rig,
)

NOMINAL = default_rig()


def _truth(seed: int) -> Rig:
    return perturbed_rig(NOMINAL, np.random.default_rng(seed))


def _values(rig: Rig) -> np.ndarray:
    w = rig.wheels
    return np.array([w.radius_left_m, w.radius_right_m, w.wheelbase_m, *rig.T_robot_vis])


def _solve(drive: SyntheticDrive, **kwargs: object):  # type: ignore[no-untyped-def]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        return calibrate_joint(
            drive.dphi_left_rad,
            drive.dphi_right_rad,
            drive.vis_motion,
            vis_covariance=drive.vis_covariance,
            wheel_sigma_rad=drive.wheel_sigma_rad,
            **kwargs,  # type: ignore[arg-type]
        )


def _assert_targets(err: np.ndarray, truth: np.ndarray, sd: np.ndarray) -> None:
    assert abs(err[0] / truth[0]) < 1e-3 and abs(err[1] / truth[1]) < 1e-3, err
    assert abs(err[2] / truth[2]) < 1e-3, err
    assert np.hypot(err[3], err[4]) < 5e-4, err
    assert abs(err[5]) < math.radians(0.05), err
    assert np.all(np.abs(err) < 4 * sd), err / sd


@pytest.mark.parametrize("seed", [0, 1])
def test_recovers_radii_wheelbase_and_mounting(seed: int) -> None:
    truth = _truth(seed)
    drive = calibration_drive(truth, nominal=NOMINAL, seed=seed)
    res = _solve(drive, nominal=NOMINAL.wheels)
    tv = _values(truth)
    _assert_targets(res.values - tv, tv, np.sqrt(np.diag(res.covariance)))
    assert set(res.uncertainty) == set(PARAMETER_NAMES)
    assert res.wheels.ticks_per_rev == NOMINAL.wheels.ticks_per_rev
    # the closed-form start alone is already within a few per cent and millimetres
    assert np.all(np.abs(res.initial[:3] / tv[:3] - 1) < 0.03)
    assert np.hypot(*(res.initial[3:5] - tv[3:5])) < 0.005
    assert 0.6 < res.residual_stats()["chi2_per_dof"] < 1.6


def test_outlier_intervals_are_found_and_reported() -> None:
    truth = _truth(2)
    drive = calibration_drive(truth, nominal=NOMINAL, seed=2)
    with pytest.warns(CalibrationWarning, match="wheel slip or failed exteroceptive motion"):
        res = calibrate_joint(
            drive.dphi_left_rad,
            drive.dphi_right_rad,
            drive.vis_motion,
            vis_covariance=drive.vis_covariance,
            wheel_sigma_rad=drive.wheel_sigma_rad,
        )
    excluded = set(res.screened.tolist())
    for a, b in res.groups[~res.inlier]:
        excluded |= set(range(int(a), int(b)))
    assert set(drive.outliers.tolist()) <= excluded
    # without the outlier handling the same data give a visibly worse answer
    plain = _solve(drive, robust=False)
    tv = _values(truth)
    assert np.abs((plain.values - tv) / np.sqrt(np.diag(plain.covariance))).max() > 4


def test_model_is_exact_on_noise_free_data() -> None:
    truth = _truth(3)
    exact = truth.with_values(wheels=replace(truth.wheels, ticks_per_rev=10**9))
    drive = calibration_drive(
        exact, nominal=NOMINAL, seed=3, shift_noise_px=0.0, n_shift_failures=0, n_slips=0
    )
    good = np.ones(len(drive.vis_motion), dtype=bool)
    groups = _group(drive.dphi_left_rad, drive.dphi_right_rad, drive.vis_motion, None, good, 7)
    r = _residuals(groups, _values(exact))
    # tick of 6e-9 rad: residuals at the truth are rounding, far below any noise
    assert np.abs(r[:, :2]).max() < 1e-9 and np.abs(r[:, 2]).max() < 1e-8


def test_residual_covariance_matches_the_noise_at_the_truth() -> None:
    truth = _truth(4)
    d2 = []
    for seed in range(4):
        drive = calibration_drive(truth, nominal=NOMINAL, seed=seed, n_shift_failures=0, n_slips=0)
        good = np.ones(len(drive.vis_motion), dtype=bool)
        groups = _group(
            drive.dphi_left_rad,
            drive.dphi_right_rad,
            drive.vis_motion,
            drive.vis_covariance,
            good,
            25,
        )
        noise = _residual_covariance(groups, _values(truth), drive.wheel_sigma_rad, None)
        d2.append(noise.mahalanobis2(_residuals(groups, _values(truth))))
    # chi-square with 3 degrees of freedom: mean 3 (about 330 residuals: +-0.25)
    assert 2.5 < np.mean(np.concatenate(d2)) < 3.5


def test_covariance_matches_the_scatter_of_repeated_drives() -> None:
    truth = _truth(5)
    errs, sds = [], []
    for seed in range(20):
        drive = calibration_drive(truth, nominal=NOMINAL, seed=100 + seed)
        res = _solve(drive)
        errs.append(res.values - _values(truth))
        sds.append(np.sqrt(np.diag(res.covariance)))
    z = np.array(errs) / np.array(sds)
    # 20 drives x 6 parameters: the mean of z^2 is 1 +- 0.13 when the covariance is honest
    # (the parameters are correlated, so allow more); per parameter 1 +- 0.32
    assert 0.6 < float(np.mean(z**2)) < 1.5, np.mean(z**2, axis=0)
    assert np.all(np.mean(z**2, axis=0) < 2.5), np.mean(z**2, axis=0)


def test_mirror_solution_fits_exactly_and_the_physical_one_is_returned() -> None:
    truth = _truth(6)
    drive = calibration_drive(truth, nominal=NOMINAL, seed=6)
    good = np.ones(len(drive.vis_motion), dtype=bool)
    groups = _group(drive.dphi_left_rad, drive.dphi_right_rad, drive.vis_motion, None, good, 10)
    x = _values(truth)
    m = mirror_solution(x)
    assert m[2] < 0 and m[0] < 0
    # the same fit: the residuals are the same twists seen from the turned robot frame
    np.testing.assert_allclose(
        _residuals(groups, m), _residuals(groups, x) * [-1.0, -1.0, 1.0], atol=1e-12
    )
    np.testing.assert_allclose(mirror_solution(m), x, atol=1e-15)
    res = _solve(drive)
    assert res.wheels.wheelbase_m > 0 and res.wheels.radius_left_m > 0


def test_scale_and_radii_are_not_both_observable() -> None:
    truth = _truth(7)
    drive = calibration_drive(truth, nominal=NOMINAL, seed=7)
    base = _solve(drive)
    k = 1.01  # a camera scale 1 % too large
    scaled = drive.vis_motion.copy()
    scaled[:, :2] *= k
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        S = np.diag([k, k, 1.0])
        res = calibrate_joint(
            drive.dphi_left_rad,
            drive.dphi_right_rad,
            scaled,
            vis_covariance=S @ drive.vis_covariance @ S,
            wheel_sigma_rad=drive.wheel_sigma_rad,
            window=base.window,
        )
    # everything metric scales with the camera scale, the yaw does not: the fit is as good
    np.testing.assert_allclose(res.values[:5], base.values[:5] * k, rtol=2e-4)
    assert res.values[5] == pytest.approx(base.values[5], abs=2e-4)
    assert res.residual_stats()["chi2_per_dof"] == pytest.approx(
        base.residual_stats()["chi2_per_dof"], rel=0.05
    )
    # the tape's scale uncertainty carries over to radii, wheelbase and position
    with_scale = _solve(drive, scale_rel_sigma=5e-4)
    sd0, sd1 = np.sqrt(np.diag(base.covariance)), np.sqrt(np.diag(with_scale.covariance))
    np.testing.assert_allclose(sd1[:3], np.hypot(sd0[:3], 5e-4 * base.values[:3]), rtol=0.05)
    assert sd1[5] == pytest.approx(sd0[5], rel=0.05)


def test_estimated_noise_when_none_is_given() -> None:
    truth = _truth(8)
    drive = calibration_drive(truth, nominal=NOMINAL, seed=8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        res = calibrate_joint(
            drive.dphi_left_rad, drive.dphi_right_rad, drive.vis_motion, window=25
        )
    assert res.noise_estimated
    err = res.values - _values(truth)
    sd = np.sqrt(np.diag(res.covariance))
    # one diagonal noise estimate for spot rotations and straight runs alike weights them
    # crudely (their real noise differs by a factor of several): allow 5 sigma, 0.5 %, 1 mm
    assert np.all(np.abs(err) < 5 * sd), err / sd
    assert np.all(np.abs(err[:3] / _values(truth)[:3]) < 5e-3)
    assert np.hypot(err[3], err[4]) < 1e-3


def test_whitening_with_model_error_matches_the_dense_covariance() -> None:
    """The whitener's ``|e|^2`` is ``v^T C^-1 v`` for ``C`` built densely: noise blocks,
    cross blocks between neighbours and one offset per kind of manoeuvre (a group left out
    breaks the chain, as an outlier does)."""
    rng = np.random.default_rng(0)
    G = 12
    A = rng.normal(size=(G, 3, 3))
    blocks = A @ A.transpose(0, 2, 1) + 0.5 * np.eye(3)
    cross = 0.1 * rng.normal(size=(G, 3, 3))
    cross[-1] = 0.0
    kinds = rng.integers(0, 3, G)
    scale = rng.uniform(0.5, 2.0, G)
    model_var = np.array([0.3, 0.0, 0.7])  # one component without model error
    noise = _Noise(blocks, cross, kinds, scale, model_var)
    C = np.zeros((3 * G, 3 * G))
    for g in range(G):
        C[3 * g : 3 * g + 3, 3 * g : 3 * g + 3] = blocks[g]
        if g + 1 < G:
            C[3 * g + 3 : 3 * g + 6, 3 * g : 3 * g + 3] = cross[g]
            C[3 * g : 3 * g + 3, 3 * g + 3 : 3 * g + 6] = cross[g].T
        for h in range(G):
            if kinds[g] == kinds[h]:
                C[3 * g : 3 * g + 3, 3 * h : 3 * h + 3] += scale[g] * scale[h] * np.diag(model_var)
    active = np.ones(G, dtype=bool)
    active[4] = False
    keep = np.repeat(active, 3)
    Ca = C[np.ix_(keep, keep)]
    v = rng.normal(size=(G, 3, 2))
    e = _Whitener.build(noise, active).apply(v).reshape(-1, 2)
    va = v[active].reshape(-1, 2)
    np.testing.assert_allclose(e.T @ e, va.T @ np.linalg.solve(Ca, va), rtol=1e-10)


def _with_kind_offsets(
    drive: SyntheticDrive, truth: Rig, sigma: np.ndarray, seed: int
) -> np.ndarray:
    """V motions with one offset per kind of manoeuvre (robot-frame twist, proportional to
    each interval's wheel motion, ``sigma`` at the median motion): the model error of a
    real robot, whose manoeuvres each deviate from the ideal kinematics their own way."""
    good = np.ones(len(drive.vis_motion), dtype=bool)
    singles = _group(drive.dphi_left_rad, drive.dphi_right_rad, drive.vis_motion, None, good, 1)
    kinds, scale = _kinds(singles)
    u = np.random.default_rng(seed).normal(size=(9, 3)) * sigma  # the ninth: standing still
    twist = scale[:, None] * u[kinds]  # A' = A Exp(twist): V' = V Exp(Ad(T^-1) twist)
    Ad = se2.adjoint(se2.inverse(truth.T_robot_vis))
    return se2.compose(drive.vis_motion, se2.expmap(twist @ Ad.T))


def test_model_error_between_manoeuvres_is_in_the_covariance() -> None:
    """Offsets per kind of manoeuvre of 0.5 % of the motion (wheel contact or sensor
    effects that no noise model holds), on a drive of all eight kinds: the noise-only
    covariance is off by tens of its sigmas; with the model error estimated from how the
    kinds disagree the error is within 4 sigma, and the estimate has the injected size
    (within a factor of 2: a variance from eight kinds, less what the fit absorbs)."""
    b = NOMINAL.wheels.wheelbase_m
    plan: list[tuple[str, object]] = [("pause", 0.5)]
    for step in (
        ("spot", 2 * math.pi),
        ("straight", 1.0),
        ("spot", -2 * math.pi),
        ("straight", -1.0),
        *(("arc", (r, a)) for r in (b / 2, -b / 2) for a in (math.pi, -math.pi)),
    ):
        plan += [step, ("pause", 0.5)]
    truth = _truth(20)
    drive = calibration_drive(truth, nominal=NOMINAL, seed=20, plan=tuple(plan))  # type: ignore[arg-type]
    per_interval = np.array([30e-6, 30e-6, 8e-5])  # 0.5 % of 6 mm and of 0.016 rad
    bent = replace(drive, vis_motion=_with_kind_offsets(drive, truth, per_interval, seed=20))
    window = 10  # about 20 residuals per kind (the errors-in-variables bias stays 0.1 %)
    res = _solve(bent, window=window)
    plain = _solve(bent, window=window, model_sigma=[0.0, 0.0, 0.0])
    tv = _values(truth)
    z = (res.values - tv) / np.sqrt(np.diag(res.covariance))
    z0 = (plain.values - tv) / np.sqrt(np.diag(plain.covariance))
    assert np.abs(z0).max() > 20, z0
    assert np.all(np.abs(z) < 4), z
    # the model error is given per residual: a group of `window` intervals at the median
    ratio = res.model_sigma / (per_interval * window)
    assert np.all((ratio > 0.5) & (ratio < 2)), ratio


def test_auto_window_follows_the_encoder_resolution() -> None:
    drive = calibration_drive(_truth(0), nominal=NOMINAL, seed=0)
    w = auto_window(drive.dphi_left_rad, drive.dphi_right_rad, drive.wheel_sigma_rad)
    # sqrt(2) * tick / sqrt(12) / (0.003 * median motion per interval): about 30 at 25 fps
    assert 20 <= w <= 40
    assert auto_window(drive.dphi_left_rad, drive.dphi_right_rad, 0.0) == 1
    assert auto_window(drive.dphi_left_rad, drive.dphi_right_rad, drive.wheel_sigma_rad / 4) < w / 3


# --------------------------------------------------------------------------- bad input


def _plan_drive(plan: tuple[tuple[str, object], ...]) -> SyntheticDrive:
    return calibration_drive(
        _truth(9),
        nominal=NOMINAL,
        seed=9,
        plan=plan,
        n_shift_failures=0,
        n_slips=0,  # type: ignore[arg-type]
    )


def test_no_rotation_names_spot_rotations() -> None:
    drive = _plan_drive((("straight", 1.0), ("pause", 0.5), ("straight", -1.0)))
    with pytest.raises(
        CalibrationError,
        match=r"almost no rotation.*wheelbase and the position of V.*add spot rotations",
    ):
        _solve(drive)


def test_no_translation_names_straight_runs() -> None:
    drive = _plan_drive((("spot", 2 * math.pi), ("pause", 0.5), ("spot", -2 * math.pi)))
    with pytest.raises(CalibrationError, match=r"almost no translation.*add straight runs"):
        _solve(drive)


def test_one_wheel_ratio_throughout_cannot_separate_the_radii() -> None:
    drive = _plan_drive((("arc", (0.5, math.pi)), ("pause", 0.5), ("arc", (0.5, -math.pi))))
    with pytest.raises(
        CalibrationError, match=r"one speed ratio throughout.*straight runs and spot rotations"
    ):
        _solve(drive)


def test_turning_one_wheel_only_is_named() -> None:
    b = NOMINAL.wheels.wheelbase_m
    drive = _plan_drive((("arc", (b / 2, math.pi)), ("pause", 0.5), ("arc", (b / 2, -math.pi))))
    assert np.all(drive.dphi_left_rad == 0)
    with pytest.raises(CalibrationError, match=r"one speed ratio throughout \(only the right"):
        _solve(drive)


def test_encoder_counting_backwards_is_named() -> None:
    drive = calibration_drive(_truth(10), nominal=NOMINAL, seed=10)
    with pytest.raises(CalibrationError, match="left encoder counts backwards"):
        calibrate_joint(-drive.dphi_left_rad, drive.dphi_right_rad, drive.vis_motion)


def test_nan_intervals_are_skipped_with_a_warning() -> None:
    drive = calibration_drive(_truth(11), nominal=NOMINAL, seed=11)
    vis = drive.vis_motion.copy()
    vis[[5, 500, 501]] = np.nan
    with pytest.warns(CalibrationWarning) as caught:
        res = calibrate_joint(
            drive.dphi_left_rad,
            drive.dphi_right_rad,
            vis,
            vis_covariance=drive.vis_covariance,
            wheel_sigma_rad=drive.wheel_sigma_rad,
        )
    assert re.search(
        r"skipped 3 of \d+ intervals with NaN.*first at index 5", str(caught[0].message)
    )
    assert not np.any((res.groups[:, 0] <= 500) & (res.groups[:, 1] > 500))
    with pytest.raises(InputError, match="all 10 intervals hold NaN"):
        calibrate_joint(np.zeros(10), np.zeros(10), np.full((10, 3), np.nan))


def test_wrong_shapes_are_input_errors() -> None:
    with pytest.raises(InputError, match=r"vis_motion: expected shape \(n, 3\)"):
        calibrate_joint(np.zeros(4), np.zeros(4), np.zeros((4, 2)))
    with pytest.raises(InputError, match="expected 4 values each"):
        calibrate_joint(np.zeros(3), np.zeros(4), np.zeros((4, 3)))
    with pytest.raises(InputError, match=r"vis_covariance: expected shape \(3, 3\) or \(4, 3, 3\)"):
        calibrate_joint(np.zeros(4), np.zeros(4), np.zeros((4, 3)), vis_covariance=np.eye(2))
    with pytest.raises(InputError, match="window: expected a positive integer"):
        calibrate_joint(np.zeros(4), np.zeros(4), np.zeros((4, 3)), window=0)


def test_standing_still_is_no_calibration_drive() -> None:
    with pytest.raises(CalibrationError, match="the wheels do not turn"):
        calibrate_joint(np.zeros(50), np.zeros(50), se2.expmap(np.zeros((50, 3))))
