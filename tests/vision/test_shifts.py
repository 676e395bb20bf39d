"""Sub-pixel shift estimation: known shifts on real texture photos, rotation, bounds,
low texture, covariance honesty, streaming, threads and bad input."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from visiodometry.core.errors import InputError
from visiodometry.datasets.simulator import pairs
from visiodometry.datasets.simulator.pairs import PairSpec, render_pair, true_shift_at
from visiodometry.vision import shifts
from visiodometry.vision.shifts import ShiftTracker, _spectra, estimate_shift, paper_integer_shift

pytest.importorskip("skimage")


def _err(est: shifts.ShiftEstimate, spec: PairSpec) -> float:
    return float(np.hypot(*(est.shift_px - true_shift_at(spec, est.point_px))))


@pytest.mark.parametrize("texture", ["grass", "gravel", "brick"])
@pytest.mark.parametrize("shift", [(0.37, -0.81), (7.25, 3.5), (-13.6, 11.1), (19.5, 0.0)])
def test_known_subpixel_shift_on_photos(texture: str, shift: tuple[float, float]) -> None:
    # 1 grey level of noise on 8-bit frames: the tracker's RMS error is about 0.012 px
    # here (benchmark), so 0.06 px is about four standard deviations.
    spec = PairSpec(texture, shift, noise_dn=1.0, seed=3)
    est = estimate_shift(*render_pair(spec))
    assert est.valid, est.reason
    assert _err(est, spec) < 0.06
    # The reported uncertainty is of the right size: 0.0005-0.05 px (smaller shifts leave
    # more of the frame overlapping, and are both more accurate and reported so).
    assert 0.0005 < math.sqrt(est.cov_px2[0, 0]) < 0.05


def test_generator_interpolation_bias_below_5_millipixels() -> None:
    # Noise-free float frames rendered at 4x and at 8x oversampling must give the same
    # shift: the area-averaged warp no longer depends on the interpolation.
    ground = pairs.texture("gravel")
    s = np.array([5.37, -2.81])
    c = np.array([255.5, 255.5])
    diffs = []
    for frac in (0.0, 0.25, 0.5):
        shift = s + frac
        ests = []
        for U in (4, 8):
            a = pairs.render_frame(ground, centre_px=c + shift / 2, angle_rad=0.0, oversample=U)
            b = pairs.render_frame(ground, centre_px=c - shift / 2, angle_rad=0.0, oversample=U)
            ests.append(estimate_shift(a, b).shift_px)
        diffs.append(np.abs(ests[0] - ests[1]).max())
        # and both are close to the truth (estimator error included)
        assert np.abs(ests[1] - shift).max() < 0.02
    assert max(diffs) < 0.005


def test_rotation_is_measured_at_the_reported_point() -> None:
    # Under a 1 degree rotation the local displacement varies by 0.017 px per pixel across
    # the image: the estimate is the displacement at point_px (midpoint model), and
    # shift_at_centre recovers the centre's displacement given the rotation.
    for rot_deg in (1.0, -1.0):
        spec = PairSpec("brick", (10.0, -6.0), math.radians(rot_deg), noise_dn=1.0, seed=4)
        est = estimate_shift(*render_pair(spec))
        assert est.valid
        assert _err(est, spec) < 0.06
        centre = est.shift_at_centre(spec.rotation_rad)
        assert np.hypot(*(centre - np.array(spec.shift_px))) < 0.06
    # Without rotation the point does not matter.
    spec = PairSpec("brick", (10.0, -6.0), 0.0, noise_dn=1.0, seed=4)
    est = estimate_shift(*render_pair(spec))
    assert np.allclose(est.shift_at_centre(0.0), est.shift_px)


def test_true_shift_at_follows_the_midpoint_model() -> None:
    spec = PairSpec("gravel", (12.0, 5.0), math.radians(0.8))
    assert np.allclose(true_shift_at(spec, (0.0, 0.0)), spec.shift_px)
    # A point p off centre moves by about shift + theta J p.
    p = np.array([30.0, -20.0])
    approx = np.array(spec.shift_px) + spec.rotation_rad * np.array([-p[1], p[0]])
    assert np.allclose(true_shift_at(spec, p), approx, atol=0.01)


def _periodic(period: int = 16, seed: int = 0) -> np.ndarray:
    """Tiles repeating every ``period`` px (std 40 grey levels) over a faint photo (std 10),
    like a tiled floor: strongly periodic, but not exactly."""
    rng = np.random.default_rng(seed)
    tile = rng.uniform(60, 200, (period, period))
    reps = 512 // period
    photo = pairs.texture("gravel")
    return np.asarray(np.tile(tile, (reps, reps)) + 0.25 * (photo - photo.mean()))


def test_max_shift_bound_on_periodic_texture() -> None:
    ground = _periodic()
    # Content moving by 3 px also matches at 3 - 16 and 3 + 16 px: the bound decides.
    a = ground[40:296, 40:296].astype(np.float32)
    b = ground[40:296, 37:293].astype(np.float32)
    est = estimate_shift(a, b, max_shift_px=8.0)
    assert np.allclose(est.shift_px, (3.0, 0.0), atol=0.05)
    # A true shift of 19 px (period 16) beyond an 8 px bound: no valid shift is reported
    # (the only candidate, 3 px, does not match the faint aperiodic part), and a
    # prediction from odometry finds it.
    b19 = ground[40:296, 21:277].astype(np.float32)
    est = estimate_shift(a, b19, max_shift_px=8.0)
    assert not est.valid
    est = estimate_shift(a, b19, max_shift_px=24.0, predicted_shift_px=(18.0, 0.5))
    assert np.allclose(est.shift_px, (19.0, 0.0), atol=0.05)


def test_shift_beyond_bound_is_never_reported() -> None:
    spec = PairSpec("gravel", (18.0, 0.0), noise_dn=1.0)
    est = estimate_shift(*render_pair(spec), max_shift_px=6.0)
    assert not (est.valid and np.hypot(*est.shift_px) > 6.5)
    assert not est.valid


def test_constant_frames_are_flagged_invalid() -> None:
    flat = np.full((64, 64), 117, dtype=np.uint8)
    est = estimate_shift(flat, flat)
    assert not est.valid and "textureless" in est.reason
    assert np.all(np.isnan(est.shift_px))


@pytest.mark.parametrize("windows", ["aligned", "fixed"])
def test_a_frozen_camera_is_flagged(windows: str) -> None:
    # A stalled driver repeats its last image: bit-identical frames, or (re-encoded) frames
    # differing in a few pixels by a level. Those steps are invalid, "camera frozen", and
    # so is the first step after them (it pairs content older than its stamp says); then
    # the tracker goes on as before.
    a, b = render_pair(PairSpec("gravel", (6.0, -2.0), noise_dn=1.0, seed=5))
    nearly = b.copy()
    nearly[::10, ::10] ^= 1  # 1 % of the pixels one level off: far below any sensor noise
    c, d = render_pair(PairSpec("gravel", (6.0, -2.0), noise_dn=1.0, seed=6))
    t = ShiftTracker(windows=windows)
    t.push(a)
    first = t.push(b)
    assert first is not None and first.valid
    for repeat in (b, nearly, b):
        est = t.push(repeat)
        assert est is not None and not est.valid
        assert est.reason.startswith(shifts.FROZEN) and "repeats the previous" in est.reason
    est = t.push(c)
    assert est is not None and not est.valid and est.reason.startswith(shifts.FROZEN)
    est = t.push(d)
    assert est is not None and est.valid, est.reason
    assert np.abs(est.shift_px - (6.0, -2.0)).max() < 0.1
    # the test can be turned off
    off = ShiftTracker(windows=windows, frozen_grey=0.0)
    off.push(b)
    assert "frozen" not in off.push(b.copy()).reason  # type: ignore[union-attr]


def test_a_still_robot_with_a_live_camera_is_not_frozen() -> None:
    # Standing still, consecutive frames differ only by the sensor's noise: at the 0.5
    # grey levels RMS of a quiet 8-bit sensor (the simulator's is 0.6 read noise plus
    # shot noise) that is a mean absolute difference of about 0.5, ten times the
    # threshold. The step is a valid zero shift.
    for seed in range(4):
        a, b = render_pair(PairSpec("gravel", (0.0, 0.0), noise_dn=0.5, seed=seed))
        assert 0.3 < float(np.abs(a.astype(float) - b).mean()) < 0.7
        est = estimate_shift(a, b)
        assert est.valid, est.reason
        assert np.abs(est.shift_px).max() < 0.02


def test_pure_noise_is_flagged_invalid() -> None:
    rng = np.random.default_rng(1)
    for _ in range(5):
        a = np.clip(128 + rng.normal(0, 2, (128, 128)), 0, 255).astype(np.uint8)
        b = np.clip(128 + rng.normal(0, 2, (128, 128)), 0, 255).astype(np.uint8)
        est = estimate_shift(a, b)
        assert not est.valid
        assert "no distinct correlation peak" in est.reason
        assert est.quality < 10.0


def test_low_texture_carpet_is_valid_but_less_certain() -> None:
    spec = PairSpec("carpet", (4.3, -7.7), noise_dn=1.0, seed=2)
    carpet = estimate_shift(*render_pair(spec))
    gravel = estimate_shift(*render_pair(PairSpec("gravel", (4.3, -7.7), noise_dn=1.0)))
    assert carpet.valid
    assert _err(carpet, spec) < 0.25  # about 0.05 px RMS here
    assert carpet.quality < gravel.quality
    assert np.trace(carpet.cov_px2) > 2 * np.trace(gravel.cov_px2)


def test_covariance_is_honest_on_held_out_pairs() -> None:
    # Normalised squared errors e^T C^-1 e of an honest 2-D covariance average 2 with a
    # standard deviation of 2 / sqrt(n) (chi-square, 2 degrees of freedom): for n = 48
    # that is 0.29. The tolerance [1.2, 3.2] allows three of those either way plus the
    # known slight over-confidence under blur.
    nees = []
    for tex in ("grass", "brick", "carpet"):
        for spec in pairs.random_specs(tex, 16, seed=99):
            est = estimate_shift(*render_pair(spec))
            e = est.shift_px - true_shift_at(spec, est.point_px)
            nees.append(float(e @ np.linalg.solve(est.cov_px2, e)))
    assert 1.2 < float(np.mean(nees)) < 3.2


@pytest.mark.parametrize("windows", ["fixed", "aligned"])
def test_streaming_transforms_per_frame(monkeypatch: pytest.MonkeyPatch, windows: str) -> None:
    # Each frame is transformed once, in both modes. Fixed windows: its windowed spectrum
    # once, reused for both its pairs; aligned windows: windowed (in the frequency domain)
    # once per pair it is in, plus once more for the refinement of the first pair, whose
    # prediction (zero shift) was off by more than realign_px.
    frames = list(pairs.frame_sequence("gravel", 5, step_px=(2.5, -1.25)))
    transforms, spectra = [], []
    real_t, real_s = _spectra._transform, _spectra._spectrum

    def count_t(img: np.ndarray, geom: object) -> object:
        transforms.append(1)
        return real_t(img, geom)  # type: ignore[arg-type]

    def count_s(frame: object, geom: object, window: object = None) -> object:
        spectra.append(1)
        return real_s(frame, geom, window)  # type: ignore[arg-type]

    monkeypatch.setattr(_spectra, "_transform", count_t)
    monkeypatch.setattr(_spectra, "_spectrum", count_s)
    tracker = ShiftTracker(windows=windows)
    assert tracker.push(frames[0]) is None
    for f in frames[1:]:
        est = tracker.push(f)
        assert est is not None and est.valid
        assert np.allclose(est.shift_px, (2.5, -1.25), atol=0.05)
    n_pairs = len(frames) - 1
    assert len(transforms) == len(frames)
    assert len(spectra) == (len(frames) if windows == "fixed" else 2 * n_pairs + 2)
    tracker.reset()
    assert tracker.push(frames[0]) is None


def test_aligned_windows_remove_the_pull_towards_zero() -> None:
    # A fixed centred window weights content that moved by d by w(x) w(x + d) and pulls the
    # peak towards zero (modelled and removed only approximately); aligned windows weight
    # the same ground in both frames. Noise-free pairs of 30 px: the mean along-shift error
    # over 8 directions must be below 0.002 px (0.007 % of the shift) with aligned windows.
    errs = {"aligned": [], "fixed": []}
    for k in range(8):
        ang = k * math.pi / 4 + 0.2
        spec = PairSpec("gravel", (30 * math.cos(ang), 30 * math.sin(ang)), noise_dn=0.0, seed=k)
        a, b = render_pair(spec)
        for mode in errs:
            e = estimate_shift(a, b, windows=mode, max_shift_px=40)
            t = pairs.true_shift_at(spec, e.point_px)
            errs[mode].append(float(np.dot(e.shift_px - t, t) / np.linalg.norm(t)))
    assert abs(np.mean(errs["aligned"])) < 0.002, errs
    assert np.std(errs["aligned"]) < np.std(errs["fixed"])


def test_read_only_and_offset_frames_give_the_same_shift() -> None:
    # A frame may be a view of a read-only buffer (np.frombuffer, a read-only memory map);
    # a float frame may sit on a large offset (the mean is removed in float64).
    a, b = render_pair(PairSpec("gravel", (4.2, -2.6), noise_dn=1.0))
    for windows in ("aligned", "fixed"):
        ref = estimate_shift(a, b, windows=windows).shift_px
        ro = [np.frombuffer(x.tobytes(), np.uint8).reshape(x.shape) for x in (a, b)]
        assert not ro[0].flags.writeable
        assert np.array_equal(estimate_shift(*ro, windows=windows).shift_px, ref)
        off = [x.astype(np.float64) + 1e7 for x in (a, b)]
        assert np.allclose(estimate_shift(*off, windows=windows).shift_px, ref, atol=1e-4)
    # the paper's method takes float frames too
    as_float = paper_integer_shift(a.astype(np.float64), b.astype(np.float64))
    assert np.array_equal(as_float, paper_integer_shift(a, b))
    assert np.abs(as_float - (4.2, -2.6)).max() <= 1


@pytest.mark.parametrize("window", ["blackman", "none"])
def test_aligned_windows_of_other_kinds(window: str) -> None:
    # Any window kind applies in the frequency domain; aligned, a Blackman window is as
    # accurate as Hann, and even no window at all stays within a tenth of a pixel.
    for k, shift in enumerate([(6.3, -2.2), (-11.5, 4.75), (0.4, 14.2)]):
        spec = PairSpec("grass", shift, noise_dn=1.0, seed=k)
        est = estimate_shift(*render_pair(spec), window=window)
        assert est.valid
        err = np.abs(est.shift_px - true_shift_at(spec, est.point_px)).max()
        assert err < (0.02 if window == "blackman" else 0.1), (shift, err)


def test_dtypes_give_the_same_shift() -> None:
    a, b = render_pair(PairSpec("grass", (3.3, 1.1), noise_dn=1.0))
    ref = estimate_shift(a, b).shift_px
    for conv in (
        lambda x: x.astype(np.uint16) * 257,
        lambda x: x.astype(np.float32) / 255.0,
        lambda x: x.astype(np.float64),
        lambda x: x.astype(np.int64) - 128,
    ):
        assert np.allclose(estimate_shift(conv(a), conv(b)).shift_px, ref, atol=1e-3)


def test_two_trackers_in_two_threads_match_sequential() -> None:
    seqs = [
        list(pairs.frame_sequence("gravel", 6, step_px=(1.5, 2.0), seed=1)),
        list(pairs.frame_sequence("grass", 6, step_px=(-3.0, 0.5), seed=2)),
    ]

    def run(frames: list[np.ndarray], out: list[np.ndarray]) -> None:
        t = ShiftTracker()
        for f in frames:
            e = t.push(f)
            if e is not None:
                out.append(e.shift_px)

    seq_out: list[list[np.ndarray]] = [[], []]
    for i in (0, 1):
        run(seqs[i], seq_out[i])
    par_out: list[list[np.ndarray]] = [[], []]
    threads = [threading.Thread(target=run, args=(seqs[i], par_out[i])) for i in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i in (0, 1):
        assert np.allclose(np.array(seq_out[i]), np.array(par_out[i]))


def test_paper_integer_method_rounds() -> None:
    a, b = render_pair(PairSpec("gravel", (6.0, -3.0), noise_dn=0.5))
    assert np.array_equal(paper_integer_shift(a, b), [6.0, -3.0])


def test_non_square_and_odd_frames() -> None:
    ground = pairs.texture("gravel")
    s = np.array([2.4, -1.7])
    for size in ((320, 240), (201, 173)):
        a = pairs.render_frame(ground, centre_px=(255.5, 255.5), angle_rad=0.0, size_px=size)
        b = pairs.render_frame(
            ground, centre_px=np.array([255.5, 255.5]) - s, angle_rad=0.0, size_px=size
        )
        est = estimate_shift(a, b)
        assert est.valid and np.abs(est.shift_px - s).max() < 0.05


# ----------------------------------------------------------------------------- bad input


def test_frames_of_different_size_raise() -> None:
    t = ShiftTracker()
    t.push(np.zeros((64, 64), np.uint8) + 5)
    with pytest.raises(InputError, match="differs from the previous frame"):
        t.push(np.zeros((64, 80), np.uint8))
    # the state is kept: a frame of the old size still pairs with the first one
    assert t.push(np.zeros((64, 64), np.uint8) + 5) is not None


@pytest.mark.parametrize(
    ("frame", "match"),
    [
        (np.zeros((4, 64, 64), np.uint8), "2-D"),
        (np.zeros(64, np.uint8), "2-D"),
        (np.zeros((0, 64), np.uint8), "at least"),
        (np.zeros((8, 8), np.uint8), "at least"),
        (np.full((32, 32), np.nan), "NaN"),
        (np.full((32, 32), np.inf, np.float32), "NaN or infinite"),
        (np.full((32, 32), 2e30), "within"),
        (np.full((32, 32), -1e35, np.float32), "within"),
        (np.zeros((32, 32), complex), "uint8, uint16 or float"),
        (np.zeros((32, 32), dtype=object), "uint8, uint16 or float"),
        ("not an image", "2-D"),
    ],
)
def test_bad_frames_raise(frame: object, match: str) -> None:
    with pytest.raises(InputError, match=match):
        ShiftTracker().push(frame)  # type: ignore[arg-type]


def test_nan_in_one_pixel_raises() -> None:
    f = np.ones((32, 32))
    f[3, 4] = np.nan
    with pytest.raises(InputError, match="NaN"):
        ShiftTracker().push(f)


@pytest.mark.parametrize("pred", [(1.0,), (np.nan, 0.0), "x", (1, 2, 3)])
def test_bad_prediction_raises(pred: object) -> None:
    t = ShiftTracker()
    t.push(np.ones((32, 32)))
    with pytest.raises(InputError, match="predicted_shift_px"):
        t.push(np.ones((32, 32)), predicted_shift_px=pred)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "options",
    [
        {"max_shift_px": 0.5},
        {"max_shift_px": math.nan},
        {"search_radius_px": 0.0},
        {"weight_sigma": 0.0},
        {"weight_sigma": 0.8},
        {"window": "kaiser"},
        {"min_quality": math.nan},
        {"max_std_px": -1.0},
    ],
)
def test_bad_options_raise(options: dict[str, object]) -> None:
    with pytest.raises(InputError):
        ShiftTracker(**options)  # type: ignore[arg-type]


def test_prediction_outside_bound_is_invalid() -> None:
    a, b = render_pair(PairSpec("gravel", (2.0, 1.0)))
    est = estimate_shift(a, b, max_shift_px=10.0, predicted_shift_px=(40.0, 0.0))
    assert not est.valid and "farther than max_shift_px" in est.reason


def test_a_batch_holds_what_the_estimates_say_and_pickles() -> None:
    # ShiftTracker.track gives, block by block, the estimates push gives frame by frame:
    # valid ones with their shift, covariance and point, invalid ones with their quality
    # and reason, and no estimate for the first frame; the blocks survive a pipe (pickle).
    import pickle

    frames = list(pairs.frame_sequence("gravel", 5, step_px=(2.5, -1.25)))
    frames[3] = frames[2].copy()  # a repeated frame: invalid (camera frozen)
    one = ShiftTracker()
    ests = [one.push(f) for f in frames]
    blocks = list(ShiftTracker().track(enumerate(frames), block=2))
    assert [len(b) for b in blocks] == [2, 2, 1]
    rows = [pickle.loads(pickle.dumps(b)) for b in blocks]
    index = np.concatenate([b.index for b in rows])
    assert index.tolist() == list(range(len(frames)))
    for b in rows:
        for i, k in enumerate(b.index):
            est = ests[int(k)]
            if est is None:
                assert not b.valid[i] and np.isnan(b.quality[i]) and int(k) not in b.reasons
            elif est.valid:
                assert b.valid[i] and b.quality[i] == est.quality
                assert np.array_equal(b.shift_px[i], est.shift_px)
                assert np.array_equal(b.cov_px2[i], est.cov_px2)
                assert np.array_equal(b.point_px[i], est.point_px)
            else:
                assert not b.valid[i] and b.reasons[int(k)] == est.reason
                assert np.isnan(b.shift_px[i]).all() and np.array_equal(b.cov_px2[i], np.eye(2))
    assert sum(len(b.reasons) for b in rows) == 2  # the repeat and the step after it
