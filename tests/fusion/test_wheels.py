"""Wheel odometry: interpolation to exteroceptive stamps, the noise model, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from visiodometry.core import kinematics, se2
from visiodometry.core.errors import InputError
from visiodometry.core.rig import default_rig
from visiodometry.fusion.wheels import (
    WheelAngles,
    WheelNoise,
    WheelOdometry,
    wheel_motion_covariance,
)

WHEELS = default_rig().wheels
TICK_M = WHEELS.metres_per_tick[0]  # about 1.2 mm


def _odometry(t_s: np.ndarray, left: np.ndarray, right: np.ndarray, **kw: object) -> WheelOdometry:
    odo = WheelOdometry(WHEELS, noise=WheelNoise(**kw))  # type: ignore[arg-type]
    odo.add_samples((t_s * 1e9).astype(np.int64), left, right)
    return odo


def test_linear_angles_interpolate_exactly_on_another_clock() -> None:
    # encoders at 70 Hz, steps at 25 Hz with an offset: constant wheel speeds
    t = np.arange(0, 2.0, 1 / 70)
    wl, wr = 2.0, 3.0  # rad/s
    odo = _odometry(t, wl * t, wr * t)
    stamps = (np.arange(0.013, 1.9, 0.04) * 1e9).astype(np.int64)
    steps = odo.steps(stamps[:-1], stamps[1:])
    dt = np.diff(stamps) * 1e-9
    assert steps.has_data.all()
    # stamps are whole nanoseconds: 1 ns at these speeds is under 1e-9 m
    np.testing.assert_allclose(steps.ds_m[:, 0], wl * dt * WHEELS.radius_left_m, atol=1e-9)
    np.testing.assert_allclose(steps.ds_m[:, 1], wr * dt * WHEELS.radius_right_m, atol=1e-9)
    np.testing.assert_allclose(
        steps.motion,
        kinematics.arc_motion(steps.ds_m[:, 0], steps.ds_m[:, 1], WHEELS.wheelbase_m),
        atol=1e-15,
    )


def test_quantisation_variance_follows_interpolation_weight() -> None:
    t = np.array([0.0, 0.02])
    odo = _odometry(t, np.zeros(2), np.zeros(2))
    _, qv, ok = odo.angles_at(np.array([0, 5_000_000, 10_000_000, 20_000_000]))
    assert ok.all()
    lam = np.array([0.0, 0.25, 0.5, 1.0])
    np.testing.assert_allclose(qv[:, 0], ((1 - lam) ** 2 + lam**2) * TICK_M**2 / 12, rtol=1e-12)


def test_motion_covariance_matches_monte_carlo() -> None:
    # 12 mm and 18 mm rolled: an arc; sample the wheel distances and compare the spread of
    # the resulting motions, in local coordinates, with the model (5 % on 20,000 samples).
    ds = np.array([[0.012, 0.018]])
    var = np.array([[(0.4e-3) ** 2, (0.6e-3) ** 2]])
    lat = np.array([(0.05e-3) ** 2])
    motion, cov = wheel_motion_covariance(ds, var, lat, WHEELS.wheelbase_m)
    rng = np.random.default_rng(0)
    n = 20_000
    d = ds + rng.normal(size=(n, 2)) * np.sqrt(var)
    samples = kinematics.arc_motion(d[:, 0], d[:, 1], WHEELS.wheelbase_m)
    local = se2.logmap(se2.between(np.repeat(motion, n, axis=0), samples))
    emp = np.cov(local.T)
    model = cov[0].copy()
    model[1, 1] -= lat[0]  # the skid allowance is not in the samples
    for i, j in [(0, 0), (2, 2), (0, 2)]:
        assert emp[i, j] == pytest.approx(model[i, j], rel=0.05)
    assert emp[1, 1] == pytest.approx(model[1, 1], rel=0.05, abs=1e-12)


def test_ticks_with_wraparound_streamed_in_chunks() -> None:
    bits = WHEELS.counter_bits
    span = 1 << bits
    true = np.cumsum(np.full(3000, 37))  # passes the 16-bit range
    raw = true % span
    t = (np.arange(3000) * 0.01 * 1e9).astype(np.int64)
    whole = WheelOdometry(WHEELS)
    whole.add_ticks(t, raw, raw)
    chunked = WheelOdometry(WHEELS)
    for a in range(0, 3000, 700):
        chunked.add_ticks(t[a : a + 700], raw[a : a + 700], raw[a : a + 700])
    expect = (true - true[0]) * 2 * math.pi / WHEELS.ticks_per_rev
    np.testing.assert_allclose(whole.samples.left_rad, expect)
    np.testing.assert_allclose(chunked.samples.left_rad, expect)
    s = WheelAngles.from_ticks(t, raw, raw, wheels=WHEELS)
    np.testing.assert_allclose(s.right_rad, expect)


def test_bad_samples_are_skipped_and_counted() -> None:
    t = np.array([0, 10, 20, 15, 30, 40], dtype=np.int64) * 1_000_000
    left = np.array([0.0, np.nan, 0.2, 0.15, 0.3, 0.4])
    odo = WheelOdometry(WHEELS)
    odo.add_samples(t, left, left)
    assert list(odo.samples.stamps_ns) == [0, 20_000_000, 30_000_000, 40_000_000]
    assert odo.problems.counts == {"wheel sample not finite": 1, "wheel sample out of order": 1}
    assert any("wheel sample 3" in m for m in odo.problems.examples)
    # a later chunk must start after the last kept reading
    odo.add_samples(np.array([35_000_000, 50_000_000]), np.zeros(2), np.zeros(2))
    assert odo.problems.counts["wheel sample out of order"] == 2
    with pytest.raises(InputError, match="same length"):
        odo.add_samples(np.array([60_000_000]), np.zeros(2), np.zeros(1))
    with pytest.raises(InputError, match="integer"):
        odo.add_samples(np.array([0.5]), np.zeros(1), np.zeros(1))


def test_steps_without_wheel_data() -> None:
    # readings at 0-1 s and 2-3 s: a step inside the 1 s gap, or past the end, has no data
    t = np.concatenate([np.arange(0, 1.0, 0.02), np.arange(2.0, 3.0, 0.02)])
    odo = _odometry(t, t, t)
    s = (np.array([0.5, 1.5, 2.5, 3.5]) * 1e9).astype(np.int64)
    steps = odo.steps(s, s + 40_000_000)
    assert list(steps.has_data) == [True, False, True, False]
    assert np.isnan(steps.motion[1]).all() and np.isfinite(steps.cov[0]).all()
    with pytest.raises(InputError, match="max_gap_s"):
        WheelNoise(max_gap_s=0.0)
    with pytest.raises(InputError, match="lateral_var_floor_m2"):
        WheelNoise(lateral_var_floor_m2=0.0)


def _turn_then_drive(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Wheel angles (rad) of a spot turn of 90 degrees in the first second, then a straight
    drive at 0.2 m/s: a path no single arc through its ends follows."""
    b, r = WHEELS.wheelbase_m, WHEELS.radius_left_m
    turn = np.clip(t, 0.0, 1.0) * (math.pi / 2) * b / 2  # each wheel's rolled distance
    drive = 0.2 * np.clip(t - 1.0, 0.0, None)
    return (-turn + drive) / r, (turn + drive) * WHEELS.radius_left_m / WHEELS.radius_right_m / r


