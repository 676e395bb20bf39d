"""The hand-clicked tape marks of the tests obey the rig model."""

from __future__ import annotations

import math

import numpy as np

from tests.calibration.synthetic_tape import synthetic_tape, tape_lines
from visiodometry.core.rig import default_rig
from visiodometry.datasets.simulator.calibration_drive import perturbed_rig

NOMINAL = default_rig()


def test_noise_free_tape_marks_lie_on_their_lines_at_their_readings() -> None:
    rng = np.random.default_rng(0)
    truth = perturbed_rig(NOMINAL, rng)
    lines = tape_lines(truth.cameras, rng)
    tape = synthetic_tape(truth.cameras, lines, rng, mark_sigma_px=0.0)
    m = tape.marks
    for k in range(len(m)):
        cam = truth.camera(str(m.camera[k]))
        j = int(str(m.placement[k])[1:]) - 1
        x, y, a = lines[j]
        want = np.array([x, y]) + (m.reading_m[k] - tape.anchor_reading_m[j]) * np.array(
            [math.cos(a), math.sin(a)]
        )
        np.testing.assert_allclose(cam.pixel_to_vis(m.uv_px[k]), want, atol=1e-12)
        assert 0 <= m.u_px[k] <= cam.width_px - 1 and 0 <= m.v_px[k] <= cam.height_px - 1
    # every across placement reaches both cameras
    seen = {(str(p), str(c)) for p, c in zip(m.placement, m.camera)}
    assert all((f"p{j + 1}", "left") in seen and (f"p{j + 1}", "right") in seen for j in range(4))
