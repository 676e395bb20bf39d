"""Slip detection: definitions on exact motions, the issue's targets on generated labelled
runs, streaming against batch, bad input."""

from __future__ import annotations

from dataclasses import replace
from functools import lru_cache

import numpy as np
import pytest

from tests.fusion.synthetic import LabelledRun, generate_run
from visiodometry.core import kinematics
from visiodometry.core.errors import InputError
from visiodometry.core.rig import default_rig
from visiodometry.fusion.metrics import SlipScores, slip_scores
from visiodometry.fusion.slip import (
    SlipConfig,
    SlipDetector,
    SlipResult,
    contact_jacobian,
    detect_slip,
    measure,
)
from visiodometry.fusion.steps import MotionSteps
from visiodometry.fusion.wheels import WheelOdometry, WheelSteps

WHEELS = default_rig().wheels
B = WHEELS.wheelbase_m


def _wheel_steps(run: LabelledRun) -> WheelSteps:
    odo = WheelOdometry(run.wheels)
    odo.add_samples(run.samples.stamps_ns, run.samples.left_rad, run.samples.right_rad)
    return odo.steps(run.steps.stamp_ns_start, run.steps.stamp_ns_end)


@lru_cache(maxsize=8)
def _detect(seed: int, seconds: float, slip: bool) -> tuple[LabelledRun, SlipResult]:
    run = generate_run(duration_s=seconds, seed=seed, slip=slip)
    return run, detect_slip(run.steps, _wheel_steps(run), run.wheels.wheelbase_m)


def test_slip_and_skid_definitions_on_exact_motions() -> None:
    # a wheel step with the right wheel rolling 2 mm more than the arc, and an exteroceptive
    # step with 1 mm of sideways skid: slip is exactly encoder minus ground, skid is lateral
    n = 4
    dl, dr = np.full(n, 0.010), np.full(n, 0.012)
    arc = kinematics.arc_motion(dl, dr, B)
    cov = np.repeat((np.diag([3e-6, 3e-6, 1e-5]) ** 2)[None], n, axis=0)
    t = np.arange(n + 1, dtype=np.int64) * 40_000_000
    odo = WheelOdometry(WHEELS)
    odo.add_samples(
        t,
        np.cumsum(np.r_[0, dl]) / WHEELS.radius_left_m,
        np.cumsum(np.r_[0, dr + 0.002]) / WHEELS.radius_right_m,
    )
    wheel = odo.steps(t[:-1], t[1:])
    from visiodometry.core import se2

    skid = se2.expmap(np.array([0.0, 0.001, 0.0]))
    ext = MotionSteps(
        t[:-1], t[1:], se2.compose(arc, np.repeat(skid[None], n, 0)), cov, np.ones(n, bool)
    )
    m = measure(ext, wheel, B)
    assert m.usable.all()
    # the skid displaces the arc's end: contact distances follow the exact inverse
    gl, gr, lat = kinematics.contact_distances(ext.motion, B)
    np.testing.assert_allclose(m.slip_m[:, 0], dl - gl, atol=1e-12)
    np.testing.assert_allclose(m.slip_m[:, 1], dr + 0.002 - gr, atol=1e-12)
    np.testing.assert_allclose(m.skid_m, lat, atol=1e-12)
    assert abs(m.skid_m[0]) == pytest.approx(0.001, rel=0.01)
    # 2 mm against ~0.4 mm of quantisation, 1 mm against a ~0.06 mm skid allowance
    assert (m.d2 > 100).all() and (m.p_value < 1e-6).all()


