"""The smoother: iSAM2 against batch Levenberg-Marquardt, fixed-lag against full, long
chains, factor replacement, bad input."""

from __future__ import annotations

from functools import lru_cache

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from calibration import se2
from calibration.errors import InputError
from fusion.smoother import Smoother, SmootherError
from fusion.synthetic import LabelledRun, generate_run
from fusion.wheels import WheelOdometry, WheelSteps


@lru_cache(maxsize=2)
def _run(seconds: float = 16.0) -> tuple[LabelledRun, WheelSteps]:
    run = generate_run(duration_s=seconds, seed=5, slip=False)
    odo = WheelOdometry(run.wheels)
    odo.add_samples(run.samples.stamps_ns, run.samples.left_rad, run.samples.right_rad)
    return run, odo.steps(run.steps.stamp_ns_start, run.steps.stamp_ns_end)


def _fill(sm: Smoother, run: LabelledRun, wheel: WheelSteps) -> None:
    st = run.steps
    sm.start(int(st.stamp_ns_start[0]))
    for k in range(len(st)):
        sm.add_step(
            int(st.stamp_ns_end[k]),
            ext_motion=st.motion[k] if st.valid[k] else None,
            ext_cov=st.cov[k] if st.valid[k] else None,
            wheel_motion=wheel.motion[k],
            wheel_cov=wheel.cov[k],
        )


