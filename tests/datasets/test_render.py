"""The simulator's ground texture and camera rendering: determinism, statistics, geometry
and sub-pixel accuracy.

The shift estimator reaches about 0.02 px, so rendering must not bias shifts by more than
about 0.01 px. The reference here is a Lucas-Kanade fit with Fourier interpolation: for a
band-limited image it recovers a pure translation to about 1e-4 px, so whatever it finds
beyond that is the renderer's own error.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy import ndimage

from visiodometry.core import se2
from visiodometry.core.errors import ConfigError
from visiodometry.core.rig import default_rig
from visiodometry.datasets.simulator.camera import (
    CameraRenderer,
    Sensor,
    SensorModel,
    blur_kernel,
    image_motion_px,
)
from visiodometry.datasets.simulator.ground import GroundTexture

RIG = default_rig()
CAM = RIG.cameras[0]


def fourier_shift(img: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``img`` displaced by ``s`` (u, v) pixels: ``out(u) = img(u - s)``."""
    h, w = img.shape
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.fftfreq(w)[None, :]
    return np.real(np.fft.ifft2(np.fft.fft2(img) * np.exp(-2j * np.pi * (fx * s[0] + fy * s[1]))))


def translation_between(a: np.ndarray, b: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Shift ``s`` with ``b(u) = a(u - s)``, refined from ``start`` (Lucas-Kanade)."""
    s = np.array(start, dtype=float)
    m = 32  # keep clear of the borders, where the Fourier shift wraps around
    for _ in range(6):
        a_s = fourier_shift(a, s)
        gy, gx = np.gradient(a_s)
        r = (b - a_s)[m:-m, m:-m].ravel()
        J = np.stack([-gx[m:-m, m:-m].ravel(), -gy[m:-m, m:-m].ravel()], axis=1)
        s = s + np.linalg.lstsq(J, r, rcond=None)[0]
    return s


# --------------------------------------------------------------------------- ground


def test_ground_is_deterministic_by_seed_and_consistent_across_tiles() -> None:
    g1 = GroundTexture("carpet", seed=4)
    g2 = GroundTexture("carpet", seed=4)
    g3 = GroundTexture("carpet", seed=5)
    a = g1.region(-300, 1000, 700, 400)
    np.testing.assert_array_equal(a, g2.region(-300, 1000, 700, 400))
    assert not np.allclose(a, g3.region(-300, 1000, 700, 400))
    # an overlapping window agrees texel for texel (tiles are assembled, not re-rendered)
    b = g1.region(-100, 1100, 300, 200)
    np.testing.assert_array_equal(b, a[100:300, 200:500])
    # regenerating a tile after it left the cache gives the same texels
    small = GroundTexture("carpet", seed=4, cache_tiles=2)
    t = small.tile_at(7, -3).copy()
    for i in range(5):
        small.tile_at(i, 0)
    np.testing.assert_array_equal(t, small.tile_at(7, -3))


def test_variance_preserving_blend_keeps_contrast_at_the_seams() -> None:
    # Blend zones (next to tile edges) and patch centres must have the same spread: a
    # plain cross-fade of independent patches would lose up to 1 - 1/sqrt(2) = 29% there.
    g = GroundTexture("gravel", seed=1)
    T, L = g.tile, g.overlap
    seam, centre = [], []
    for ti in range(12):
        tile = g.tile_at(ti, 3)
        seam.append(tile[L + 4 : T - L - 4, : L // 2].std())
        centre.append(tile[L + 4 : T - L - 4, L + 4 : T - L - 4].std())
    ratio = float(np.mean(seam) / np.mean(centre))
    assert 0.85 < ratio < 1.15, ratio


def test_no_repeat_within_20_m() -> None:
    g = GroundTexture("gravel", seed=2)
    # Patch cuts of nodes on a 20 m x 20 m grid (every 7th node) are spread over the
    # possible cuts, with no period: duplicates no more often than chance.
    n_nodes = int(20.0 / (g.tile * g.texel_m))
    idx = range(0, n_nodes, 7)
    keys = [g.patch_params(a, b) for a in idx for b in idx]
    assert len(set(keys)) > 0.95 * len(keys)
    # A camera view's worth of ground (25.6 mm square) appears nowhere else: its normalised
    # cross-correlation with 10 cm x 10 cm areas 2-10 m away stays far below 1. (Smaller
    # pieces of one 5 cm photograph necessarily recur, turned and blended differently.)
    sample = g.region(5000, 5000, 512, 512)
    for k in range(3):
        far = g.region(45000 + k * 70000, 5000 + k * 30000, 2048, 2048)
        ncc = cv2.matchTemplate(far, sample, cv2.TM_CCOEFF_NORMED)
        assert float(ncc.max()) < 0.4
    near = g.region(4900, 4900, 800, 800)
    assert float(cv2.matchTemplate(near, sample, cv2.TM_CCOEFF_NORMED).max()) > 0.999


def test_a_frame_does_not_depend_on_the_frames_rendered_before_it() -> None:
    # A renderer reuses the ground window of earlier frames. The frame must come out the same,
    # bit for bit, as from a window made for it alone (at these two poses it differed by one
    # float32 step in one pixel while the warp's origin was the reused window's corner).
    g = GroundTexture("carpet", seed=3)
    for pose, d in (
        ((-0.05665856467284369, 1.557951337396001, 2.7271758421328762), -0.004),
        ((0.8336750276554641, 1.156618494820584, 1.8799062969936164), 0.004),
    ):
        T = se2.compose(np.array(pose), RIG.T_robot_vis)
        fresh = CameraRenderer(CAM, g)
        alone = fresh.ideal(T)
        r = CameraRenderer(CAM, g)
        r.ideal(se2.compose(T, np.array([d, d, 0.0])))  # 4 mm away: a window that holds T's
        window = r._window
        np.testing.assert_array_equal(r.ideal(T), alone)
        assert r._window is window and r._win_origin != fresh._win_origin  # reused, not alike


def test_carpet_is_plain_and_low_contrast_like_the_papers() -> None:
    g = GroundTexture("carpet", seed=0)
    r = CameraRenderer(CAM, g)
    stds = [float(r.ideal(np.array([0.1 * i, 0.05 * i, 0.3 * i])).std() * 255) for i in range(6)]
    assert 1.5 < float(np.mean(stds)) < 3.5, stds
    frame = Sensor(SensorModel(), 256, 256, seed=0, index=0).expose(
        r.ideal(np.zeros(3)), t_s=0.0, frame=0
    )
    assert 90 < float(frame.mean()) < 140
    assert 1.5 < float(frame.std()) < 4.5


def test_unknown_ground_kind_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="unknown kind 'lava'"):
        GroundTexture("lava")


# --------------------------------------------------------------------------- rendering


@pytest.mark.parametrize("kind", ["carpet", "gravel"])
def test_rendered_translation_matches_rig_geometry_without_bias(kind: str) -> None:
    # Pure translations of V (sub-pixel parts spread over the pixel): the rendered frames
    # must be displaced by exactly Camera.shift_for_motion. Tolerance 0.005 px, half the
    # 0.01 px budget; 2 px motion blur in both frames must not change that.
    g = GroundTexture(kind, seed=3)
    r = CameraRenderer(CAM, g)
    rng = np.random.default_rng(1)
    T0 = np.array([0.31, -0.12, 0.7])
    for blur in (0.0, 2.0):
        errs = []
        for _ in range(6):
            mv = np.array([rng.uniform(-2e-3, 2e-3), rng.uniform(-2e-3, 2e-3), 0.0])
            T1 = se2.compose(T0, mv)
            s_true = CAM.shift_for_motion(mv)
            blur_px = blur * s_true / np.linalg.norm(s_true)
            a = r.ideal(T0, motion_px=blur_px).astype(np.float64)
            b = r.ideal(T1, motion_px=blur_px).astype(np.float64)
            errs.append(translation_between(a, b, np.round(s_true)) - s_true)
        assert np.abs(errs).max() < 0.005, (kind, blur, np.abs(errs).max())


def test_rendered_rotation_matches_rig_geometry() -> None:
    # With rotation, frame k+1 at pixel u shows the ground point that frame k shows at
    # vis_to_pixel(motion * pixel_to_vis(u)) (the rig's maps, mirror and PAL aspect
    # included). Sampling frame k there (cubic spline) must reproduce frame k+1; a
    # residual translation of the whole warp would show up in the fit below.
    g = GroundTexture("gravel", seed=5)
    r = CameraRenderer(CAM, g)
    T0 = np.array([-0.4, 0.2, -1.1])
    mv = np.array([1.7e-3, -0.9e-3, np.radians(0.8)])
    a = r.ideal(T0).astype(np.float64)
    b = r.ideal(se2.compose(T0, mv)).astype(np.float64)
    v, u = np.mgrid[0:256, 0:256].astype(float)
    uv = np.stack([u, v], axis=-1)
    p1 = CAM.pixel_to_vis(uv)
    c, s = np.cos(mv[2]), np.sin(mv[2])
    p0 = np.stack(
        [mv[0] + c * p1[..., 0] - s * p1[..., 1], mv[1] + s * p1[..., 0] + c * p1[..., 1]], -1
    )
    w = CAM.vis_to_pixel(p0)
    warped = ndimage.map_coordinates(a, [w[..., 1], w[..., 0]], order=3, mode="nearest")
    gy, gx = np.gradient(warped)
    m = 40
    sl = (slice(m, -m), slice(m, -m))
    res = (b - warped)[sl].ravel()
    J = np.stack([gx[sl].ravel(), gy[sl].ravel()], axis=1)
    delta = np.linalg.lstsq(J, res, rcond=None)[0]
    assert np.abs(delta).max() < 0.005, delta
    assert res.std() < 0.03 * b[sl].std()


def test_tilt_bends_the_view_only_away_from_the_centre() -> None:
    g = GroundTexture("gravel", seed=6)
    flat = CameraRenderer(CAM, g)
    tilted = CameraRenderer(CAM, g, tilt_rad=(np.radians(3.0), 0.0))
    M0 = flat.pixel_to_world_matrix(np.zeros(3))
    M1 = tilted.pixel_to_world_matrix(np.zeros(3))

    def world(M: np.ndarray, uv: tuple[float, float]) -> np.ndarray:
        q = M @ np.array([uv[0], uv[1], 1.0])
        return q[:2] / q[2]

    centre = (127.5, 127.5)
    np.testing.assert_allclose(world(M0, centre), world(M1, centre), atol=1e-12)
    # at the edge, 128 px off-centre: scale changes by about 128 * tan(3 deg) / f_px
    d0 = world(M0, (255.0, 127.5)) - world(M0, centre)
    d1 = world(M1, (255.0, 127.5)) - world(M1, centre)
    f_px = 0.5 / np.sqrt(abs(np.linalg.det(CAM.pixel_to_ground)))  # height / pixel size
    expected = 127.5 * np.tan(np.radians(3.0)) / f_px
    assert np.linalg.norm(d1) / np.linalg.norm(d0) == pytest.approx(1 / (1 + expected), rel=1e-6)


def test_tilted_view_agrees_at_the_centre_and_bends_at_the_edges() -> None:
    g = GroundTexture("gravel", seed=6)
    T = np.array([0.2, -0.3, 0.4])
    flat = CameraRenderer(CAM, g).ideal(T).astype(float)
    tilted = (
        CameraRenderer(CAM, g, tilt_rad=(np.radians(4.0), np.radians(-3.0))).ideal(T).astype(float)
    )
    centre = np.abs(flat - tilted)[120:136, 120:136].mean()
    corner = np.abs(flat - tilted)[:16, :16].mean()
    assert centre < 0.1 * corner


def test_blur_kernel_is_symmetric_and_normalised() -> None:
    k = blur_kernel((3.3, -1.2))
    assert k is not None
    assert k.sum() == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(k, k[::-1, ::-1], atol=1e-7)  # zero phase: no shift
    assert blur_kernel((0.01, 0.0)) is None


def test_image_motion_is_the_scene_origin_path() -> None:
    T = np.array([0.2, 0.1, 0.3])
    step = np.array([0.4e-3, 0.0, 0.0])  # V moves 0.4 mm along its x during the exposure
    b = image_motion_px(CAM, se2.compose(T, -step), T, se2.compose(T, step))
    np.testing.assert_allclose(b, CAM.shift_for_motion(2 * step), atol=1e-9)


def test_sensor_noise_matches_its_model_and_is_seeded() -> None:
    model = SensorModel(read_noise_dn=0.8, shot_noise_dn=0.01, gain_drift=0.0)
    sensor = Sensor(model, 256, 256, seed=9, index=1)
    flat = np.full((256, 256), 0.5, dtype=np.float32)
    f1 = sensor.expose(flat, t_s=0.0, frame=3).astype(float)
    f2 = sensor.expose(flat, t_s=0.0, frame=3).astype(float)
    f3 = sensor.expose(flat, t_s=0.0, frame=4).astype(float)
    np.testing.assert_array_equal(f1, f2)
    assert not np.array_equal(f1, f3)
    expected = np.sqrt(0.8**2 + 0.01 * 127.5)
    # quantisation to integers adds 1/12 DN^2
    assert f1.std() == pytest.approx(np.sqrt(expected**2 + 1 / 12), rel=0.03)
    assert f1.mean() == pytest.approx(127.5, abs=0.05)


def test_lighting_changes_slowly() -> None:
    model = SensorModel(gain_drift=0.05, gain_period_s=30.0)
    gains = np.array([model.gain(t, 0.3) for t in np.arange(0.0, 30.0, 0.04)])
    assert gains.max() - gains.min() == pytest.approx(0.1, abs=1e-3)
    assert np.abs(np.diff(gains)).max() < 0.05 * 2 * np.pi * 0.04 / 30.0 + 1e-12


def content_rotation(mv: np.ndarray) -> float:
    """Rotation (u towards v) of the image content between frames, from the rig's maps."""
    p = CAM.pixel_to_vis(np.array([[100.0, 128.0], [156.0, 128.0]]))  # two points, frame k+1
    c, s = np.cos(mv[2]), np.sin(mv[2])
    q = np.stack([mv[0] + c * p[:, 0] - s * p[:, 1], mv[1] + s * p[:, 0] + c * p[:, 1]], -1)
    a = CAM.vis_to_pixel(q)  # the same ground points in frame k
    b = np.array([[100.0, 128.0], [156.0, 128.0]])
    da, db = a[1] - a[0], b[1] - b[0]
    return float(np.arctan2(db[1], db[0]) - np.arctan2(da[1], da[0]))


@pytest.mark.parametrize(("kind", "rms_px"), [("gravel", 0.03), ("carpet", 0.06)])
def test_tracker_recovers_the_rig_geometry_shift(kind: str, rms_px: float) -> None:
    # Simulated frame pairs as the simulator makes them (motion blur, sensor noise, lighting)
    # under random motions of up to 2 mm (shifts up to about 22 px, the range the estimator's
    # accuracy is stated for) and 1 degree: the shift estimator's result, taken at the image
    # centre, agrees with Camera.shift_for_motion of the true V motion to the estimator's
    # stated accuracy (README: 0.022 px RMS on photos, 0.059 px on carpet).
    from visiodometry.vision.shifts import estimate_shift

    g = GroundTexture(kind, seed=8)
    r = CameraRenderer(CAM, g)
    sensor = Sensor(SensorModel(), 256, 256, seed=8, index=0)
    rng = np.random.default_rng(2)
    errs = []
    for k in range(24):
        T0 = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-np.pi, np.pi)])
        d, heading = rng.uniform(0.2e-3, 2e-3), rng.uniform(-np.pi, np.pi)
        mv = np.array([d * np.cos(heading), d * np.sin(heading), np.radians(rng.uniform(-1, 1))])
        T1 = se2.compose(T0, mv)
        expected = CAM.shift_for_motion(mv)
        blur = 0.15 * expected  # 4 ms of a 40 ms frame interval is open: 10% of the motion
        a = sensor.expose(r.ideal(T0, motion_px=blur), t_s=0.04 * k, frame=2 * k)
        b = sensor.expose(r.ideal(T1, motion_px=blur), t_s=0.04 * k + 0.04, frame=2 * k + 1)
        est = estimate_shift(a, b, max_shift_px=60)
        assert est.valid, est.reason
        errs.append(est.shift_at_centre(content_rotation(mv)) - expected)
    rms = float(np.sqrt(np.mean(np.sum(np.square(errs), axis=1) / 2)))
    print(f"{kind}: rendered-shift RMS error {rms:.4f} px per axis over {len(errs)} pairs")
    assert rms < rms_px, rms