def test_a_long_step_integrates_the_wheels_at_their_own_rate() -> None:
    # A 5 s step (a camera drop-out) over a turn then a straight, encoders at 50 Hz: the
    # motion is the composition of the 250 encoder intervals' arcs, which the readings
    # (constant wheel speeds between them) drive exactly; one arc over the whole step would
    # end about 0.3 m away.
    t = np.arange(0.0, 6.0, 0.02)
    left, right = _turn_then_drive(t)
    odo = _odometry(t, left, right)
    a, b = np.array([30_000_000]), np.array([5_030_000_000])
    step = odo.steps(a, b)
    assert step.has_data.all()
    # the true path: dense integration of the same piecewise-constant wheel speeds
    fine = np.linspace(0.03, 5.03, 500_001)
    fl, fr = np.interp(fine, t, left), np.interp(fine, t, right)
    d = np.diff(np.stack([fl, fr], axis=1), axis=0) * [WHEELS.radius_left_m, WHEELS.radius_right_m]
    truth = se2.accumulate(np.zeros(3), kinematics.arc_motion(d[:, 0], d[:, 1], WHEELS.wheelbase_m))
    np.testing.assert_allclose(step.motion[0], truth[-1], atol=1e-9)
    one_arc = kinematics.arc_motion(step.ds_m[:, 0], step.ds_m[:, 1], WHEELS.wheelbase_m)
    assert np.hypot(*(one_arc[0, :2] - truth[-1, :2])) > 0.2


def test_covariance_of_a_long_step_matches_monte_carlo() -> None:
    # One 1.5 s step over the turn and into the straight (75 encoder intervals): perturb
    # every interval's wheel distances by the noise model (distance variance per interval,
    # the quantisation of the two end stamps on the first and last) and compose; the
    # spread in local coordinates must match the propagated covariance (5 % on 20,000).
    t = np.arange(0.0, 3.0, 0.02)
    left, right = _turn_then_drive(t)
    k = 1e-5  # m^2 per m: large, so that the Monte Carlo is far above rounding
    odo = _odometry(t, left, right, distance_var_m2_per_m=k)
    a, b = 310_000_000, 1_810_000_000
    step = odo.steps(np.array([a]), np.array([b]))
    inside = t[(t > a * 1e-9) & (t < b * 1e-9)]
    pts = np.concatenate([[a * 1e-9], inside, [b * 1e-9]])
    r = np.array([WHEELS.radius_left_m, WHEELS.radius_right_m])
    ds = np.diff(np.stack([np.interp(pts, t, left), np.interp(pts, t, right)], 1), axis=0) * r
    var = k * np.abs(ds)
    var[0] += step.quant_var_start_m2[0]
    var[-1] += step.quant_var_end_m2[0]
    rng = np.random.default_rng(1)
    n = 20_000
    noisy = ds[None] + rng.normal(size=(n, *ds.shape)) * np.sqrt(var)[None]
    arcs = kinematics.arc_motion(noisy[..., 0], noisy[..., 1], WHEELS.wheelbase_m)
    ends = np.repeat(np.zeros((1, 3)), n, axis=0)
    for p in range(ds.shape[0]):
        ends = se2.compose(ends, arcs[:, p])
    local = se2.logmap(se2.between(np.repeat(step.motion, n, axis=0), ends))
    emp = np.cov(local.T)
    model = step.cov[0].copy()
    model[1, 1] -= step.lateral_var_m2[0]  # the skid allowance is not in the samples
    for i, j in [(0, 0), (1, 1), (2, 2), (0, 1), (1, 2)]:
        scale = math.sqrt(model[i, i] * model[j, j])
        assert abs(emp[i, j] - model[i, j]) < 0.05 * scale, (i, j, emp[i, j], model[i, j])
