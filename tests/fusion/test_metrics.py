"""Trajectory and slip-detection metrics on constructed cases with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from visiodometry.core import se2
from visiodometry.core.errors import InputError
from visiodometry.datasets.model import SlipLabel
from visiodometry.fusion.metrics import (
    align,
    ate_rmse,
    drift_pct,
    end_pose_error,
    heading_error_pct,
    nees,
    path_pairs,
    rpe_rmse,
    slip_scores,
    trajectory_metrics,
)
from visiodometry.fusion.slip import SlipInterval


def _square(n_side: int = 100, turn_scale: float = 1.0) -> np.ndarray:
    # the paper's run: four 1 m legs with a 90-degree turn at the end of each (CCW)
    steps = []
    for _ in range(4):
        steps += [[1.0 / n_side, 0.0, 0.0]] * n_side
        steps += [[0.0, 0.0, turn_scale * math.pi / 2 / 10]] * 10
    return se2.accumulate(np.zeros(3), np.array(steps))


def test_heading_error_is_error_over_angle_turned() -> None:
    gt = _square()
    est = _square(turn_scale=1.02)  # 2 % too much rotation: 7.2 degrees over 360
    assert heading_error_pct(est, gt) == pytest.approx(2.0, rel=1e-9)
    assert heading_error_pct(gt, gt) == 0.0
    t, h = end_pose_error(est, gt)
    assert h == pytest.approx(math.radians(7.2), rel=1e-9) and t > 0.05


def test_alignment_and_ate() -> None:
    gt = _square()
    T = np.array([3.0, -2.0, 0.7])
    moved = se2.compose(T, gt)
    assert ate_rmse(moved, gt, alignment="origin") == pytest.approx(0.0, abs=1e-12)
    assert ate_rmse(moved, gt, alignment="se2") == pytest.approx(0.0, abs=1e-12)
    assert ate_rmse(moved, gt, alignment="none") > 1.0
    assert ate_rmse(moved, gt) == ate_rmse(moved, gt, alignment="none")  # evo's default
    # a constant 1 cm offset of every position: RMSE 1 cm without alignment
    off = gt.copy()
    off[:, 1] += 0.01
    assert ate_rmse(off, gt, alignment="none") == pytest.approx(0.01)
    np.testing.assert_allclose(align(moved, gt, "se2")[:, :2], gt[:, :2], atol=1e-12)
    # 2 % too large about the world origin: the scale alone undoes it; moved as well, the
    # similarity fit does, while the rigid fit leaves an error
    big = gt.copy()
    big[:, :2] *= 1.02
    assert ate_rmse(big, gt, alignment="scale") == pytest.approx(0.0, abs=1e-12)
    assert ate_rmse(se2.compose(T, big), gt, alignment="sim2") == pytest.approx(0.0, abs=1e-12)
    assert ate_rmse(se2.compose(T, big), gt, alignment="se2") > 0.005
    # a mirror image (a camera's sign error) fits best mirrored back: evo's 3-D fit turns it
    # over, so positions and headings come back to the truth's and the ATE hides the mirror
    mirrored = se2.compose(T, gt * [1.0, -1.0, -1.0])
    np.testing.assert_allclose(align(mirrored, gt, "se2"), gt, atol=1e-12)
    with pytest.raises(InputError, match="alignment"):
        align(moved, gt, "sim3")
    with pytest.raises(InputError, match="rotation"):
        align(np.zeros((5, 3)), gt[:5], "se2")


def test_rpe_pairs_and_values_follow_evo() -> None:
    # 12.5 cm steps (exact in binary) along x: evo's consecutive filter_pairs_by_path starts
    # at pose 0 and ends a pair where the path since its start reaches 1 m (>=)
    gt = se2.accumulate(np.zeros(3), np.tile([0.125, 0.0, 0.0], (45, 1)))
    assert path_pairs(gt, 1.0) == [(0, 8), (8, 16), (16, 24), (24, 32), (32, 40)]
    # all pairs: from every pose to the one exactly 1 m further
    assert path_pairs(gt, 1.0, all_pairs=True) == [(i, i + 8) for i in range(38)]
    # 1 % too long on every step: 1 cm error per metre, on the estimate's or the truth's pairs
    est = se2.accumulate(np.zeros(3), np.tile([0.12625, 0.0, 0.0], (45, 1)))
    assert rpe_rmse(est, gt) == pytest.approx(0.01, rel=1e-9)
    assert rpe_rmse(est, gt, pairs_from_reference=True) == pytest.approx(0.01, rel=1e-9)
    assert drift_pct(est, gt) == pytest.approx(1.0, rel=1e-9)
    # 1 % too short: 8 of its steps are 0.99 m, so the estimate's pairs span 9 steps
    # (1.125 m of truth, 11.25 mm error); the truth's pairs span 8 (10 mm)
    short = se2.accumulate(np.zeros(3), np.tile([0.12375, 0.0, 0.0], (45, 1)))
    assert path_pairs(short, 1.0) == [(0, 9), (9, 18), (18, 27), (27, 36), (36, 45)]
    assert rpe_rmse(short, gt) == pytest.approx(0.01125, rel=1e-9)
    assert rpe_rmse(short, gt, pairs_from_reference=True) == pytest.approx(0.01, rel=1e-9)
    # the rigid alignments do not change the RPE; a path shorter than 1 m has no pair
    moved = se2.compose(np.array([1.0, 2.0, 0.3]), short)
    for alignment in ("origin", "se2"):
        assert rpe_rmse(moved, gt, alignment=alignment) == pytest.approx(0.01125, rel=1e-9)
    assert math.isnan(rpe_rmse(short[:8], gt[:8]))
    with pytest.raises(InputError, match="metres > 0"):
        path_pairs(gt, 0.0)


def test_nees_of_a_known_error() -> None:
    gt = np.zeros((2, 3))
    est = np.array([[0.0, 0.0, 0.0], [0.002, 0.0, 0.0]])
    cov = np.repeat((np.eye(3) * 1e-6)[None], 2, axis=0)  # 1 mm sigma
    np.testing.assert_allclose(nees(est, gt, cov), [0.0, 4.0], rtol=1e-9)
    m = trajectory_metrics(
        _square(), _square(), covariances=np.repeat(np.eye(3)[None] * 1e-4, 441, 0)
    )
    assert m.mean_nees == pytest.approx(0.0, abs=1e-20) and m.nees_within_95 == 1.0
    assert m.ate_rmse_m_align_none == 0.0
    assert m.rpe_rmse_m_per_m_pairs_est == pytest.approx(0.0, abs=1e-15)
    assert (m.rpe_pairs_est, m.rpe_pairs_gt) == (4, 4)  # four 1 m legs
    with pytest.raises(InputError, match="must both be"):
        ate_rmse(np.zeros((3, 3)), np.zeros((4, 3)))
    with pytest.raises(InputError, match="finite"):
        ate_rmse(np.full((3, 3), np.nan), np.zeros((3, 3)))


def _iv(a: float, b: float, wheels: tuple[str, ...], kind: str, det: float) -> SlipInterval:
    s = 1e9
    return SlipInterval(
        int(a * s), int(b * s), wheels, kind, 0.1, 0.1, 0.01, (0.01,), int(det * s), 0, 1, 50.0
    )


def test_slip_scores() -> None:
    events = [
        SlipLabel(int(1e9), int(2e9), "left", "spin", 0.2),
        SlipLabel(int(5e9), int(6e9), "right", "slide", -0.1),
        SlipLabel(int(9e9), int(9.5e9), "both", "lateral", 0.1),
    ]
    intervals = [
        _iv(1.05, 2.0, ("left",), "spin", 1.15),
        _iv(5.0, 6.1, ("left",), "slide", 5.3),  # wrong wheel
        _iv(12.0, 12.5, ("left",), "spin", 12.1),  # false alarm
    ]
    s = slip_scores(intervals, events, slip_free_s=600.0)
    assert (s.matched, s.false_alarms) == (2, 1)
    assert s.precision == pytest.approx(2 / 3) and s.recall == pytest.approx(2 / 3)
    assert s.attribution == pytest.approx(0.5)
    assert s.latency_max_s == pytest.approx(0.3) and s.onset_error_max_s == pytest.approx(0.05)
    assert s.latency_within_tolerance == pytest.approx(0.5)
    assert s.false_alarms_per_10min == pytest.approx(1.0)