def test_contact_jacobian_is_first_order_exact() -> None:
    # at small motions the contact distances are (dx - b/2 dtheta, dx + b/2 dtheta, dy)
    J = contact_jacobian(np.zeros((1, 3)), B)[0]
    np.testing.assert_allclose(J, [[1, 0, -B / 2], [1, 0, B / 2], [0, 1, 0]], atol=1e-8)
    m = np.array([[0.02, 0.001, 0.03]])
    J = contact_jacobian(m, B)[0]
    d = np.array([1e-5, -2e-5, 3e-5])
    from visiodometry.core import se2

    moved = np.array(kinematics.contact_distances(se2.compose(m, se2.expmap(d[None])), B)).ravel()
    base = np.array(kinematics.contact_distances(m, B)).ravel()
    np.testing.assert_allclose(moved - base, J @ d, atol=1e-12)


def _pooled(seeds: range, seconds: float) -> SlipScores:
    # runs share their start stamp: shift each onto its own stretch of time before pooling
    intervals, events = [], []
    slip_free = 0.0
    for i, seed in enumerate(seeds):
        run, res = _detect(seed, seconds, True)
        dt = i * 10**13
        intervals.extend(
            replace(
                iv,
                start_ns=iv.start_ns + dt,
                end_ns=iv.end_ns + dt,
                detected_ns=iv.detected_ns + dt,
            )
            for iv in res.intervals
        )
        events.extend(
            replace(e, start_ns=e.start_ns + dt, end_ns=e.end_ns + dt) for e in run.events
        )
        slip_free += run.slip_free_duration_s
    return slip_scores(intervals, events, slip_free_s=slip_free)


def test_detection_targets_on_labelled_runs() -> None:
    # issue 4 §3: precision and recall >= 0.95 for events with slip ratio >= 5 % lasting
    # >= 0.2 s, right wheel and kind for >= 95 %, reported onset within 0.2 s
    s = _pooled(range(4), 300.0)
    assert s.n_eligible >= 70
    assert s.precision >= 0.95 and s.recall >= 0.95, s
    assert s.attribution >= 0.95, s
    assert s.onset_error_max_s <= 0.2, s
    # the detector's own (causal) decision comes within 0.2 s of onset for >= 95 % of the
    # events; the rest are small slips at low speed, where 0.2 s of slip is under a tick
    assert s.latency_within_tolerance >= 0.95, s


def test_false_alarms_in_slip_free_driving() -> None:
    # at most one per 10 minutes: 20 minutes of slip-free driving, with 0.1 % radius errors
    run, res = _detect(11, 1200.0, False)
    assert len(res.intervals) <= 2, res.intervals
    assert run.events == ()


def test_intervals_report_wheels_kinds_ratios_and_loss() -> None:
    run, res = _detect(0, 300.0, True)
    for iv in res.intervals:
        assert iv.kind in ("spin", "slide", "lateral")
        assert (
            iv.first_step <= iv.last_step
            and iv.start_ns < iv.end_ns <= iv.detected_ns + 2_000_000_000
        )
        if iv.kind == "spin":
            assert iv.mean_ratio > 0
        if iv.kind == "slide":
            assert iv.mean_ratio < 0
        # matched labels: mean ratio within 0.03 of the injected one, loss consistent
        for ev in run.events:
            if ev.start_ns <= iv.end_ns and iv.start_ns <= ev.end_ns:
                assert iv.mean_ratio == pytest.approx(ev.slip_ratio, abs=0.03)
        assert iv.displacement_lost_m >= 0


def test_streaming_in_blocks_equals_batch() -> None:
    run, res = _detect(2, 60.0, True)
    wheel = _wheel_steps(run)
    meas = measure(run.steps, wheel, B)
    det = SlipDetector()
    rng = np.random.default_rng(1)
    a = 0
    from visiodometry.fusion.slip import SlipMeasurements

    while a < len(meas):
        b = min(len(meas), a + int(rng.integers(1, 200)))
        part = SlipMeasurements(*(getattr(meas, f)[a:b] for f in meas.__dataclass_fields__))
        det.add(part)
        a = b
    det.finish()
    got = det.intervals()
    assert len(got) == len(res.intervals) > 0
    for x, y in zip(got, res.intervals):
        assert (x.first_step, x.last_step, x.wheels, x.kind, x.detected_ns) == (
            y.first_step,
            y.last_step,
            y.wheels,
            y.kind,
            y.detected_ns,
        )
        assert x.mean_ratio == pytest.approx(y.mean_ratio, abs=1e-12)


