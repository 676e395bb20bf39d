"""Synthetic frame pairs of the shift benchmark (``visiodometry.datasets.simulator.pairs``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from visiodometry.core.errors import InputError
from visiodometry.datasets.simulator import pairs


def test_unknown_texture_raises() -> None:
    with pytest.raises(InputError, match="unknown texture"):
        pairs.texture("marble")


def test_procedural_textures_need_no_scikit_image() -> None:
    for name in ("procedural", "procedural-carpet"):
        t = pairs.texture(name)
        assert t.shape == (512, 512) and np.isfinite(t).all()
    assert pairs.texture("procedural-carpet").std() == pytest.approx(pairs.CARPET_STD_DN, rel=1e-6)


def test_random_specs_respect_their_limits() -> None:
    specs = pairs.random_specs("procedural", 200, seed=1)
    assert max(math.hypot(*s.shift_px) for s in specs) <= 20.0
    assert max(abs(s.rotation_rad) for s in specs) <= math.radians(1.0)
    assert max(math.hypot(*s.blur_px) for s in specs) <= 5.0
    assert all(0.5 <= s.noise_dn <= 1.5 and s.lighting == 0.03 for s in specs)


def test_blur_moves_no_content() -> None:
    # The symmetric blur kernel keeps the content centred: a blurred pair has the same shift.
    from visiodometry.vision.shifts import estimate_shift

    base = pairs.PairSpec("procedural", (4.4, -2.2), noise_dn=0.0)
    blurred = pairs.PairSpec("procedural", (4.4, -2.2), blur_px=(4.0, -2.0), noise_dn=0.0)
    a = estimate_shift(*pairs.render_pair(base)).shift_px
    b = estimate_shift(*pairs.render_pair(blurred)).shift_px
    assert np.abs(a - b).max() < 0.01
