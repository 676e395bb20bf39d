"""The compiled inner loops of the shift tracker against plain numpy on the same inputs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from visiodometry.datasets.simulator import pairs
from visiodometry.vision import _kernels
from visiodometry.vision.shifts import _geometry, _spectra, _windows, estimate_shift


def _frame_and_geometry(h: int = 256, w: int = 256, sigma: float = 0.07) -> tuple:
    img = pairs.texture("gravel")[:h, :w].astype(np.float32)
    geom = _geometry._geometry(h, w, "hann", sigma)
    return img, geom


def _half_plane(X: np.ndarray) -> np.ndarray:
    return X.view(np.complex64)


def _periodic_window(kind: str, n: int, c: float) -> np.ndarray:
    """The window of ``kind`` peaking at pixel ``c``, by its cosine series in space."""
    a = _windows._SERIES[kind]
    x = np.arange(n)
    return a[0] + sum(2 * a[m] * np.cos(2 * np.pi * m * (x - c) / n) for m in range(1, len(a)))


@pytest.mark.parametrize(
    ("shape", "kind", "p"),
    [
        ((256, 256), "hann", (21, -3)),
        ((240, 320), "hann", (-7, 12)),
        ((256, 256), "blackman", (5, 2)),
    ],
)
def test_frequency_domain_window_and_whitening_match_numpy(
    shape: tuple[int, int], kind: str, p: tuple[int, int]
) -> None:
    img, _ = _frame_and_geometry(*shape)
    geom = _geometry._geometry(*shape, kind, 0.07)
    mean = float(img.mean())
    g = np.empty(shape, np.float32)
    _kernels.centred(np.ascontiguousarray(img), mean, g)
    assert np.allclose(g, img - mean, atol=1e-4)
    G = np.fft.fft2(g.astype(np.float64))
    G[0, 0] = 0.0
    frame = _spectra._transform(img, geom)
    M, mh, th = geom.series, len(geom.rows), geom.newton.th
    kv = np.arange(-(mh // 2) - M, mh - mh // 2 + M)
    ku = np.arange(-M, th + M)
    ref_u = G[np.ix_(kv % shape[0], ku % shape[1])]
    assert np.abs(frame.Ur + 1j * frame.Ui - ref_u).max() < 1e-5 * np.abs(G).max()

    # The windows, by where they must be: the fixed one is the spatial window the fixed
    # mode always had; frame a's aligned window is centred on its pixels whose content
    # stays in view (content moves by p), frame b's on the same ground, p further on.
    h, w = shape

    def spatial(n: int) -> np.ndarray:  # the windows by their textbook formulas
        x = (np.arange(n) + 0.5) / n
        if kind == "hann":
            return np.sin(np.pi * x) ** 2
        return 0.42 - 0.5 * np.cos(2 * np.pi * x) + 0.08 * np.cos(4 * np.pi * x)

    fixed = np.outer(spatial(h), spatial(w))
    assert np.abs(_windows._window(kind, h, w) - fixed).max() < 1e-6
    a_u = 0.5 * (max(0, -p[0]) + w - max(0, p[0]) - 1)
    a_v = 0.5 * (max(0, -p[1]) + h - max(0, p[1]) - 1)
    wa, wb = _geometry._aligned_pair(geom, p)
    for window, (cv, cu) in (
        (geom.window, (0.5 * (h - 1), 0.5 * (w - 1))),
        (wa, (a_v, a_u)),
        (wb, (a_v + p[1], a_u + p[0])),
    ):
        w2 = np.outer(_periodic_window(kind, h, cv), _periodic_window(kind, w, cu))
        if window is geom.window:
            assert np.abs(w2 - fixed).max() < 1e-6
        assert window.sq_sum == pytest.approx(float((w2**2).sum()), rel=1e-9)
        # the transform removed the exact mean (F(0, 0) = 0), then windowed
        S = np.fft.fft2((g - g.mean(dtype=np.float64)) * w2)[np.ix_(geom.rows, geom.cols)]
        ref = (S * geom.sqrt_weight / np.maximum(np.abs(S), 1e-30))[:, :th]
        spec = _spectra._spectrum(frame, geom, window)
        assert np.abs(_half_plane(spec.X) - ref).max() < 1e-4
        mirror = np.full(th, 2.0)
        mirror[0] = 1.0
        assert spec.energy == pytest.approx(
            float((np.abs(S[:, :th]) ** 2 * mirror).sum()), rel=1e-4
        )


def test_odd_frames_take_the_complex_transform() -> None:
    img, _ = _frame_and_geometry(173, 201)
    geom = _geometry._geometry(173, 201, "hann", 0.07)
    assert not geom.fast_dft
    frame = _spectra._transform(img, geom)
    G = np.fft.fft2(img.astype(np.float64) - img.mean(dtype=np.float64))
    G[0, 0] = 0.0
    M, mh, th = geom.series, len(geom.rows), geom.newton.th
    kv = np.arange(-(mh // 2) - M, mh - mh // 2 + M)
    ku = np.arange(-M, th + M)
    ref = G[np.ix_(kv % 173, ku % 201)]
    assert np.abs(frame.Ur + 1j * frame.Ui - ref).max() < 1e-5 * np.abs(G).max()


def _hermitian_full(Qh: np.ndarray, mirror: np.ndarray, mw: int) -> np.ndarray:
    """The whole band from its half-plane, by the definition X(f) = conj X(-f)."""
    mh, th = Qh.shape
    full = np.zeros((mh, mw), np.complex128)
    full[:, :th] = Qh
    for j in range(mh):
        for c in range(th, mw):
            if mirror[j] >= 0 and mw - c < th:
                full[j, c] = np.conj(Qh[mirror[j], mw - c])
    return full


@pytest.mark.parametrize("size", [256, 150])  # band 128 (even) and 75 (odd)
def test_correlation_surface_and_information_gradient_match_numpy(size: int) -> None:
    _, geom = _frame_and_geometry(size, size)
    rng = np.random.default_rng(3)
    mh, mw, th = len(geom.rows), len(geom.cols), geom.newton.th
    assert geom.ccs_surface == (mh % 2 == 0)
    # a Hermitian band spectrum with zero weight where the geometry's weighting is zero
    spec = np.fft.fft2(rng.normal(size=(mh, mw))) * geom.sqrt_weight
    Qh = np.ascontiguousarray(spec[:, :th]).astype(np.complex64)
    Q = np.ascontiguousarray(np.stack([Qh.real, Qh.imag], axis=-1), dtype=np.float32)
    full = _hermitian_full(Qh, geom.band_mirror, mw)
    assert np.allclose(full, spec, atol=1e-3)  # the half-plane holds all of it
    ref_surface = np.fft.ifft2(full).real * mh * mw
    if geom.ccs_surface:
        packed = np.empty((mh, mw), np.float32)
        _kernels.pack_ccs(Q, packed)
    else:
        packed = np.empty((mh, mw, 2), np.float32)
        _kernels.hermitian_band(Q, geom.band_mirror, packed)
    surf = cv2.idft(packed, flags=cv2.DFT_REAL_OUTPUT)
    assert np.abs(surf - ref_surface).max() < 1e-4 * np.abs(ref_surface).max()

    ih, iw = geom.info_band
    XG = np.empty((ih, iw, 2), np.float32)
    _kernels.info_gradient(
        np.ascontiguousarray(Q.reshape(mh, 2 * th)), geom.band_mirror, mw, geom.grad_info, XG
    )
    rows = np.r_[0 : ih - ih // 2, mh - ih // 2 : mh]
    cols = np.r_[0 : iw - iw // 2, mw - iw // 2 : mw]
    ref = (full * geom.grad)[np.ix_(rows, cols)]
    assert np.allclose(XG[..., 0] + 1j * XG[..., 1], ref, atol=1e-4)

    G = rng.normal(size=(ih, iw, 2)).astype(np.float32)
    m = _kernels.info_moments(G)
    gu, gv = G[..., 0].astype(np.float64), G[..., 1].astype(np.float64)
    yy, xx = np.mgrid[0:ih, 0:iw]
    expected = [(i.sum(), (i * xx).sum(), (i * yy).sum()) for i in (gu * gu, gu * gv, gv * gv)]
    for k, (s, cx, ry) in enumerate(expected):
        assert m[k] == pytest.approx(s, rel=1e-5)
        assert m[3 + k] == pytest.approx(cx, rel=1e-5)
        assert m[6 + k] == pytest.approx(ry, rel=1e-5)


def test_newton_and_sandwich_sums_match_the_whole_band() -> None:
    # The kernels sum over the half-plane fu >= 0 with mirror weights; the definitions sum
    # over the whole (Hermitian) band: S(d) = Re sum_f Q(f) exp(2 pi i f.d) and its
    # derivatives, and sum_f (Im Q exp(2 pi i f.d))^2 f f^T (the sandwich's B before its
    # factors).
    _, geom = _frame_and_geometry()
    c = geom.newton
    rng = np.random.default_rng(5)
    mh, mw, th = len(geom.rows), len(geom.cols), c.th
    spec = np.fft.fft2(rng.normal(size=(mh, mw))) * geom.sqrt_weight  # Hermitian
    Qh = np.ascontiguousarray(spec[:, :th]).astype(np.complex64)
    Q = np.ascontiguousarray(np.stack([Qh.real, Qh.imag], axis=-1), dtype=np.float32)
    full = _hermitian_full(Qh, geom.band_mirror, mw)
    d = np.array([3.7, -1.2])
    fu, fv = geom.tfu[None, :], geom.tfv[:, None]
    T = full * np.exp(1j * (fu * d[0] + fv * d[1]))
    assert abs(T.imag.sum()) < 1e-6 * np.abs(T).sum()  # the whole band's sum is real
    expected = [
        T.real.sum(),
        -(T.imag * fu).sum(),
        -(T.imag * fv).sum(),
        -(T.real * fu * fu).sum(),
        -(T.real * fu * fv).sum(),
        -(T.real * fv * fv).sum(),
    ]
    got = _kernels.newton_sums(Q, c.tfu, c.tfv, c.mirror, *d)
    assert np.allclose(got, expected, rtol=1e-5, atol=1e-6 * np.abs(expected).max())
    s2 = T.imag**2
    expected_b = [(s2 * x * y).sum() for x, y in ((fu, fu), (fu, fv), (fv, fv))]
    got_b = _kernels.sandwich_sums(Q, c.tfu, c.tfv, c.mirror, *d)
    assert np.allclose(got_b, expected_b, rtol=1e-5)


@pytest.mark.parametrize(
    ("dtype", "offset"),
    [(np.uint8, 0), (np.uint16, 0), (np.int16, -128), (np.float32, 0.0), (np.float64, 1e7)],
)
def test_centring_of_every_frame_type(dtype: type, offset: float) -> None:
    img = (pairs.texture("grass")[:64, :80] + offset).astype(dtype)
    mean = float(img.mean(dtype=np.float64))
    out = np.empty(img.shape, np.float32)
    ro = img.copy()
    ro.setflags(write=False)
    _kernels.centred(ro, mean, out)
    assert np.abs(out - (img.astype(np.float64) - mean)).max() < 1e-4


@pytest.mark.parametrize(
    ("size", "sigma"),
    [((150, 150), 0.07), ((101, 101), 0.2), ((64, 150), 0.07)],
)
def test_odd_bands_give_the_same_shift_accuracy(size: tuple[int, int], sigma: float) -> None:
    # Band sizes the packed inverse transform cannot take (75 of 150 px, with 32 of 64 px
    # across in the last case; the whole odd frame at a wide weighting) go through the
    # Hermitian band instead, as accurate as an even band (0.05 px is the limit the
    # photo tests use).
    ground = pairs.texture("gravel")
    s = np.array([2.4, -1.7])
    a = pairs.render_frame(ground, centre_px=(255.5, 255.5), angle_rad=0.0, size_px=size)
    b = pairs.render_frame(
        ground, centre_px=np.array([255.5, 255.5]) - s, angle_rad=0.0, size_px=size
    )
    geom = _geometry._geometry(size[1], size[0], "hann", sigma)
    assert not geom.ccs_surface
    for windows in ("aligned", "fixed"):
        est = estimate_shift(a, b, weight_sigma=sigma, windows=windows)
        assert est.valid and np.abs(est.shift_px - s).max() < 0.05, (windows, est)
