"""The simulator's calibration drive obeys the rig model and its stated noise."""

from __future__ import annotations

import math

import numpy as np

from visiodometry.core import se2
from visiodometry.core.rig import default_rig
from visiodometry.datasets.simulator.calibration_drive import calibration_drive, perturbed_rig

NOMINAL = default_rig()


def test_drive_follows_the_plan_and_the_encoders_count_ticks() -> None:
    truth = perturbed_rig(NOMINAL, np.random.default_rng(1))
    drive = calibration_drive(truth, nominal=NOMINAL, seed=1, n_slips=0)
    tick = 2 * math.pi / truth.wheels.ticks_per_rev
    np.testing.assert_allclose(np.round(drive.dphi_left_rad / tick) * tick, drive.dphi_left_rad)
    for kind, a, b in drive.segments:
        total = se2.cumulative(drive.robot_motion[a:b])[-1] if b > a else np.zeros(3)
        if kind == "spot":
            # commanded with nominal geometry: the true wheels turn it within a few per cent
            turned = float(np.sum(drive.robot_motion[a:b, 2]))
            assert abs(abs(turned) - 2 * math.pi) < 0.1 * 2 * math.pi
            assert np.hypot(total[0], total[1]) < 0.01
        if kind == "pause":
            np.testing.assert_allclose(total, 0.0, atol=1e-12)


def test_vis_motion_noise_matches_its_covariance() -> None:
    truth = perturbed_rig(NOMINAL, np.random.default_rng(2))
    drive = calibration_drive(truth, nominal=NOMINAL, seed=2, n_shift_failures=0)
    true_vis = truth.robot_to_vis_motion(drive.robot_motion)
    d = se2.logmap(se2.between(true_vis, drive.vis_motion))  # V^-1 V_hat, tangent space
    m2 = np.einsum("ni,nij,nj->n", d, np.linalg.inv(drive.vis_covariance), d)
    # chi-square, 3 dof, about 2000 samples: mean 3 +- 0.08
    assert 2.7 < float(np.mean(m2)) < 3.3
    # 0.03 px at 0.1 mm/px: a few micrometres per camera
    assert 1e-6 < float(np.sqrt(np.median(drive.vis_covariance[:, 0, 0]))) < 1e-5
