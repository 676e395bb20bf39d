"""Apodisation windows: their cosine series, frequency-domain taps and leakage constants."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from visiodometry.core.errors import InputError

Array = npt.NDArray[np.float64]


#: Each window kind as a cosine series ``w(x) = sum_m a_|m| exp(2 pi i m (x - c) / n)``
#: peaking at ``c``: ``(a_0, a_1, ...)``. Centred (``c = n/2 - 1/2``) Hann is
#: ``sin^2(pi (x + 1/2) / n)`` and Blackman ``0.42 - 0.5 cos(2 pi x') + 0.08 cos(4 pi x')``
#: with ``x' = (x + 1/2) / n``.
_SERIES = {"hann": (0.5, 0.25), "blackman": (0.42, 0.25, 0.04), "none": (1.0,)}


def _series(kind: str) -> tuple[float, ...]:
    try:
        return _SERIES[kind]
    except KeyError:
        raise InputError(f"window: expected 'hann', 'blackman' or 'none', got {kind!r}") from None


def _window(kind: str, h: int, w: int) -> npt.NDArray[np.float32]:
    """The centred spatial window of ``kind``, its cosine series evaluated on the pixels."""

    def one(n: int) -> Array:
        a = _series(kind)
        theta = 2.0 * np.pi * (np.arange(n) - 0.5 * (n - 1)) / n
        w = np.full(n, a[0])
        for m in range(1, len(a)):
            w += 2.0 * a[m] * np.cos(m * theta)
        return w

    return np.outer(one(h), one(w)).astype(np.float32)


@dataclass(frozen=True)
class _Window:
    """A separable window ``v(y) u(x)`` applied in the frequency domain: per axis the taps
    ``t[m] = a_|m| exp(-2 pi i m c / n)`` of its cosine series (``_SERIES``), so that the
    windowed spectrum is ``sum_m t[m] F(k - m)``; and the window's sum of squares."""

    tv: npt.NDArray[np.float32]  # (2, 2M + 1): real and imaginary parts
    tu: npt.NDArray[np.float32]
    sq_sum: float

    @staticmethod
    def at(kind: str, h: int, w: int, cv: float, cu: float) -> _Window:
        """The window of ``kind`` peaking at pixel ``(cu, cv)`` (circularly)."""
        a = np.array(_series(kind))
        m = np.arange(-(len(a) - 1), len(a))
        coef = a[np.abs(m)]

        def taps(c: float, n: int) -> npt.NDArray[np.float32]:
            t = coef * np.exp(-2j * np.pi * m * c / n)
            return np.ascontiguousarray(np.stack([t.real, t.imag]), dtype=np.float32)

        # Parseval for a cosine series: sum_x w(x)^2 = n sum_m a_|m|^2.
        energy = float(np.sum(coef**2))
        return _Window(taps(cv, h), taps(cu, w), h * energy * w * energy)


#: Calibration of the sandwich covariance, measured on pairs (seeds 11-14 of
#: ``pairs.random_specs``) disjoint from the benchmark's and the tests': the factor that
#: brings the mean normalised squared error to 2. The residual phases also carry what is not
#: noise (rotation, blur, the content entering and leaving the frame), which the sandwich
#: counts as noise; this factor takes that back on average.
_COVARIANCE_SCALE = 0.56


def _window_inflation(window: npt.NDArray[np.float32]) -> float:
    """Variance inflation of sums over frequencies caused by the window's spectral leakage.

    Windowing multiplies the image by ``w``, which convolves its spectrum with the window's
    transform, so neighbouring frequency bins are no longer independent. The factor is the
    window's equivalent noise bandwidth in bins, ``N sum w^2 / (sum w)^2`` (1.5 for Hann),
    per axis (the standard variance inflation of spectral estimates from windowed data),
    times ``_COVARIANCE_SCALE``. The covariance calibration tests check the result.
    """
    w = np.asarray(window, dtype=np.float64)
    col = w[:, w.shape[1] // 2]
    row = w[w.shape[0] // 2, :]

    def enbw(x: Array) -> float:
        return float(len(x) * np.sum(x * x) / np.sum(x) ** 2)

    return enbw(col) * enbw(row) * _COVARIANCE_SCALE


def _window_curvature(window: npt.NDArray[np.float32]) -> tuple[float, float]:
    """Curvature ``-d^2/ds^2 log R(s)`` at ``s = 0`` of the window's autocorrelation
    ``R(s) = sum_x w(x) w(x + s)`` along u and along v (the window is separable)."""

    def one(x: Array) -> float:
        n = len(x)
        r = np.real(np.fft.ifft(np.abs(np.fft.fft(x, 4 * n)) ** 2))  # linear, not circular
        return float(-(np.log(r[1]) + np.log(r[-1]) - 2.0 * np.log(r[0])))

    w = np.asarray(window, dtype=np.float64)
    return one(w[w.shape[0] // 2, :]), one(w[:, w.shape[1] // 2])
