"""Tape-measure camera calibration (paper §3.1 as one least-squares problem).

Truth comes from ``tests/calibration/synthetic_tape.py``: marks projected through known
cameras with 0.15 px Gaussian localisation noise (a good sub-pixel detector). Tolerances
follow from it: about 23 marks over 230 px per camera and placement fix the scale along the
tape to 0.15 / (230 sqrt(23 / 12)) = 0.05 %, six placements to about 0.02 % (so 0.08 % is 4
sigma); camera 2's offset across the 0.48 m baseline to about 0.1 mm (the line's angle from
camera 1's 25 mm view, times the baseline; 0.5 mm allowed). Every check is against the truth
and within 4 sigma of the reported uncertainty.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from tests.calibration.synthetic_tape import synthetic_tape, tape_lines
from visiodometry.calibration.tape import TapeMarks, calibrate_tape
from visiodometry.calibration.tape_model import _Fixed, _Layout, _Problem
from visiodometry.core.errors import CalibrationError, CalibrationWarning, InputError
from visiodometry.core.rig import PAL_ASPECT, Camera, default_rig
from visiodometry.datasets.simulator.calibration_drive import perturbed_rig


def _truth(seed: int, **kwargs: float) -> tuple[tuple[Camera, ...], np.random.Generator]:
    rng = np.random.default_rng(seed)
    return perturbed_rig(default_rig(), rng, **kwargs).cameras, rng


def _quiet(*args: object, **kwargs: object):  # type: ignore[no-untyped-def]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        return calibrate_tape(*args, **kwargs)  # type: ignore[arg-type]


def _check(
    result_cams: tuple[Camera, ...],
    truth: tuple[Camera, ...],
    unc: dict[str, float],
    *,
    scale_tol: float = 8e-4,
) -> None:
    for i, (got, want) in enumerate(zip(result_cams, truth)):
        g, w = got.parameters(), want.parameters()
        err = g["scale_m_per_px"] / w["scale_m_per_px"] - 1.0  # type: ignore[operator]
        assert abs(err) < scale_tol, (i, err)
        sd = unc[f"cameras[{i}].scale_m_per_px"] / w["scale_m_per_px"]  # type: ignore[operator]
        assert abs(err) < 4 * sd + 1e-12
        assert g["mirrored"] == w["mirrored"]
        if i:
            dyaw = float(g["yaw_rad"]) - float(w["yaw_rad"])
            assert abs(dyaw) < math.radians(0.05) and abs(dyaw) < 4 * unc[f"cameras[{i}].yaw_rad"]
            for k in range(2):
                d = got.origin_m[k] - want.origin_m[k]
                assert abs(d) < 5e-4 and abs(d) < 4 * unc[f"cameras[{i}].origin_m[{k}]"], (i, k, d)


def test_recovers_cameras_from_marks() -> None:
    truth, rng = _truth(1)
    tape = synthetic_tape(truth, tape_lines(truth, rng), rng)
    res = _quiet(tape.marks, default_rig().cameras)
    _check(res.cameras, truth, res.uncertainty)
    assert set(res.uncertainty) == {
        "cameras[0].scale_m_per_px",
        "cameras[1].scale_m_per_px",
        "cameras[1].yaw_rad",
        "cameras[1].origin_m[0]",
        "cameras[1].origin_m[1]",
    }
    stats = res.residual_stats()
    # the estimated mark noise is the simulated 0.15 px
    assert 0.12 < res.sigma_px < 0.18
    assert stats["outliers"] == 0 and stats["rms_px"] < 0.3


def test_one_placement_is_enough_with_known_aspect() -> None:
    truth, rng = _truth(2)
    lines = tape_lines(truth, rng, n_across=1, single_angles_deg=())
    tape = synthetic_tape(truth, lines, rng)
    res = _quiet(tape.marks, default_rig().cameras)
    _check(res.cameras, truth, res.uncertainty)


def test_residuals_are_mapped_mark_minus_point_on_line() -> None:
    truth, rng = _truth(3)
    tape = synthetic_tape(truth, tape_lines(truth, rng), rng)
    res = _quiet(tape.marks, default_rig().cameras)
    marks = tape.marks
    for k in range(0, len(marks), 17):
        cam = next(c for c in res.cameras if c.name == marks.camera[k])
        j = res.placements.index(str(marks.placement[k]))
        x, y, ang = res.lines[j]
        on_line = np.array([x, y]) + (marks.reading_m[k] - res.line_reading_m[j]) * np.array(
            [math.cos(ang), math.sin(ang)]
        )
        mapped = cam.pixel_to_vis(marks.uv_px[k])
        np.testing.assert_allclose(res.residual_m[k], mapped - on_line, atol=1e-12)
        np.testing.assert_allclose(
            res.residual_m[k], cam.pixel_to_ground @ res.residual_px[k], atol=1e-12
        )


def test_jacobian_matches_finite_differences() -> None:
    truth, rng = _truth(4)
    tape = synthetic_tape(truth, tape_lines(truth, rng), rng)
    res = _quiet(tape.marks, default_rig().cameras, estimate_aspect=True)
    # rebuild the problem at the solution, perturb every parameter
    cams = default_rig().cameras
    marks = tape.marks
    names = [c.name for c in cams]
    placements = list(res.placements)
    cam = np.array([names.index(c) for c in marks.camera])
    plc = np.array([placements.index(p) for p in marks.placement])
    params = [c.parameters() for c in cams]
    fixed = _Fixed(
        mirror=np.stack([np.diag([1.0, -1.0]) for _ in params]),
        shear=np.array([0.01, -0.02]),  # a non-zero shear exercises every term
        aspect=np.array([float(p["aspect"]) for p in params]),
        centre=np.stack([c.centre_px for c in cams]),
    )
    lay = _Layout.build(2, len(placements), [True, True])
    prob = _Problem(cam, plc, marks.uv_px - fixed.centre[cam], marks.reading_m - 0.5, lay, fixed)
    x = np.zeros(lay.size)
    x[lay.scale_idx[0]], x[lay.scale_idx[1]] = 1.0e-4, 1.01e-4
    x[lay.aspect_idx[0]], x[lay.aspect_idx[1]] = 0.92, 0.9
    x[lay.yaw_idx[1]] = 0.03
    x[lay.origin_idx[1] : lay.origin_idx[1] + 2] = (0.001, -0.48)
    x[lay.line_idx :] = res.lines.ravel() + 1e-3
    J = prob.jacobian(x)
    for i in range(lay.size):
        h = 1e-6 * max(abs(x[i]), 1e-3)
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        num = (prob.residual(xp)[0] - prob.residual(xm)[0]).ravel() / (2 * h)
        np.testing.assert_allclose(
            J[:, i], num, rtol=1e-5, atol=1e-6 * np.abs(num).max() + 1e-9, err_msg=str(i)
        )


def test_aspect_estimated_from_placements_at_different_angles() -> None:
    rng = np.random.default_rng(5)
    nominal = default_rig()
    truth = tuple(
        Camera.from_parameters(
            c.name,
            scale_m_per_px=1.0e-4 * (1 + 0.01 * i),
            aspect=0.90 + 0.02 * i,
            yaw_rad=0.0 if i == 0 else 0.02,
            origin_m=c.origin_m + (0.0 if i == 0 else 0.003),
        )
        for i, c in enumerate(nominal.cameras)
    )
    tape = synthetic_tape(truth, tape_lines(truth, rng, single_angles_deg=(45.0, 90.0)), rng)
    res = _quiet(tape.marks, nominal.cameras, estimate_aspect=True)
    assert res.aspect_estimated == (True, True)
    for i, (got, want) in enumerate(zip(res.cameras, truth)):
        a, b = float(got.parameters()["aspect"]), float(want.parameters()["aspect"])
        sd = res.uncertainty[f"cameras[{i}].aspect"]
        assert abs(a - b) < 4 * sd and abs(a / b - 1) < 2e-3, (i, a, b, sd)
    # scale and aspect share the information of the angled placements: the scale's 1-sigma
    # grows to about 0.035 % (from 0.02 %), so allow 0.15 %
    _check(res.cameras, truth, res.uncertainty, scale_tol=1.5e-3)
    # with the nominal PAL aspect (2 % off here) held fixed instead, the fit is visibly worse
    fixed = _quiet(tape.marks, nominal.cameras, reject_outliers=False)
    assert fixed.residual_stats()["rms_px"] > 2 * res.residual_stats()["rms_px"]


def test_aspect_not_observable_from_parallel_placements_is_said() -> None:
    truth, rng = _truth(6)
    tape = synthetic_tape(truth, tape_lines(truth, rng, single_angles_deg=()), rng)
    with pytest.warns(CalibrationWarning) as caught:
        res = calibrate_tape(tape.marks, default_rig().cameras, estimate_aspect=True)
    assert [str(w.message) for w in caught] == list(res.warnings)
    assert "the pixel aspect of camera 'left' is not observable" in res.warnings[0]
    assert "the pixel aspect of camera 'right' is not observable" in res.warnings[1]
    assert res.aspect_estimated == (False, False)
    assert float(res.cameras[0].parameters()["aspect"]) == pytest.approx(PAL_ASPECT)
    assert "lay the tape" in res.warnings[0]


def test_misread_graduations_are_flagged_and_excluded() -> None:
    truth, rng = _truth(7)
    tape = synthetic_tape(truth, tape_lines(truth, rng), rng, n_misread=3)
    with pytest.warns(CalibrationWarning, match="off its line; excluded"):
        res = calibrate_tape(tape.marks, default_rig().cameras)
    assert set(np.flatnonzero(~res.inlier)) == set(tape.misread.tolist())
    _check(res.cameras, truth, res.uncertainty)
    # 1 mm misreading is 10 px at 0.1 mm/px
    assert np.all(np.linalg.norm(res.residual_px[tape.misread], axis=1) > 8.0)


def test_covariance_matches_the_scatter_of_repeated_calibrations() -> None:
    truth, rng = _truth(8)
    lines = tape_lines(truth, rng)
    errs, sds = [], []
    for seed in range(40):
        r = np.random.default_rng(100 + seed)
        tape = synthetic_tape(truth, lines, r)
        res = _quiet(tape.marks, default_rig().cameras)
        c = res.cameras[1]
        errs.append(
            [
                c.parameters()["scale_m_per_px"],
                c.origin_m[0],
                c.origin_m[1],
                c.parameters()["yaw_rad"],
            ]
        )
        u = res.uncertainty
        sds.append(
            [
                u["cameras[1].scale_m_per_px"],
                u["cameras[1].origin_m[0]"],
                u["cameras[1].origin_m[1]"],
                u["cameras[1].yaw_rad"],
            ]
        )
    ratio = np.std(np.array(errs, dtype=float), axis=0) / np.mean(sds, axis=0)
    # 40 samples estimate a sigma to about 11 %; honest covariances give ratios near 1
    assert np.all((ratio > 0.7) & (ratio < 1.4)), ratio


# --------------------------------------------------------------------------- bad input


def _marks(**overrides: object) -> TapeMarks:
    base: dict[str, object] = {
        "placement": ["a"] * 6,
        "camera": ["left"] * 3 + ["right"] * 3,
        "u_px": [10.0, 20.0, 30.0, 10.0, 20.0, 30.0],
        "v_px": [100.0, 100.0, 100.0, 120.0, 120.0, 120.0],
        "reading_m": [0.100, 0.101, 0.102, 0.580, 0.581, 0.582],
    }
    base.update(overrides)
    return TapeMarks(**base)  # type: ignore[arg-type]


def test_nan_in_marks_is_an_input_error() -> None:
    with pytest.raises(InputError, match="marks v_px: NaN or infinite value at index 2"):
        _marks(v_px=[100.0, 100.0, np.nan, 120.0, 120.0, 120.0])


def test_mismatched_columns_are_an_input_error() -> None:
    with pytest.raises(InputError, match="marks reading_m: expected shape"):
        _marks(reading_m=[0.1, 0.2])


def test_unknown_camera_name_lists_the_rig_cameras() -> None:
    marks = _marks(camera=["left"] * 3 + ["middle"] * 3)
    with pytest.raises(
        InputError, match=r"camera 'middle' is not in the rig; cameras are \['left', 'right'\]"
    ):
        calibrate_tape(marks, default_rig().cameras)


def test_too_few_marks_in_a_camera_says_how_to_fix_it() -> None:
    marks = _marks(
        camera=["left"] * 4 + ["right"] * 2,
        u_px=[10.0, 20.0, 30.0, 40.0, 20.0, 30.0],
        reading_m=[0.100, 0.101, 0.102, 0.103, 0.581, 0.582],
    )
    with pytest.raises(
        CalibrationError, match="camera 'right' has 2 marks, at least 3 are needed; lay the tape"
    ):
        calibrate_tape(marks, default_rig().cameras)


def test_duplicate_marks_are_named() -> None:
    marks = _marks(
        u_px=[10.0, 20.0, 20.0, 10.0, 20.0, 30.0], reading_m=[0.1, 0.101, 0.101, 0.58, 0.581, 0.582]
    )
    with pytest.raises(
        InputError, match="rows 1 and 2: placement 'a', camera 'left' has the same mark twice"
    ):
        calibrate_tape(marks, default_rig().cameras)
    marks = _marks(u_px=[10.0, 20.0, 20.0, 10.0, 20.0, 30.0])
    with pytest.raises(InputError, match="two different readings at the same pixel"):
        calibrate_tape(marks, default_rig().cameras)


def test_a_camera_no_placement_links_is_an_error() -> None:
    marks = _marks(placement=["a"] * 3 + ["b"] * 3)
    with pytest.raises(
        CalibrationError,
        match="no tape placement links camera 'right' to camera 'left'; lay the tape so that "
        "it crosses both views",
    ):
        calibrate_tape(marks, default_rig().cameras)


def test_a_camera_with_one_reading_has_no_scale() -> None:
    marks = _marks(
        placement=["a", "a", "a", "a", "b", "c"],
        reading_m=[0.100, 0.101, 0.102, 0.580, 0.581, 0.582],
    )
    with pytest.raises(
        CalibrationError, match="camera 'right' has no placement with two different readings"
    ):
        calibrate_tape(marks, default_rig().cameras)


def test_marks_read_from_a_csv_file_calibrate(tmp_path: Path) -> None:
    # a marks file (visiodometry.datasets.marks: numbered placements), read back, calibrates as it
    # is
    from visiodometry.datasets.marks import read_marks, write_marks

    truth, rng = _truth(9)
    tape = synthetic_tape(truth, tape_lines(truth, rng), rng)
    m = tape.marks
    numbered = [str(int(str(p)[1:])) for p in m.placement]  # "p3" -> "3"
    write_marks(tmp_path / "marks.csv", TapeMarks(numbered, m.camera, m.u_px, m.v_px, m.reading_m))
    res = _quiet(read_marks(tmp_path / "marks.csv"), default_rig().cameras)
    _check(res.cameras, truth, res.uncertainty)
    with pytest.raises(InputError, match="tape marks: expected the columns placement, camera"):
        calibrate_tape(object(), default_rig().cameras)  # type: ignore[arg-type]