def test_isam2_agrees_with_batch_levenberg_marquardt() -> None:
    # GTSAM's own oracle: ISAM2 estimate and marginalCovariance against LM and Marginals on
    # the same graph, here with absolute factors (surveyed end pose, a mid-run prior).
    run, wheel = _run()
    sm = Smoother(mode="full")
    _fill(sm, run, wheel)
    n = sm.n_poses
    survey = se2.between(run.truth_poses[0], run.truth_poses[-1])
    sm.add_surveyed_end_pose(survey, np.diag([1e-3, 1e-3, np.radians(0.25)]) ** 2)
    sm.add_pose_prior(n // 2, run.truth_poses[n // 2], np.diag([2e-3, 2e-3, 1e-3]) ** 2)
    sm.refine(5)
    batch = sm.solve_batch()
    inc = sm.trajectory()
    # poses: within 10 nm and 10 nrad (the steps' noise is um and 10 urad)
    np.testing.assert_allclose(inc.poses[:, :2], batch.trajectory.poses[:, :2], atol=1e-8)
    np.testing.assert_allclose(inc.poses[:, 2], batch.trajectory.poses[:, 2], atol=1e-8)
    # marginals: iSAM2's own against gtsam.Marginals of the LM solution, 1e-6 relative
    graph = gtsam.NonlinearFactorGraph()
    for i in range(sm._graph.size()):
        if sm._graph.at(i) is not None:
            graph.add(sm._graph.at(i))
    values = gtsam.Values()
    for i in range(n):
        values.insert(X(i), gtsam.Pose2(*batch.trajectory.poses[i]))
    oracle = gtsam.Marginals(graph, values)
    for i in [1, n // 4, n // 2 + 1, 3 * n // 4, n - 1]:
        ref = oracle.marginalCovariance(X(i))
        got = sm.marginal_covariance(i)
        np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-6 * np.abs(ref).max())
        np.testing.assert_allclose(
            batch.trajectory.cov[i], ref, rtol=1e-6, atol=1e-6 * np.abs(ref).max()
        )
    # the survey pulls the end: its error is within a few sigma of the survey's
    end = se2.between(inc.poses[0], inc.poses[-1])
    assert np.hypot(*(end[:2] - survey[:2])) < 3e-3


def test_fixed_lag_records_the_smoothed_chain() -> None:
    # On a chain of relative factors the filtering marginal is the smoothed one, so the
    # fixed-lag trajectory equals the full graph's (to relinearisation noise).
    run, wheel = _run()
    full, lag = Smoother(mode="full"), Smoother(mode="fixed_lag", lag_s=1.0)
    _fill(full, run, wheel)
    _fill(lag, run, wheel)
    a, b = full.trajectory(), lag.trajectory()
    np.testing.assert_allclose(b.poses, a.poses, atol=1e-9)
    scale = np.abs(a.cov).max(axis=(1, 2))[:, None, None]
    np.testing.assert_allclose(b.cov, a.cov, atol=1e-6 * scale.max())
    assert np.all(np.abs(b.cov - a.cov) <= 1e-5 * scale + 1e-18)


def _straight_chain(sm: Smoother, n: int) -> None:
    # visiodometry-grade steps on a straight line: 12 mm, 3 um and 1e-5 rad per step
    cov = np.diag([3e-6, 3e-6, 1e-5]) ** 2
    rng = np.random.default_rng(0)
    sm.start(0)
    for k in range(n):
        m = np.array([0.012, 0.0, 0.0]) + rng.normal(size=3) * np.sqrt(np.diag(cov))
        sm.add_step((k + 1) * 40_000_000, ext_motion=m, ext_cov=cov)


def test_cholesky_fails_on_a_long_chain_and_qr_does_not() -> None:
    # The failure the issue describes, measured: indeterminant system near pose 5,000.
    with pytest.raises(SmootherError, match="factorization='QR'"):
        _straight_chain(Smoother(mode="fixed_lag", lag_s=2.0, factorization="CHOLESKY"), 5200)
    sm = Smoother(mode="fixed_lag", lag_s=2.0)
    _straight_chain(sm, 5200)
    assert sm.estimate()[0] == pytest.approx(5200 * 0.012, abs=1e-3)


def test_replacing_a_wheel_factor_moves_the_estimate() -> None:
    # Two wheel-only steps; a wrong wheel factor replaced by a weak one lets a later prior win.
    sm = Smoother(mode="full")
    sm.start(0)
    cov = np.diag([1e-3, 1e-3, 1e-3]) ** 2
    sm.add_step(10, wheel_motion=[0.1, 0.0, 0.0], wheel_cov=cov)
    assert sm.estimate()[0] == pytest.approx(0.1, abs=1e-9)
    assert sm.replace_wheel_factor(0, [0.1, 0.0, 0.0], cov * 1e6)
    sm.add_pose_prior(1, [0.2, 0.0, 0.0], cov)
    sm.refine(3)
    assert sm.estimate()[0] == pytest.approx(0.2, abs=1e-5)
    assert not sm.replace_wheel_factor(5, [0, 0, 0], cov)


def test_bad_input_to_the_smoother() -> None:
    sm = Smoother(mode="fixed_lag")
    with pytest.raises(InputError, match="start"):
        sm.add_step(10, wheel_motion=[0, 0, 0], wheel_cov=np.eye(3))
    sm.start(100)
    with pytest.raises(InputError, match="not after"):
        sm.add_step(100, wheel_motion=[0, 0, 0], wheel_cov=np.eye(3))
    with pytest.raises(InputError, match="neither"):
        sm.add_step(200)
    with pytest.raises(InputError, match="step 0 covariance: covariance has NaN"):
        sm.add_step(200, ext_motion=[0, 0, 0], ext_cov=np.full((3, 3), np.nan))
    with pytest.raises(InputError, match="not symmetric positive definite"):
        sm.add_step(200, ext_motion=[0, 0, 0], ext_cov=np.diag([1.0, -1.0, 1.0]))
    with pytest.raises(InputError, match="mode='full'"):
        sm.add_return_to_start(np.eye(3))
    with pytest.raises(InputError, match="mode"):
        Smoother(mode="sliding")
    with pytest.raises(InputError, match="factorization"):
        Smoother(factorization="LU")


def test_return_to_start_closes_a_loop() -> None:
    # a 1 m square driven with slightly wrong heading steps: the loop does not close until
    # the return-to-start constraint is added; iSAM2 and LM then agree
    legs = []
    for _ in range(4):
        legs += [[0.01, 0.0, 0.0]] * 100 + [[0.0, 0.0, np.pi / 2 / 10 * 1.01]] * 10
    steps = np.array(legs)
    cov = np.diag([1e-4, 1e-4, 1e-3]) ** 2
    sm = Smoother(mode="full")
    sm.start(0)
    for k, m in enumerate(steps):
        sm.add_step((k + 1) * 40_000_000, ext_motion=m, ext_cov=cov)
    gap = np.hypot(*sm.estimate()[:2])
    assert gap > 0.02
    sm.add_return_to_start(np.diag([1e-4, 1e-4, 1e-4]) ** 2)
    sm.refine(5)
    end = sm.estimate()
    assert np.hypot(*end[:2]) < 1e-3 and abs(se2.wrap_angle(end[2])) < 1e-3
    batch = sm.solve_batch()
    np.testing.assert_allclose(
        sm.trajectory().poses[:, :2], batch.trajectory.poses[:, :2], atol=1e-8
    )
