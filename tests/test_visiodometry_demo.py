"""``visiodometry demo`` (shift estimation on built-in pairs) and the pair generator."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from calibration.errors import InputError
from visiodometry import cli, synthetic


def test_demo_writes_results(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    assert cli.main(["demo", "-o", str(out), "--pairs", "1", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "ours" in text and "cv2" in text and "paper" in text
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"ours", "cv2", "paper"}
    # Ours beats cv2's weighted centroid on every set, even with one pair per condition.
    assert summary["ours"]["textured_rms_px"] < summary["cv2"]["textured_rms_px"]
    rows = (out / "shift_errors.csv").read_text().strip().splitlines()
    assert rows[0].startswith("texture,condition,err_ours_px")
    assert len(rows) == 1 + 4 * 4  # 4 textures x 4 conditions x 1 pair


def test_demo_without_scikit_image_uses_procedural_ground(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(synthetic, "have_photo_textures", lambda: False)
    assert cli.main(["demo", "-o", str(tmp_path), "--pairs", "1", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "procedural" in text and "scikit-image is not installed" in text


def test_demo_rejects_bad_pair_count(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["demo", "--pairs", "0"]) == 1
    assert "--pairs" in capsys.readouterr().err


def test_unknown_texture_raises() -> None:
    with pytest.raises(InputError, match="unknown texture"):
        synthetic.texture("marble")


def test_procedural_textures_need_no_scikit_image() -> None:
    for name in ("procedural", "procedural-carpet"):
        t = synthetic.texture(name)
        assert t.shape == (512, 512) and np.isfinite(t).all()
    assert synthetic.texture("procedural-carpet").std() == pytest.approx(
        synthetic.CARPET_STD_DN, rel=1e-6
    )


def test_random_specs_respect_their_limits() -> None:
    specs = synthetic.random_specs("procedural", 200, seed=1)
    assert max(math.hypot(*s.shift_px) for s in specs) <= 20.0
    assert max(abs(s.rotation_rad) for s in specs) <= math.radians(1.0)
    assert max(math.hypot(*s.blur_px) for s in specs) <= 5.0
    assert all(0.5 <= s.noise_dn <= 1.5 and s.lighting == 0.03 for s in specs)


def test_blur_moves_no_content() -> None:
    # The symmetric blur kernel keeps the content centred: a blurred pair has the same shift.
    from visiodometry.shifts import estimate_shift

    base = synthetic.PairSpec("procedural", (4.4, -2.2), noise_dn=0.0)
    blurred = synthetic.PairSpec("procedural", (4.4, -2.2), blur_px=(4.0, -2.0), noise_dn=0.0)
    a = estimate_shift(*synthetic.render_pair(base)).shift_px
    b = estimate_shift(*synthetic.render_pair(blurred)).shift_px
    assert np.abs(a - b).max() < 0.01