def test_vectorised_window_search_equals_the_step_by_step_one(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The detector finds every window's first step with one search per block; with stamps
    # out of order it searches window by window instead. On ordered stamps both must give
    # the very same statistics (same arithmetic), so force the second and compare.
    import visiodometry.fusion.slip as slip_module

    run, res = _detect(2, 60.0, True)
    monkeypatch.setattr(slip_module, "window_starts", lambda *args: None)
    slow = detect_slip(run.steps, _wheel_steps(run), B)
    assert len(res.intervals) > 0
    assert slow.intervals == res.intervals
    for key in ("z2_left", "z2_right", "z2_lateral", "slip_left_m", "slip_right_m"):
        np.testing.assert_array_equal(slow.table[key], res.table[key])


def test_small_sustained_slip_needs_the_long_windows() -> None:
    # 6 % slip over 1.2 s at low speed: invisible step by step under 1.2 mm ticks, found
    # once accumulated; with only the one-step window it is missed
    run = generate_run(
        duration_s=120,
        seed=3,
        ratio_range=(0.05, 0.06),
        duration_range_s=(1.0, 1.5),
        kinds=("spin", "slide"),
    )
    wheel = _wheel_steps(run)
    full = detect_slip(run.steps, wheel, B)
    short = detect_slip(run.steps, wheel, B, config=SlipConfig(scales_s=(0.04,)))
    sf = run.slip_free_duration_s
    rec_full = slip_scores(full.intervals, run.events, slip_free_s=sf).recall
    rec_short = slip_scores(short.intervals, run.events, slip_free_s=sf).recall
    assert rec_full >= 0.95 and rec_short < 0.5, (rec_full, rec_short)


def test_bad_input_to_the_detector() -> None:
    run, _ = _detect(2, 60.0, True)
    wheel = _wheel_steps(run)
    with pytest.raises(InputError, match="exteroceptive steps but"):
        measure(run.steps.slice(0, 10), wheel, B)
    bad_cov = run.steps.cov.copy()
    bad_cov[5] = np.diag([1.0, -1.0, 1.0])
    bad_cov[6, 0, 0] = np.nan
    motion = run.steps.motion.copy()
    motion[7, 2] = np.inf
    st = MotionSteps(
        run.steps.stamp_ns_start, run.steps.stamp_ns_end, motion, bad_cov, run.steps.valid
    )
    m = measure(st, wheel, B)
    assert not m.usable[5:8].any() and np.isnan(m.d2[5:8]).all()
    with pytest.raises(InputError, match="alpha_off"):
        SlipConfig(alpha_on=0.1, alpha_off=0.01)
    with pytest.raises(InputError, match="scales_s"):
        SlipConfig(scales_s=())


def test_noise_level_adapts_to_a_noisier_robot() -> None:
    # the robot's rolling noise is twice (in sigma) what the model says, with 0.3 % radius
    # errors: re-estimating the noise level keeps false alarms at about one per 10 minutes
    from visiodometry.fusion.wheels import WheelNoise

    run = generate_run(
        duration_s=1200,
        seed=99,
        slip=False,
        noise=WheelNoise(distance_var_m2_per_m=1e-6),
        radius_error=3e-3,
    )
    wheel = _wheel_steps(run)
    adaptive = detect_slip(run.steps, wheel, B)
    fixed = detect_slip(run.steps, wheel, B, config=SlipConfig(noise_memory_steps=0))
    assert len(adaptive.intervals) <= 2 < len(fixed.intervals), (
        len(adaptive.intervals),
        len(fixed.intervals),
    )
