"""The smoother: iSAM2 against batch Levenberg-Marquardt, fixed-lag against full, blocks
against single steps, recorded covariances against iSAM2's marginals, long chains, factor
replacement, bad input."""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from tests.fusion.synthetic import LabelledRun, generate_run
from visiodometry.core import se2
from visiodometry.core.errors import InputError
from visiodometry.fusion.smoother import Smoother, SmootherError, local_jacobian
from visiodometry.fusion.wheels import WheelOdometry, WheelSteps


def _add_one(
    sm: Smoother,
    stamp_ns_end: int,
    *,
    ext_motion: Any = None,
    ext_cov: Any = None,
    wheel_motion: Any = None,
    wheel_cov: Any = None,
) -> int:
    """One step through ``add_steps`` (a block of one: one iSAM2 update for one pose)."""
    unused_motion, unused_cov = np.zeros(3), np.eye(3)
    return sm.add_steps(
        np.array([stamp_ns_end], dtype=np.int64),
        ext_motion=[unused_motion if ext_motion is None else ext_motion],
        ext_cov=[unused_cov if ext_cov is None else ext_cov],
        ext_valid=[ext_motion is not None],
        wheel_motion=[unused_motion if wheel_motion is None else wheel_motion],
        wheel_cov=[unused_cov if wheel_cov is None else wheel_cov],
        wheel_valid=[wheel_motion is not None],
    )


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
        _add_one(
            sm,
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
    assert sm._full is not None
    for i in range(sm._full.graph.size()):
        if sm._full.graph.at(i) is not None:
            graph.add(sm._full.graph.at(i))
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
        _add_one(sm, (k + 1) * 40_000_000, ext_motion=m, ext_cov=cov)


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
    _add_one(sm, 10, wheel_motion=[0.1, 0.0, 0.0], wheel_cov=cov)
    assert sm.estimate()[0] == pytest.approx(0.1, abs=1e-9)
    assert sm.replace_wheel_factor(0, [0.1, 0.0, 0.0], cov * 1e6)
    sm.add_pose_prior(1, [0.2, 0.0, 0.0], cov)
    sm.refine(3)
    assert sm.estimate()[0] == pytest.approx(0.2, abs=1e-5)
    assert not sm.replace_wheel_factor(5, [0, 0, 0], cov)


def test_bad_input_to_the_smoother() -> None:
    sm = Smoother(mode="fixed_lag")
    with pytest.raises(InputError, match="start"):
        _add_one(sm, 10, wheel_motion=[0, 0, 0], wheel_cov=np.eye(3))
    sm.start(100)
    with pytest.raises(InputError, match="not after"):
        _add_one(sm, 100, wheel_motion=[0, 0, 0], wheel_cov=np.eye(3))
    with pytest.raises(InputError, match="neither"):
        _add_one(sm, 200)
    with pytest.raises(InputError, match="step 0 covariance: covariance has NaN"):
        _add_one(sm, 200, ext_motion=[0, 0, 0], ext_cov=np.full((3, 3), np.nan))
    with pytest.raises(InputError, match="not symmetric positive definite"):
        _add_one(sm, 200, ext_motion=[0, 0, 0], ext_cov=np.diag([1.0, -1.0, 1.0]))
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
        _add_one(sm, (k + 1) * 40_000_000, ext_motion=m, ext_cov=cov)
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


def _fill_blocks(sm: Smoother, run: LabelledRun, wheel: WheelSteps, block: int) -> None:
    st = run.steps
    sm.start(int(st.stamp_ns_start[0]))
    for a in range(0, len(st), block):
        b = min(len(st), a + block)
        sm.add_steps(
            st.stamp_ns_end[a:b],
            ext_motion=st.motion[a:b],
            ext_cov=st.cov[a:b],
            ext_valid=st.valid[a:b],
            wheel_motion=wheel.motion[a:b],
            wheel_cov=wheel.cov[a:b],
            wheel_valid=np.ones(b - a, dtype=bool),
        )


@pytest.mark.parametrize("mode", ["fixed_lag", "full"])
def test_blocks_of_steps_equal_blocks_of_one_step(mode: str) -> None:
    # add_steps makes one iSAM2 update per stretch (at most 0.95 lag_s: 23 steps here, so a
    # block of 37 is two) where blocks of one step make one per pose: the same chain, to iSAM2's
    # relinearisation noise (steps of um and 10 urad; measured 4e-10 m and 1e-9 relative)
    run, wheel = _run()
    one, blocks = Smoother(mode=mode, lag_s=1.0), Smoother(mode=mode, lag_s=1.0)
    _fill(one, run, wheel)
    _fill_blocks(blocks, run, wheel, 37)
    a, b = one.trajectory(), blocks.trajectory()
    np.testing.assert_array_equal(a.stamps_ns, b.stamps_ns)
    np.testing.assert_allclose(b.poses, a.poses, atol=1e-8)
    scale = np.abs(a.cov).max(axis=(1, 2))[:, None, None]
    assert np.all(np.abs(b.cov - a.cov) <= 1e-7 * scale)


@pytest.mark.parametrize(("kernel", "rtol"), [(None, 1e-7), (("huber", 2.0), 1e-5)])
def test_blocks_with_a_long_gap_and_robust_wheels(
    kernel: tuple[str, float] | None, rtol: float
) -> None:
    # A step longer than the window (2.5 s of a 1 s lag, e.g. a gap bridged by the wheels)
    # is a stretch of its own, recorded before the next update marginalises its start;
    # robust wheel factors (whose weights depend on the residuals) have their covariances
    # read from iSAM2 pose by pose. Both as step by step, to relinearisation noise
    # (measured 2e-10 m; covariances 5e-9 relative, 8e-7 with the kernel, whose weights
    # move with the linearisation points).
    run, wheel = _run()
    st = run.steps
    end = st.stamp_ns_end.copy()
    end[60:] += 2_500_000_000  # step 60 lasts 2.54 s
    wm = wheel.motion.copy()
    wm[100:110] += [0.001, 0.0, 0.005]  # the kernel has residuals to act on
    one = Smoother(mode="fixed_lag", lag_s=1.0, wheel_kernel=kernel)
    blocks = Smoother(mode="fixed_lag", lag_s=1.0, wheel_kernel=kernel)
    for sm in (one, blocks):
        sm.start(int(st.stamp_ns_start[0]))
    for k in range(len(st)):
        _add_one(
            one,
            int(end[k]),
            ext_motion=st.motion[k] if st.valid[k] else None,
            ext_cov=st.cov[k] if st.valid[k] else None,
            wheel_motion=wm[k],
            wheel_cov=wheel.cov[k],
        )
    for a in range(0, len(st), 50):
        b = min(len(st), a + 50)
        blocks.add_steps(
            end[a:b],
            ext_motion=st.motion[a:b],
            ext_cov=st.cov[a:b],
            ext_valid=st.valid[a:b],
            wheel_motion=wm[a:b],
            wheel_cov=wheel.cov[a:b],
            wheel_valid=np.ones(b - a, dtype=bool),
        )
    x, y = one.trajectory(), blocks.trajectory()
    np.testing.assert_allclose(y.poses, x.poses, atol=1e-8)
    scale = np.abs(x.cov).max(axis=(1, 2))[:, None, None]
    assert np.all(np.abs(y.cov - x.cov) <= rtol * scale)


def test_recorded_covariances_are_isam2_marginals() -> None:
    # The covariances of a block's poses come from propagating the previous pose's marginal
    # through the steps' factors (chain_covariances); compare with iSAM2's own marginals of
    # every pose still in the window, on a chain with correlated covariances (tiny ones,
    # which GTSAM's "smart" Gaussian.Covariance would have made diagonal), with wheel
    # factors as precise as the exteroceptive ones but 2 mm and 10 mrad off (so that the
    # factors' Jacobians are not the identity) and replaced factors. Central differences in
    # the Jacobians limit the agreement to about 1e-10 relative.
    run, wheel = _run()
    st = run.steps
    wm, wc = wheel.motion.copy(), wheel.cov.copy()
    wm[150:170] += [0.002, 0.0, 0.01]
    wc[150:170] = st.cov[150:170]
    sm = Smoother(mode="fixed_lag", lag_s=3.0)
    sm.start(int(st.stamp_ns_start[0]))
    for a in range(0, 200, 64):
        b = min(200, a + 64)
        sm.add_steps(
            st.stamp_ns_end[a:b],
            ext_motion=st.motion[a:b],
            ext_cov=st.cov[a:b],
            ext_valid=st.valid[a:b],
            wheel_motion=wm[a:b],
            wheel_cov=wc[a:b],
            wheel_valid=np.ones(b - a, dtype=bool),
        )
        if a == 128:
            done = sm.replace_wheel_factors([160, 170], wm[[160, 170]], wheel.cov[[160, 170]] * 1e4)
            assert done.all() and sm.replaced == 2
    assert np.abs(st.cov[:, 1, 2]).max() > 0  # correlated, yet below GTSAM's 1e-9
    for i in range(sm._oldest_kept + 1, sm.n_poses):
        ref = np.asarray(sm._lag.marginalCovariance(X(i)))
        got = sm.trajectory().cov[i]
        assert np.abs(got - ref).max() <= 1e-8 * np.abs(ref).max(), i


def test_local_jacobian_is_gtsams() -> None:
    # GTSAM's BetweenFactorPose2 Jacobian in the second pose is d Log(E Exp(d)) / dd at the
    # factor's error E, not the identity: check against its own linearisation
    x1, x2 = gtsam.Pose2(0.1, 0.2, 0.3), gtsam.Pose2(0.113, 0.21, 0.31)
    z = gtsam.Pose2(0.012, 0.0, 0.02)
    f = gtsam.BetweenFactorPose2(X(0), X(1), z, gtsam.noiseModel.Unit.Create(3))
    v = gtsam.Values()
    v.insert(X(0), x1)
    v.insert(X(1), x2)
    A, _ = f.linearize(v).jacobian()
    E = se2.between([0.012, 0.0, 0.02], se2.between([0.1, 0.2, 0.3], [0.113, 0.21, 0.31]))
    J = local_jacobian(E[None])[0]
    np.testing.assert_allclose(J, A[:, 3:], atol=1e-9)
    assert np.abs(J - np.eye(3)).max() > 1e-3


def test_bad_input_to_add_steps() -> None:
    sm = Smoother(mode="fixed_lag")
    sm.start(0)
    z3, eye = np.zeros((2, 3)), np.tile(np.eye(3), (2, 1, 1))
    ok = np.ones(2, dtype=bool)
    args: dict[str, Any] = dict(
        ext_motion=z3, ext_cov=eye, ext_valid=ok, wheel_motion=z3, wheel_cov=eye, wheel_valid=ok
    )
    with pytest.raises(InputError, match="integer array"):
        sm.add_steps([1.5, 2.5], **args)
    with pytest.raises(InputError, match="2 steps need"):
        sm.add_steps([10, 20], **{**args, "ext_motion": np.zeros((3, 3))})
    with pytest.raises(InputError, match="step 1 ends at 10 ns, not after"):
        sm.add_steps([10, 10], **args)
    with pytest.raises(InputError, match="step 1: neither"):
        sm.add_steps([10, 20], **{**args, "ext_valid": [True, False], "wheel_valid": [True, False]})
    bad = eye.copy()
    bad[1] = np.diag([1.0, -1.0, 1.0])
    with pytest.raises(InputError, match=r"step 1 wheel covariance: .*positive definite"):
        sm.add_steps([10, 20], **{**args, "wheel_cov": bad})
    assert sm.n_poses == 1
    with pytest.raises(InputError, match="one motion and covariance per step"):
        sm.replace_wheel_factors([0, 1], z3[:1], eye)


def test_small_correlated_covariances_keep_their_correlations() -> None:
    # Visiodometry steps have covariance entries of 1e-13 to 1e-11 m^2: GTSAM's default
    # ("smart") Gaussian.Covariance takes every matrix whose off-diagonal entries are below
    # 1e-9 for a diagonal one and drops a y-heading correlation of 0.5 here.
    from visiodometry.fusion.smoother import covariance_model

    c = np.array([[4e-12, 0.0, 1.0e-12], [0.0, 1e-12, 0.0], [1.0e-12, 0.0, 1e-12]])
    np.testing.assert_allclose(covariance_model(c).covariance(), c, rtol=1e-9)
    np.testing.assert_allclose(covariance_model(c).information() @ c, np.eye(3), atol=1e-6)
