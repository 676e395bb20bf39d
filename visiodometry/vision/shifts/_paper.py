"""The paper's baseline (§2.1): normalised phase correlation to the nearest pixel."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from visiodometry.core.errors import InputError
from visiodometry.vision.shifts._spectra import _check_frame

Array = npt.NDArray[np.float64]


def paper_integer_shift(frame_a: npt.ArrayLike, frame_b: npt.ArrayLike) -> Array:
    """The paper's method (§2.1): normalised phase correlation to the nearest pixel.

    No window, no weighting, the integer peak of the whole correlation surface (wrapped to
    ``[-n/2, n/2)``). Kept as the reference the sub-pixel tracker is measured against.
    Returns ``[du, dv]``, the content displacement from ``frame_a`` to ``frame_b``.
    """
    import cv2

    a = np.asarray(_check_frame(frame_a), dtype=np.float32)
    b = np.asarray(_check_frame(frame_b), dtype=np.float32)
    if a.shape != b.shape:
        raise InputError(f"frame_b: size {b.shape} differs from frame_a's {a.shape}")
    Fa = cv2.dft(a - np.float32(a.mean()), flags=cv2.DFT_COMPLEX_OUTPUT).view(np.complex64)
    Fb = cv2.dft(b - np.float32(b.mean()), flags=cv2.DFT_COMPLEX_OUTPUT).view(np.complex64)
    C = Fb[..., 0] * np.conj(Fa[..., 0])
    C /= np.maximum(np.abs(C), np.float32(1e-30))
    surf = cv2.idft(np.ascontiguousarray(C).view(np.float32).reshape(*C.shape, 2))[..., 0]
    iv, iu = np.unravel_index(int(np.argmax(surf)), surf.shape)
    h, w = surf.shape
    return np.array([iu - w if iu >= w // 2 else iu, iv - h if iv >= h // 2 else iv], float)
