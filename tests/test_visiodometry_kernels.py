"""The compiled inner loops of the shift tracker against plain numpy on the same inputs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from visiodometry import _kernels, shifts, synthetic
from visiodometry.shifts import estimate_shift


def _frame_and_geometry(h: int = 256, w: int = 256, sigma: float = 0.07) -> tuple:
    img = synthetic.texture("gravel")[:h, :w].astype(np.float32)
    geom = shifts._geometry(h, w, "hann", sigma)
    return img, geom


def _half_plane(X: np.ndarray) -> np.ndarray:
    return X.view(np.complex64)


def _periodic_window(kind: str, n: int, c: float) -> np.ndarray:
    """The window of ``kind`` peaking at pixel ``c``, by its cosine series in space."""
    a = shifts._SERIES[kind]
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
    geom = shifts._geometry(*shape, kind, 0.07)
    mean = float(img.mean())
    g = np.empty(shape, np.float32)
    _kernels.centred(np.ascontiguousarray(img), mean, g)
    assert np.allclose(g, img - mean, atol=1e-4)
    G = np.fft.fft2(g.astype(np.float64))
    G[0, 0] = 0.0
    frame = shifts._transform(img, geom)
    M, mh, th = geom.series, len(geom.rows), geom.newton.th
    kv = np.arange(-(mh // 2) - M, mh - mh // 2 + M)
    ku = np.arange(-M, th + M)
    ref_u = G[np.ix_(kv % shape[0], ku % shape[1])]
    assert np.abs(frame.Ur + 1j * frame.Ui - ref_u).max() < 1e-5 * np.abs(G).max()

    for window in shifts._aligned_pair(geom, p) if kind == "hann" else (geom.window,):
        cv = np.angle(window.tv[0, M - 1] + 1j * window.tv[1, M - 1]) * shape[0] / (2 * np.pi)
        cu = np.angle(window.tu[0, M - 1] + 1j * window.tu[1, M - 1]) * shape[1] / (2 * np.pi)
        w2 = np.outer(_periodic_window(kind, shape[0], cv), _periodic_window(kind, shape[1], cu))
        assert window.sq_sum == pytest.approx(float((w2**2).sum()), rel=1e-9)
        # the transform removed the exact mean (F(0, 0) = 0), then windowed
        S = np.fft.fft2((g - g.mean(dtype=np.float64)) * w2)[np.ix_(geom.rows, geom.cols)]
        ref = (S * geom.sqrt_weight / np.maximum(np.abs(S), 1e-30))[:, :th]
        spec = shifts._spectrum(frame, geom, window)
        assert np.abs(_half_plane(spec.X) - ref).max() < 1e-4
        mirror = np.full(th, 2.0)
        mirror[0] = 1.0
        assert spec.energy == pytest.approx(
            float((np.abs(S[:, :th]) ** 2 * mirror).sum()), rel=1e-4
        )


def test_odd_frames_take_the_complex_transform() -> None:
    img, _ = _frame_and_geometry(173, 201)
    geom = shifts._geometry(173, 201, "hann", 0.07)
    assert not geom.fast_dft
    frame = shifts._transform(img, geom)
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


def test_newton_and_sandwich_sums_match_numpy() -> None:
    _, geom = _frame_and_geometry()
    c = geom.newton
    rng = np.random.default_rng(5)
    mh, th = len(geom.rows), c.th
    Qh = (rng.normal(size=(mh, th)) + 1j * rng.normal(size=(mh, th))).astype(np.complex64)
    Q = np.ascontiguousarray(np.stack([Qh.real, Qh.imag], axis=-1), dtype=np.float32)
    d = np.array([3.7, -1.2])
    fu, fv = c.tfu[None, :], c.tfv[:, None]
    T = Qh.astype(np.complex128) * np.exp(1j * (fu * d[0] + fv * d[1])) * c.mirror[None, :]
    expected = [
        T.real.sum(),
        (T * 1j * fu).real.sum(),
        (T * 1j * fv).real.sum(),
        -(T * fu * fu).real.sum(),
        -(T * fu * fv).real.sum(),
        -(T * fv * fv).real.sum(),
    ]
    got = _kernels.newton_sums(Q, c.tfu, c.tfv, c.mirror, *d)
    assert np.allclose(got, expected, rtol=1e-5, atol=1e-6 * np.abs(expected).max())
    s2 = (T.imag / c.mirror[None, :]) ** 2 * c.mirror[None, :]
    expected_b = [(s2 * fu * fu).sum(), (s2 * fu * fv).sum(), (s2 * fv * fv).sum()]
    got_b = _kernels.sandwich_sums(Q, c.tfu, c.tfv, c.mirror, *d)
    assert np.allclose(got_b, expected_b, rtol=1e-5)


@pytest.mark.parametrize(
    ("size", "sigma"),
    [((150, 150), 0.07), ((101, 101), 0.2)],
)
def test_odd_bands_give_the_same_shift_accuracy(size: tuple[int, int], sigma: float) -> None:
    # Band sizes the packed inverse transform cannot take (75 of 150 px; the whole odd
    # frame at a wide weighting) go through the Hermitian band instead.
    ground = synthetic.texture("gravel")
    s = np.array([2.4, -1.7])
    a = synthetic.render_frame(ground, centre_px=(255.5, 255.5), angle_rad=0.0, size_px=size)
    b = synthetic.render_frame(
        ground, centre_px=np.array([255.5, 255.5]) - s, angle_rad=0.0, size_px=size
    )
    geom = shifts._geometry(size[1], size[0], "hann", sigma)
    assert not geom.ccs_surface
    for windows in ("aligned", "fixed"):
        est = estimate_shift(a, b, weight_sigma=sigma, windows=windows)
        assert est.valid and np.abs(est.shift_px - s).max() < 0.05, (windows, est)
