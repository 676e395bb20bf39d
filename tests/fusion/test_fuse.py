"""End to end: fused trajectories with and without slip, down-weighting, NEES, bad input."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.fusion.synthetic import LabelledRun, generate_run
from visiodometry.core import se2
from visiodometry.core.errors import InputError
from visiodometry.core.spool import Spool, is_mapped
from visiodometry.fusion.fuse import Fuser, FusionResult, fuse_run
from visiodometry.fusion.metrics import ate_rmse, nees
from visiodometry.fusion.steps import MotionSteps


def _fuse(run: LabelledRun, **kw: Any) -> FusionResult:
    s = run.samples
    return fuse_run(
        run.wheels,
        run.steps,
        stamps_ns=s.stamps_ns,
        left_rad=s.left_rad,
        right_rad=s.right_rad,
        **kw,
    )


def _wheel_only(res: FusionResult) -> np.ndarray:
    return se2.accumulate(np.zeros(3), np.nan_to_num(res.wheel_motion))


def test_slip_barely_moves_the_fused_trajectory() -> None:
    # issue 4 §3: with slip injected the fused error stays within 1.5x of the slip-free
    # twin's (same plan and noise), while wheel odometry is far worse. The fused error comes
    # mostly from the 1 % of steps the exteroceptive source misses, which the wheels bridge
    # with their quantisation error, so it is averaged over 12 runs (pooled ratio measured
    # 0.87-1.30 over four such groups of seeds).
    fused_slip, fused_free, wheel_slip = [], [], []
    for seed in range(12):
        run = generate_run(duration_s=60, seed=seed)
        free = generate_run(duration_s=60, seed=seed, slip=False)
        a, b = _fuse(run), _fuse(free)
        fused_slip.append(ate_rmse(a.trajectory.poses, run.truth_poses))
        fused_free.append(ate_rmse(b.trajectory.poses, free.truth_poses))
        wheel_slip.append(ate_rmse(_wheel_only(a), run.truth_poses))
    assert np.mean(fused_slip) <= 1.5 * np.mean(fused_free), (fused_slip, fused_free)
    assert np.mean(wheel_slip) >= 10 * np.mean(fused_slip), (wheel_slip, fused_slip)


def test_down_weighting_slipping_wheels_matters() -> None:
    # With a weaker exteroceptive source (100x visiodometry's noise: ~0.3 mm, 1.5 mrad per
    # step, as good as the wheels) slipping wheel factors pull the estimate unless the
    # detector down-weights them.
    kw = dict(
        duration_s=120,
        ext_noise_scale=100.0,
        invalid_fraction=0.0,
        events_per_minute=6,
        ratio_range=(0.2, 0.5),
    )
    with_rw, without, free_err = [], [], []
    for seed in range(2):
        run = generate_run(seed=seed, **kw)  # type: ignore[arg-type]
        free = generate_run(seed=seed, slip=False, **kw)  # type: ignore[arg-type]
        r = _fuse(run)
        assert r.downweighted_steps > 0
        with_rw.append(ate_rmse(r.trajectory.poses, run.truth_poses))
        without.append(ate_rmse(_fuse(run, reweight=False).trajectory.poses, run.truth_poses))
        free_err.append(ate_rmse(_fuse(free).trajectory.poses, free.truth_poses))
    assert np.mean(without) >= 2.5 * np.mean(with_rw), (without, with_rw)
    assert np.mean(with_rw) <= 1.5 * np.mean(free_err), (with_rw, free_err)


def test_fused_covariances_are_honest() -> None:
    # NEES of the last pose over 30 independent slip-free runs: mean 3 for honest
    # covariances; the standard error of the mean is about 0.45 here
    values = []
    for seed in range(30):
        run = generate_run(duration_s=20, seed=200 + seed, slip=False)
        res = _fuse(run)
        values.append(nees(res.trajectory.poses, run.truth_poses, res.trajectory.cov)[-1])
    assert 1.8 <= float(np.mean(values)) <= 4.5, values


def test_ticks_and_angles_give_the_same_result() -> None:
    run = generate_run(duration_s=20, seed=4)
    a = _fuse(run)
    f = Fuser(run.wheels)
    n = run.left_ticks.size
    for i in range(0, n, 333):  # streamed in chunks, ticks with wrap-around
        f.add_wheel_ticks(
            run.encoder_stamps_ns[i : i + 333],
            run.left_ticks[i : i + 333],
            run.right_ticks[i : i + 333],
        )
    for i in range(0, len(run.steps), 97):
        f.add_steps(run.steps.slice(i, i + 97))
    b = f.result()
    np.testing.assert_allclose(b.trajectory.poses, a.trajectory.poses, atol=1e-9)
    assert len(b.intervals) == len(a.intervals) > 0
    for x, y in zip(a.intervals, b.intervals):
        assert (x.first_step, x.last_step, x.wheels, x.kind) == (
            y.first_step,
            y.last_step,
            y.wheels,
            y.kind,
        )
        assert x.mean_ratio == pytest.approx(y.mean_ratio, abs=1e-9)


@pytest.mark.parametrize("block", [128, 37])
def test_blocks_equal_steps_one_at_a_time(block: int) -> None:
    # The pipeline hands the fuser blocks of 128 steps: one smoother update per stretch of
    # poses, and slipping wheel factors down-weighted before they enter the graph, replaced
    # only where a switch-on reaches back into an earlier block (which blocks of 37 make
    # happen here). Steps one at a time (block_steps=1) take every detour the blocks avoid;
    # both must agree: the same slip decisions and down-weighting, the same trajectory to
    # iSAM2's relinearisation noise (steps of um and 10 urad; measured 7e-11 m, 3e-7
    # relative).
    run = _slippery_run()
    s = run.samples
    one = Fuser(run.wheels, block_steps=1)
    one.add_wheel_samples(s.stamps_ns, s.left_rad, s.right_rad)
    for k in range(len(run.steps)):
        st = run.steps[k]
        one.add_step(st.stamp_ns_start, st.stamp_ns_end, st.motion, st.cov, st.valid)
    blocks = Fuser(run.wheels)
    blocks.add_wheel_samples(s.stamps_ns, s.left_rad, s.right_rad)
    for i in range(0, len(run.steps), block):
        blocks.add_steps(run.steps.slice(i, i + block))
    a, b = one.result(), blocks.result()
    assert a.replaced_factors > b.replaced_factors
    assert (b.replaced_factors > 0) == (block == 37)
    assert a.downweighted_steps == b.downweighted_steps > 0
    assert a.intervals == b.intervals and len(a.intervals) >= 5
    for key in ("z2_left", "z2_right", "z2_lateral", "p_value"):
        np.testing.assert_array_equal(a.steps[key], b.steps[key])
    np.testing.assert_allclose(b.trajectory.poses, a.trajectory.poses, atol=1e-8)
    scale = np.abs(a.trajectory.cov).max(axis=(1, 2))[:, None, None]
    assert np.all(np.abs(b.trajectory.cov - a.trajectory.cov) <= 1e-5 * scale)


def test_a_spooled_fuser_gives_the_same_numbers_mapped_from_disk(tmp_path: Path) -> None:
    # issue 12 section 5: with a spool the slip detector's rows, the smoother's recorded
    # poses and the per-step motions go to disk as they are made, and memory keeps only the
    # windows still worked on (150 s of steps leave it many times over); the results are
    # arrays mapped from the spool, with the very numbers of a fuser that keeps everything
    run = generate_run(duration_s=150, seed=3, events_per_minute=8)
    a, b = _fuse(run), _fuse(run, spool=Spool(tmp_path))
    assert a.intervals == b.intervals and len(a.intervals) >= 5
    assert (a.replaced_factors, a.downweighted_steps) == (b.replaced_factors, b.downweighted_steps)
    assert a.downweighted_steps > 0
    pairs = [
        (a.trajectory.stamps_ns, b.trajectory.stamps_ns),
        (a.trajectory.poses, b.trajectory.poses),
        (a.trajectory.cov, b.trajectory.cov),
        (a.wheel_motion, b.wheel_motion),
        (a.ext_motion, b.ext_motion),
        *((a.steps[k], b.steps[k]) for k in a.steps),
    ]
    assert list(a.steps) == list(b.steps)
    for x, y in pairs:
        assert not is_mapped(x) and is_mapped(y)
        assert x.dtype == y.dtype
        np.testing.assert_array_equal(x, y)


def test_progress_is_reported_through_the_callback(capsys: pytest.CaptureFixture[str]) -> None:
    # The library reports progress to a callback and prints nothing itself: a large block
    # goes into the smoother in pieces of 1,000 steps, each reported as (done, total).
    run = generate_run(duration_s=90, seed=3)
    n = len(run.steps)
    assert n > 2000
    calls: list[tuple[int, int]] = []
    res = _fuse(run, progress=lambda done, total: calls.append((done, total)))
    assert calls == [(k, n) for k in range(1000, n, 1000)] + [(n, n)]
    assert len(res.trajectory) == n + 1
    out = capsys.readouterr()
    assert out.out == out.err == ""


@lru_cache(maxsize=1)
def _slippery_run() -> LabelledRun:
    return generate_run(duration_s=60, seed=2, events_per_minute=12)


def _steps_with(run: LabelledRun, **changes: Any) -> MotionSteps:
    st = run.steps
    arrays = {
        "stamp_ns_start": st.stamp_ns_start.copy(),
        "stamp_ns_end": st.stamp_ns_end.copy(),
        "motion": st.motion.copy(),
        "cov": st.cov.copy(),
        "valid": st.valid.copy(),
    }
    for k, fn in changes.items():
        fn(arrays[k])
    return MotionSteps(**arrays)


def test_bad_steps_are_skipped_or_degraded_and_counted() -> None:
    run = generate_run(duration_s=20, seed=6, invalid_fraction=0.0)

    def corrupt_motion(m: np.ndarray) -> None:
        m[10, 0] = np.nan
        m[11, 2] = np.inf

    def corrupt_cov(c: np.ndarray) -> None:
        c[20] = np.diag([1.0, -1.0, 1.0])
        c[21, 0, 1] = 1.0  # not symmetric
        c[22, 2, 2] = np.nan

    def backwards(s: np.ndarray) -> None:
        s[30] = s[29] - 5

    steps = _steps_with(run, motion=corrupt_motion, cov=corrupt_cov, stamp_ns_end=backwards)
    f = Fuser(run.wheels)
    f.add_wheel_samples(run.samples.stamps_ns, run.samples.left_rad, run.samples.right_rad)
    f.add_steps(steps)
    res = f.result()
    c = res.problems.counts
    assert c["invalid motion or covariance"] == 5
    assert c["step stamps not increasing"] == 1
    # step 31 then starts after 29's end: 30 skipped, its interval bridged by the wheels
    assert c["gap bridged by wheels"] == 1
    assert any(m.startswith("step 10: motion has NaN") for m in res.problems.examples)
    assert len(res.trajectory) == len(run.steps) + 1
    assert ate_rmse(res.trajectory.poses, run.truth_poses) < 0.01
    with pytest.raises(InputError, match="step 10: motion has NaN or infinite entries"):
        strict = Fuser(run.wheels, strict=True)
        strict.add_wheel_samples(run.samples.stamps_ns, run.samples.left_rad, run.samples.right_rad)
        strict.add_steps(steps)


def test_non_monotonic_stamps() -> None:
    run = generate_run(duration_s=10, seed=6)
    st = run.steps
    f = Fuser(run.wheels)
    f.add_wheel_samples(run.samples.stamps_ns, run.samples.left_rad, run.samples.right_rad)
    f.add_steps(st.slice(0, 50))
    f.add_steps(st.slice(40, 45))  # repeats: start before the previous end
    f.add_steps(st.slice(50, len(st)))
    res = f.result()
    assert res.problems.counts["step stamps not monotonic"] == 5
    assert len(res.trajectory) == len(st) + 1
    strict = Fuser(run.wheels, strict=True)
    strict.add_wheel_samples(run.samples.stamps_ns, run.samples.left_rad, run.samples.right_rad)
    strict.add_steps(st.slice(0, 50))
    with pytest.raises(InputError, match=r"step 50: starts at .* before the previous step ended"):
        strict.add_steps(st.slice(40, 45))


def test_steps_without_wheel_data() -> None:
    run = generate_run(duration_s=10, seed=6, invalid_fraction=0.0)
    s = run.samples
    keep = s.stamps_ns < run.steps.stamp_ns_end[-20]  # the encoders stop early
    f = Fuser(run.wheels)
    f.add_wheel_samples(s.stamps_ns[keep], s.left_rad[keep], s.right_rad[keep])
    f.add_steps(run.steps)
    res = f.result()
    assert 19 <= res.problems.counts["no wheel data"] <= 21
    assert len(res.trajectory) == len(run.steps) + 1
    # a step with neither wheel data nor a valid motion breaks the chain: an error naming it
    bad = _steps_with(run, valid=lambda v: v.__setitem__(len(v) - 3, False))
    f = Fuser(run.wheels)
    f.add_wheel_samples(s.stamps_ns[keep], s.left_rad[keep], s.right_rad[keep])
    with pytest.raises(InputError, match=f"step {len(run.steps) - 3}: neither a valid"):
        f.add_steps(bad)


def test_fuser_options_are_checked() -> None:
    run = generate_run(duration_s=5, seed=1)
    with pytest.raises(InputError, match="lag_s"):
        Fuser(run.wheels, lag_s=1.0)
    with pytest.raises(InputError, match="3 entries"):
        Fuser(run.wheels).add_step(0, 1, [0, 0], np.eye(3))


def _fuse_readings(run: LabelledRun, keep: np.ndarray, **kw: Any) -> FusionResult:
    s = run.samples
    f = Fuser(run.wheels, **kw)
    f.add_wheel_samples(s.stamps_ns[keep], s.left_rad[keep], s.right_rad[keep])
    for step in run.steps:  # one at a time: runs without wheel data span several blocks
        f.add_step(step.stamp_ns_start, step.stamp_ns_end, step.motion, step.cov, step.valid)
    return f.result()


def test_sensors_starting_a_moment_apart_is_not_a_problem() -> None:
    # issue 11 section 4: the first frame before the first encoder reading (and the last
    # after the last) is what two sensors give; a gap or a late start is still a problem
    run = generate_run(duration_s=6, seed=3, slip=False, invalid_fraction=0.0, drop_fraction=0.0)
    t = run.samples.stamps_ns
    first, last = run.steps.stamp_ns_start[0], run.steps.stamp_ns_end[-1]
    period = run.steps.stamp_ns_end[0] - first
    clean = _fuse_readings(run, np.ones(t.size, dtype=bool), block_steps=4)
    assert clean.problems.total == 0 and clean.edge_steps == 0
    # readings from 1.5 frame periods after the first frame to 1.5 before the last
    trimmed = (t > first + 1.5 * period) & (t < last - 1.5 * period)
    res = _fuse_readings(run, trimmed, block_steps=4)
    assert res.problems.counts == {}, res.problems.examples
    assert res.edge_steps == 4  # two steps reach before the first reading, two after the last
    assert np.isnan(res.wheel_motion[[0, 1, -2, -1]]).all()
    assert np.isfinite(res.wheel_motion[2:-2]).all()
    # a strict fuser takes them too
    assert _fuse_readings(run, trimmed, block_steps=4, strict=True).edge_steps == 4
    # readings starting 0.5 s late (beyond the 0.25 s the readings may be apart): problems
    late = t > first + 0.5e9
    res = _fuse_readings(run, late, block_steps=4)
    n_late = int(np.count_nonzero(run.steps.stamp_ns_start < t[late][0]))
    assert res.problems.counts == {"no wheel data": n_late} and res.edge_steps == 0
    assert res.problems.examples[0].startswith("step 0: no wheel readings")
    # a 0.5 s hole in the readings mid-run, and readings ending 0.5 s early: problems
    mid = first + 3e9
    holed = ~((t > mid) & (t < mid + 0.5e9)) & (t < last - 0.5e9)
    res = _fuse_readings(run, holed, block_steps=4)
    assert res.edge_steps == 0 and res.problems.counts["no wheel data"] > 2 * 0.25e9 / period
    with pytest.raises(InputError, match="no wheel readings"):
        _fuse_readings(run, holed, block_steps=4, strict=True)


def test_a_run_starts_at_its_first_usable_step() -> None:
    # issue 12: the first steps with neither a valid motion nor wheel data (a black first
    # frame before the first encoder reading) refused the run. Now it starts at the first
    # step that has one, the steps before are counted and noted; the trajectory from there
    # is as good as ever.
    run = generate_run(duration_s=6, seed=3, slip=False, invalid_fraction=0.0, drop_fraction=0.0)
    t = run.samples.stamps_ns
    st = run.steps
    keep = t > st.stamp_ns_end[2] + 1  # the encoders start inside step 3
    steps = _steps_with(run, valid=lambda v: v.__setitem__(slice(0, 3), False))
    for block in (4, 32):
        f = Fuser(run.wheels, block_steps=block)
        f.add_wheel_samples(t[keep], run.samples.left_rad[keep], run.samples.right_rad[keep])
        for s in steps:
            f.add_step(s.stamp_ns_start, s.stamp_ns_end, s.motion, s.cov, s.valid)
        res = f.result()
        assert res.start_skipped == 3
        assert res.problems.counts == {"no usable motion at the start": 1}
        assert res.problems.examples[0].startswith("steps 0-2 (")
        assert len(res.trajectory) == len(st) - 3 + 1
        assert res.trajectory.stamps_ns[0] == st.stamp_ns_start[3]
        truth = se2.between(run.truth_poses[3:4], run.truth_poses[3:])
        assert ate_rmse(res.trajectory.poses, truth) < 1e-3
    # with no usable step at all there is nothing to fuse: an error, not an empty result
    f = Fuser(run.wheels)
    f.add_steps(steps.slice(0, 3))
    with pytest.raises(InputError, match="steps 0-2: none has a valid exteroceptive motion"):
        f.result()


def test_input_problems_are_stretches_not_slip() -> None:
    # A frozen camera's steps measure no motion while the wheels turn: taken as valid they
    # are slip of both wheels; marked invalid with the problem they are a stretch of input
    # problems, and no slip is found. A valid step can carry a problem too (one camera).
    run = generate_run(duration_s=8, seed=2, slip=False, invalid_fraction=0.0, drop_fraction=0.0)
    s = run.samples
    frozen = slice(60, 110)  # 2 s

    def still(m: np.ndarray) -> None:
        m[frozen] = 0.0

    problem = [""] * len(run.steps)
    problem[frozen] = ["camera frozen: left"] * 50
    problem[150:160] = ["camera frozen: right"] * 10

    def fuse(valid: bool) -> FusionResult:
        steps = _steps_with(run, motion=still, valid=lambda v: v.__setitem__(frozen, valid))
        steps = MotionSteps(
            steps.stamp_ns_start,
            steps.stamp_ns_end,
            steps.motion,
            steps.cov,
            steps.valid,
            tuple(problem),
        )
        f = Fuser(run.wheels)
        f.add_wheel_samples(s.stamps_ns, s.left_rad, s.right_rad)
        for i in range(0, len(steps), 37):  # stretches across blocks
            f.add_steps(steps.slice(i, i + 37))
        return f.result()

    taken = fuse(True)
    assert any(iv.wheels == ("left", "right") for iv in taken.intervals)
    res = fuse(False)
    assert res.intervals == []
    a, b = res.input_stretches
    st = run.steps
    assert (a.problem, a.first_step, a.last_step, a.valid_steps) == (
        "camera frozen: left",
        60,
        109,
        0,
    )
    assert (a.start_ns, a.end_ns) == (st.stamp_ns_start[60], st.stamp_ns_end[109])
    assert (b.problem, b.steps, b.valid_steps) == ("camera frozen: right", 10, 10)
    assert ate_rmse(res.trajectory.poses, run.truth_poses) < 2e-3  # the wheels carry 2 s
