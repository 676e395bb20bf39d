"""Wheel odometry: interpolation to exteroceptive stamps, the noise model, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibration import kinematics, se2
from calibration.errors import InputError
from calibration.rig import default_rig
from fusion.wheels import WheelNoise, WheelOdometry, WheelSamples, wheel_motion_covariance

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
    s = WheelSamples.from_ticks(t, raw, raw, wheels=WHEELS)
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
