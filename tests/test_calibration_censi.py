"""The joint calibration on real data: Censi et al. 2013, Khepera III, configuration B.

``l90.tuple`` (see ``../shared/data/README.md``) holds per interval the duration ``T``, the
mean wheel angular velocities ``phi_l``/``phi_r`` (rad/s; increment = phi * T) and the laser
scan-matching motion ``sm`` in the sensor frame: exactly ``calibrate_joint``'s input with V
the laser frame. The authors' own result is in ``l90_results.json``; the test asks for it
within their stated 1-sigma (about 3 % on radii and wheelbase, 1.5 mm on the position,
3 degrees on the yaw), and, far tighter, within 0.5 of their sigmas: both methods minimise
nearly the same cost on the same data.
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np

from calibration.errors import CalibrationWarning
from calibration.joint import calibrate_joint
from tests._censi import read_tuples


def test_reproduces_censi_l90(shared_data: Path) -> None:
    folder = shared_data / "censi2013"
    dphi_l, dphi_r, sm = read_tuples(folder / "l90.tuple")
    assert len(sm) == 3295
    ref = json.loads((folder / "l90_results.json").read_text(encoding="utf-8"))
    want = np.array(
        [ref["l_diam"] / 2, ref["r_diam"] / 2, ref["axle"], ref["l_x"], ref["l_y"], ref["l_theta"]]
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)  # their outliers are reported
        res = calibrate_joint(dphi_l, dphi_r, sm)
    got = res.values
    rel = np.abs(got[:3] / want[:3] - 1)
    assert np.all(rel < 0.03), rel
    assert np.hypot(*(got[3:5] - want[3:5])) < 1.5e-3
    assert abs(got[5] - want[5]) < math.radians(3.0)
    sd = np.sqrt(np.diag(ref["covariance"]))
    assert np.all(np.abs(got - want) < 0.5 * sd), (got - want) / sd
    # the scan-matching failures are found, not fitted: a few per cent of the tuples
    assert 0.01 < np.mean(~res.inlier) < 0.1
    assert res.noise_estimated
