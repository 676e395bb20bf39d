"""Tape marks found in the simulator's tape images (``visiodometry.datasets.simulator.tape``).

The simulator knows the true marks (where each graduation's centre line meets the edge,
projected through the true camera) and notes the reading nearest each image centre, as a
person would. Tolerance: over 128 images of 8 rigs (3053 marks) the detector's marks were
off by 0.043 px RMS, 0.21 px at most (carpet). That is the simulator's own precision: it
anti-aliases with 4 x 4 point samples per pixel, so a graduation parallel to the pixel grid
has its edges on a quarter-pixel grid and its centre up to 1/8 px from where it should be
(and blurs after sampling, which no optics do). On lines of exact pixel coverage the
detector is within 0.006 px. Tests allow 0.07 px RMS and 0.25 px for any mark; on textured
ground (whose contrast varies along the edge) 0.12 px RMS and 0.4 px. Every reading must
be exact.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from visiodometry.calibration.tape import calibrate_tape
from visiodometry.calibration.tape_detect import detect_marks, detect_tape
from visiodometry.calibration.tape_profiles import _levenberg_marquardt_batch, _solve_small
from visiodometry.core.errors import CalibrationError, InputError
from visiodometry.core.rig import Camera, Rig, default_rig
from visiodometry.datasets.simulator.calibration_drive import perturbed_rig
from visiodometry.datasets.simulator.tape import TapeStyle, default_placements, render_tape_views

NOMINAL = default_rig()


def _errors(views: object, nominal: Rig) -> tuple[np.ndarray, int, int]:
    """Mark errors (px) of every image with a tape; counts of wrong readings and marks."""
    errs: list[float] = []
    wrong = 0
    m = views.marks  # type: ignore[attr-defined]
    for p in range(views.images.shape[0]):  # type: ignore[attr-defined]
        for c, cam in enumerate(nominal.cameras):
            known = views.centre_reading_m[p, c]  # type: ignore[attr-defined]
            if not math.isfinite(known):
                continue
            det = detect_tape(views.images[p, c], cam, known)  # type: ignore[attr-defined]
            sel = (m.placement == str(p)) & (m.camera == cam.name)
            truth = {round(r * 1e4): uv for r, uv in zip(m.reading_m[sel], m.uv_px[sel])}
            assert np.all(np.diff(det.reading_m) > 0)
            for uv, r in zip(det.uv_px, det.reading_m):
                key = round(r * 1e4)
                if key in truth:
                    errs.append(float(np.hypot(*(uv - truth[key]))))
                else:
                    wrong += 1
    return np.array(errs), wrong, len(m)


@pytest.fixture(scope="module")
def tape_views() -> tuple[Rig, object]:
    """A perturbed rig and its images of the simulator's default placements (6 across both
    views, 2 per camera at 45 and -30 degrees to them)."""
    truth = perturbed_rig(NOMINAL, np.random.default_rng(2))
    return truth, render_tape_views(truth, seed=2)


def test_marks_and_readings_match_the_simulators_truth(tape_views: tuple[Rig, object]) -> None:
    _, views = tape_views
    errs, wrong, total = _errors(views, NOMINAL)
    assert wrong == 0
    assert len(errs) > 0.93 * total  # marks right at the image border may be missed
    assert np.sqrt(np.mean(errs**2)) < 0.07 and errs.max() < 0.25, (errs.mean(), errs.max())


def test_detected_marks_calibrate_the_cameras(tape_views: tuple[Rig, object]) -> None:
    truth, views = tape_views
    n_p, n_c = views.images.shape[:2]  # type: ignore[attr-defined]
    marks, notes = detect_marks(
        [views.images[p, c] for p in range(n_p) for c in range(n_c)],  # type: ignore[attr-defined]
        [NOMINAL.cameras[c] for _ in range(n_p) for c in range(n_c)],
        [views.centre_reading_m[p, c] for p in range(n_p) for c in range(n_c)],  # type: ignore[attr-defined]
        [p for p in range(n_p) for _ in range(n_c)],
    )
    # the single-camera placements leave the other camera's image empty: skipped, said so
    assert sum("no reading noted" in n for n in notes) == int(
        np.sum(~np.isfinite(views.centre_reading_m))
    )
    res = calibrate_tape(marks, NOMINAL.cameras, estimate_aspect=True)
    assert res.aspect_estimated == (True, True) and res.residual_stats()["outliers"] == 0
    for got, want in zip(res.cameras, truth.cameras):
        g, w = got.parameters(), want.parameters()
        assert abs(g["scale_m_per_px"] / w["scale_m_per_px"] - 1) < 2e-4  # type: ignore[operator]
        assert abs(float(g["aspect"]) - float(w["aspect"])) < 5e-4
    assert np.hypot(*(res.cameras[1].origin_m - truth.cameras[1].origin_m)) < 2e-4
    dyaw = float(res.cameras[1].parameters()["yaw_rad"]) - float(
        truth.cameras[1].parameters()["yaw_rad"]
    )
    assert abs(dyaw) < math.radians(0.02)
    # 0.15 px is what the tape solver's tests assume; the detector does better
    assert res.sigma_px < 0.08


def test_an_unmirrored_camera_reads_the_other_way() -> None:
    cams = tuple(
        Camera.from_parameters(
            c.name,
            scale_m_per_px=1.0e-4,
            aspect=float(c.parameters()["aspect"]),
            mirrored=False,
            origin_m=c.origin_m,
        )
        for c in NOMINAL.cameras
    )
    rig = NOMINAL.with_values(cameras=cams)
    views = render_tape_views(rig, seed=3, placements=default_placements(rig, seed=3)[:2])
    errs, wrong, _ = _errors(views, rig)
    assert wrong == 0 and np.sqrt(np.mean(errs**2)) < 0.07
    # and read through the mirrored model the same images give reversed readings: wrong ones
    det_m = detect_tape(views.images[0, 0], NOMINAL.cameras[0], views.centre_reading_m[0, 0])
    det_u = detect_tape(views.images[0, 0], cams[0], views.centre_reading_m[0, 0])
    np.testing.assert_allclose(det_m.edge_direction_px, -det_u.edge_direction_px, atol=1e-9)


@pytest.mark.parametrize("ground", ["concrete", "grass"])
def test_textured_ground(ground: str) -> None:
    if ground == "grass":
        pytest.importorskip("skimage")  # the grass photograph comes from scikit-image
    truth = perturbed_rig(NOMINAL, np.random.default_rng(4))
    placements = default_placements(truth, seed=4)
    views = render_tape_views(
        truth, seed=4, ground=ground, placements=placements[:2] + placements[6:7]
    )
    errs, wrong, _ = _errors(views, NOMINAL)
    assert wrong == 0
    assert np.sqrt(np.mean(errs**2)) < 0.12 and errs.max() < 0.4, (errs.mean(), errs.max())


def test_a_wrong_note_is_corrected_by_the_long_graduations() -> None:
    views = render_tape_views(NOMINAL, seed=5, placements=default_placements(NOMINAL, seed=5)[:1])
    known = views.centre_reading_m[0, 0]
    good = detect_tape(views.images[0, 0], NOMINAL.cameras[0], known)
    assert np.sum(good.length_class == 10) >= 2 and np.sum(good.length_class == 5) >= 2
    off = detect_tape(views.images[0, 0], NOMINAL.cameras[0], known + 1e-3)
    np.testing.assert_allclose(off.reading_m, good.reading_m, atol=1e-12)
    assert any("corrected" in n for n in off.notes)


def test_no_tape_is_said_clearly() -> None:
    views = render_tape_views(NOMINAL, seed=6, placements=default_placements(NOMINAL, seed=6)[6:7])
    assert not math.isfinite(views.centre_reading_m[0, 1])  # the right camera sees no tape
    with pytest.raises(CalibrationError, match=r"tape detection: image \(right\): no tape found"):
        detect_tape(views.images[0, 1], NOMINAL.cameras[1], 1.0)
    with pytest.raises(CalibrationError, match="no tape found: the image is uniform"):
        detect_tape(np.full((256, 256), 90, np.uint8), NOMINAL.cameras[0], 1.0)
    with pytest.raises(CalibrationError, match="no tape found in any of the 1 images"):
        detect_marks([views.images[0, 1]], [NOMINAL.cameras[1]], [1.0], [0])


def test_a_tape_without_graduations_is_not_a_tape_measure() -> None:
    plain = TapeStyle(line_brightness=TapeStyle().tape_brightness)
    views = render_tape_views(
        NOMINAL, seed=7, placements=default_placements(NOMINAL, seed=7)[:1], style=plain
    )
    with pytest.raises(CalibrationError, match="no edge with graduations is in view"):
        detect_tape(views.images[0, 0], NOMINAL.cameras[0], 0.5)


def test_bad_input() -> None:
    cam = NOMINAL.cameras[0]
    with pytest.raises(InputError, match="the image is 100x80, camera 'left' is 256x256"):
        detect_tape(np.zeros((80, 100)), cam, 0.5)
    with pytest.raises(InputError, match=r"expected a grey image \(H, W\)"):
        detect_tape(np.zeros(256), cam, 0.5)
    with pytest.raises(InputError, match="known_reading_m: NaN or infinite value"):
        detect_tape(np.zeros((256, 256)), cam, float("nan"))
    with pytest.raises(InputError, match="one camera, reading and placement per image"):
        detect_marks([np.zeros((256, 256))], [cam, cam], [0.5], [0])
    with pytest.raises(InputError, match="pitch_m: expected a positive number"):
        detect_tape(np.zeros((256, 256)), cam, 0.5, pitch_m=0.0)


def test_side_by_side_fits_are_the_fits_one_at_a_time() -> None:
    # All graduations of an image are fitted side by side; each line must still damp,
    # accept its steps and stop on its own, exactly as if fitted alone. A loose stopping
    # tolerance leaves each fit short of the truth, where it stops depending on its own
    # path: a shared damping or a shared stop would show.
    x = np.linspace(0.0, 4.0, 30)
    truth = np.array([[1.0, 0.5], [2.0, 1.5], [0.5, 3.0], [1.5, 0.8]])
    start = np.array([[1.0, 0.5], [1.0, 0.2], [3.0, 0.5], [0.2, 4.0]])  # the first: exact
    y = truth[:, :1] * np.exp(-truth[:, 1:] * x)

    def fit(which: np.ndarray) -> np.ndarray:
        def residual(idx: np.ndarray, ab: np.ndarray) -> np.ndarray:
            model = ab[..., :1] * np.exp(-ab[..., 1:] * x)
            return np.asarray(model - y[which[idx], None])

        def small(idx: np.ndarray, d: np.ndarray) -> np.ndarray:
            return np.asarray(np.max(np.abs(d), axis=1) < 1e-2)

        return _levenberg_marquardt_batch(residual, start[which], np.array([1e-7, 1e-7]), tol=small)

    together = fit(np.arange(len(truth)))
    alone = np.concatenate([fit(np.array([i])) for i in range(len(truth))])
    np.testing.assert_allclose(together, alone, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(together[0], truth[0])  # no step improves on the truth
    assert np.all(np.abs(together - truth) < 0.05)  # close, not converged: the test bites
    assert np.any(np.abs(together - truth) > 1e-6)


def test_a_singular_system_stops_only_its_own_fit() -> None:
    M = np.array([[[2.0, 0.0], [0.0, 4.0]], [[1.0, 1.0], [1.0, 1.0]], [[1.0, 0.5], [0.5, 1.0]]])
    b = np.array([[2.0, 2.0], [1.0, 1.0], [1.5, 1.5]])
    x, singular = _solve_small(M, b)
    np.testing.assert_array_equal(singular, [False, True, False])
    np.testing.assert_allclose(x[[0, 2]], [[1.0, 0.5], [1.0, 1.0]], atol=1e-12)
