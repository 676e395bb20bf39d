"""The streaming tracker: one camera's frames in, the shift of each consecutive pair out."""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np
import numpy.typing as npt

from visiodometry.core.errors import InputError
from visiodometry.vision.shifts import _spectra
from visiodometry.vision.shifts._correlate import _estimate, _estimate_aligned, _PairOptions
from visiodometry.vision.shifts._geometry import _Geometry, _geometry
from visiodometry.vision.shifts._result import (
    FROZEN,
    ShiftBatch,
    ShiftBatcher,
    ShiftEstimate,
    _invalid,
)
from visiodometry.vision.shifts._spectra import _check_frame, _Frame, _Spectrum
from visiodometry.vision.shifts._windows import _window

Array = npt.NDArray[np.float64]


#: Every this many rows and columns are compared to tell a repeated frame (a 256x256
#: frame: 4096 pixels, against noise that changes about every second pixel by a level).
_FROZEN_STRIDE = 4


#: The tracker's window modes (see :class:`ShiftTracker`), the default first.
WINDOWS = ("aligned", "fixed")


class ShiftTracker:
    """Streaming sub-pixel shift estimation between consecutive frames of one camera.

    Feed frames one at a time with :meth:`push`; each returns the shift from the previous
    frame (``None`` for the first frame and after :meth:`reset`). Each frame is transformed
    once; with ``windows="fixed"`` its windowed spectrum is reused for the next pair, with
    the default aligned windows each pair windows it anew. One instance is safe to use from
    several threads (a lock serialises its state), but two trackers in two threads run no
    faster than in one: the Python between the transforms holds the interpreter lock (use
    processes, as :mod:`visiodometry.app.pipeline` does).

    Parameters
    ----------
    max_shift_px : float, optional
        Bound on the plausible shift magnitude (from the maximum speed): the correlation
        peak is searched only within this radius of zero, so a periodic texture or the
        FFT's wrap-around cannot produce a large wrong shift. Default: a quarter of the
        smaller frame dimension.
    search_radius_px : float
        With a predicted shift, the peak is searched within this radius of the prediction
        (and still within ``max_shift_px`` of zero).
    window : {'hann', 'blackman', 'none'}
        Apodisation window (periodic, of the frame's size).
    weight_sigma : float
        Standard deviation, in cycles per pixel, of the Gaussian spectral weighting.
    min_quality : float
        Smallest peak-to-sidelobe ratio accepted as valid.
    max_std_px : float
        Largest accepted standard deviation (square root of the larger eigenvalue of the
        covariance) for a valid estimate.
    windows : {'aligned', 'fixed'}
        ``aligned`` (default): each pair is windowed so that both frames weight the same
        ground (frame a where its content stays in view, frame b the same ground one
        predicted shift on; the prediction is ``predicted_shift_px``, else the previous
        shift, and is refined once when it was more than ``realign_px`` off). There is
        then no pull of the window towards zero shift, and no model of it is needed: the
        remaining bias is within 0.01 % of the shift, and the scatter on textured ground
        drops three- to sixfold. Each frame's spectrum is windowed once per pair it is in.
        ``fixed``: one centred window per frame, reused for both pairs (faster), with the
        pull removed by a model (:func:`_unshrink`) that leaves a texture-dependent bias
        of up to 0.15 % of the shift.
    realign_px : float
        Largest accepted difference between the aligned windows' offset and the shift.
    frozen_grey : float
        A frame whose mean absolute difference from the previous one (on every 4th row and
        column) is below this many grey levels repeats it: the camera is frozen, and the
        estimate is invalid with a reason starting with :data:`FROZEN`, as is the next
        one (its predecessor's content is older than its stamp says). Grey levels are
        the pixels' own units (counts) for integer pixels, where a live sensor's noise
        gives 0.4 or more (module docstring); for float pixels, whose grey scale the
        tracker cannot know, only an exact repeat counts. A frame of one constant grey
        level is textureless, not frozen. ``0`` turns the test off.

    References
    ----------
    Kuglin and Hines (1975), "The phase correlation image alignment method". Zaman and
    Illingworth, "A Novel Dual Camera Method for Odometric Exteroceptive Relative
    Localisation", §2.1.
    """

    def __init__(
        self,
        *,
        max_shift_px: float | None = None,
        search_radius_px: float = 4.0,
        window: str = "hann",
        weight_sigma: float = 0.07,
        min_quality: float = 10.0,
        max_std_px: float = 0.5,
        windows: str = "aligned",
        realign_px: float = 2.0,
        frozen_grey: float = 0.05,
    ) -> None:
        if max_shift_px is not None and not (
            isinstance(max_shift_px, (int, float))
            and math.isfinite(max_shift_px)
            and max_shift_px >= 1.0
        ):
            raise InputError(f"max_shift_px: expected a number >= 1 px, got {max_shift_px!r}")
        if not (math.isfinite(search_radius_px) and search_radius_px >= 1.0):
            raise InputError(
                f"search_radius_px: expected a number >= 1 px, got {search_radius_px!r}"
            )
        if not (math.isfinite(weight_sigma) and 0.0 < weight_sigma <= 0.5):
            raise InputError(
                f"weight_sigma: expected 0 < sigma <= 0.5 cycles/px, got {weight_sigma!r}"
            )
        if not math.isfinite(min_quality):
            raise InputError(f"min_quality: expected a finite number, got {min_quality!r}")
        if not (math.isfinite(max_std_px) and max_std_px > 0):
            raise InputError(f"max_std_px: expected a positive number, got {max_std_px!r}")
        _window(window, 2, 2)  # validates the name
        if windows not in WINDOWS:
            raise InputError(f"windows: expected 'aligned' or 'fixed', got {windows!r}")
        if not (math.isfinite(realign_px) and realign_px >= 0.5):
            raise InputError(f"realign_px: expected a number >= 0.5 px, got {realign_px!r}")
        if not (math.isfinite(frozen_grey) and frozen_grey >= 0):
            raise InputError(
                f"frozen_grey: expected a number of grey levels >= 0, got {frozen_grey!r}"
            )
        self.frozen_grey = float(frozen_grey)
        self.windows = windows
        self.realign_px = float(realign_px)
        self.max_shift_px = None if max_shift_px is None else float(max_shift_px)
        self.search_radius_px = float(search_radius_px)
        self.window = window
        self.weight_sigma = float(weight_sigma)
        self.min_quality = float(min_quality)
        self.max_std_px = float(max_std_px)
        self._options = _PairOptions(
            max_shift_px=self.max_shift_px,
            search_radius_px=self.search_radius_px,
            min_quality=self.min_quality,
            max_std_px=self.max_std_px,
            realign_px=self.realign_px,
        )

        self._lock = threading.Lock()
        self._geom: _Geometry | None = None
        self._prev: _Spectrum | None = None
        self._prev_frame: _Frame | None = None  # aligned windows: the previous transform
        self._shape: tuple[int, ...] | None = None  # the previous frame's, if one is kept
        self._last_shift: Array | None = None
        self._last_change: Array = np.zeros(2)
        self._prev_sample: npt.NDArray[Any] | None = None  # the previous frame, subsampled
        self._repeated = False  # the previous frame repeated the one before it

    def reset(self) -> None:
        """Forget the previous frame; the next :meth:`push` returns ``None``."""
        with self._lock:
            self._prev = None
            self._prev_frame = None
            self._shape = None
            self._last_shift = None
            self._last_change = np.zeros(2)
            self._prev_sample = None
            self._repeated = False

    def push(
        self, frame: npt.ArrayLike, *, predicted_shift_px: npt.ArrayLike | None = None
    ) -> ShiftEstimate | None:
        """Add the next frame; return the shift from the previous frame, or ``None``.

        Parameters
        ----------
        frame : array, 2-D
            uint8, uint16, int16 or float grey levels (other numeric types are converted
            to float32), the same size as the previous frame.
        predicted_shift_px : array (2,), optional
            Expected shift (e.g. from wheel odometry or the previous step); the peak is then
            searched within ``search_radius_px`` of it. Useful on periodic ground whose
            period is shorter than ``max_shift_px``.

        Raises
        ------
        InputError
            If the frame is not a 2-D numeric array of at least 16x16 pixels, holds NaN,
            infinity or magnitudes over 1e30, or differs in size from the previous frame
            (call :meth:`reset` first to change size), or if the prediction is not two
            finite numbers. The tracker's state is unchanged by a rejected frame.
        """
        img = _check_frame(frame)
        pred = None
        if predicted_shift_px is not None:
            try:
                pred = np.asarray(predicted_shift_px, dtype=float).reshape(-1)
            except (TypeError, ValueError) as err:
                raise InputError("predicted_shift_px: expected two numbers [du, dv]") from err
            if pred.shape != (2,) or not np.all(np.isfinite(pred)):
                raise InputError(
                    "predicted_shift_px: expected two finite numbers [du, dv] in pixels, "
                    f"got {predicted_shift_px!r}"
                )
        with self._lock:
            prev_shape = self._shape
            if prev_shape is not None and prev_shape != img.shape:
                raise InputError(
                    f"frame: size {img.shape[1]}x{img.shape[0]} differs from the previous "
                    f"frame's {prev_shape[1]}x{prev_shape[0]}; call reset() "
                    "before changing the frame size"
                )
            geom = self._geom
            if geom is None or (geom.h, geom.w) != img.shape:
                geom = _geometry(img.shape[0], img.shape[1], self.window, self.weight_sigma)
                self._geom = geom
            self._shape = img.shape
            frozen = self._frozen(img)
            if frozen is not None:
                # Nothing of this frame is kept: the next pairs with the frame it repeats,
                # and is invalid too.
                self._repeated = True
                self._last_shift, self._last_change = None, np.zeros(2)
                return frozen
            after_repeat, self._repeated = self._repeated, False
            if self.windows == "fixed":
                spec = _spectra._spectrum(_spectra._transform(img, geom), geom)
                prev, self._prev = self._prev, spec
                if prev is None:
                    return None
                if after_repeat:
                    return _invalid(_AFTER_REPEAT)
                return _estimate(prev, spec, geom, self._options, pred)
            # Aligned windows: keep the transform for the next pair.
            prev_frame, self._prev_frame = self._prev_frame, _spectra._transform(img, geom)
            if prev_frame is None:
                return None
            if after_repeat:
                return _invalid(_AFTER_REPEAT)
            # The windows follow the shift's recent trend (constant acceleration of the
            # robot), which keeps them within realign_px through starts and stops.
            last = self._last_shift
            guess = pred if pred is not None else None if last is None else last + self._last_change
            est = _estimate_aligned(prev_frame, self._prev_frame, geom, self._options, pred, guess)
            if est.valid:
                if last is not None:
                    self._last_change = est.shift_px - last
                self._last_shift = est.shift_px.copy()
            else:
                self._last_shift, self._last_change = None, np.zeros(2)
            return est

    def track(
        self, frames: Iterable[tuple[int, npt.ArrayLike]], *, block: int
    ) -> Iterator[ShiftBatch]:
        """Push ``(index, frame)`` pairs in order; yield their estimates in blocks.

        Parameters
        ----------
        frames : iterable of (int, array)
            Each frame (as for :meth:`push`) with its index, which labels its estimate.
        block : int
            Frames per yielded :class:`ShiftBatch` (at least 1); the last may hold fewer,
            and is yielded (possibly empty) when ``frames`` ends.

        Raises
        ------
        InputError
            As :meth:`push`.
        """
        rows = ShiftBatcher()
        for k, frame in frames:
            rows.add(k, self.push(frame))
            if len(rows) >= block:
                yield rows.take()
        yield rows.take()

    def _frozen(self, img: npt.NDArray[Any]) -> ShiftEstimate | None:
        """The invalid estimate of a frame that repeats the previous one, else ``None``
        (remembers the frame's subsample for the next)."""
        import cv2

        sample = np.ascontiguousarray(img[::_FROZEN_STRIDE, ::_FROZEN_STRIDE])
        prev, self._prev_sample = self._prev_sample, sample
        if prev is None or self.frozen_grey <= 0:
            return None
        mad = float(cv2.mean(cv2.absdiff(sample, prev))[0])
        below = 0.0 if sample.dtype.kind == "f" else self.frozen_grey
        if not (mad < below or mad == 0.0):
            return None
        lo, hi, _, _ = cv2.minMaxLoc(sample)
        if lo == hi:
            return None  # one grey level: textureless (a dark or saturated view), not frozen
        return _invalid(
            f"{FROZEN}: the frame repeats the previous one (mean absolute difference "
            f"{mad:.3g} grey levels, where a live sensor's noise alone gives 0.4 or more)"
        )


_AFTER_REPEAT = (
    f"{FROZEN}: the previous frame repeated an older one, so this step spans an unknown time"
)


def estimate_shift(frame_a: npt.ArrayLike, frame_b: npt.ArrayLike, **options: Any) -> ShiftEstimate:
    """Shift of the content from ``frame_a`` to ``frame_b`` (see :class:`ShiftTracker`).

    ``options`` are :class:`ShiftTracker`'s keyword options plus ``predicted_shift_px``.
    """
    pred = options.pop("predicted_shift_px", None)
    tracker = ShiftTracker(**options)
    tracker.push(frame_a)
    est = tracker.push(frame_b, predicted_shift_px=pred)
    if est is None:  # pragma: no cover - push returns an estimate for a second frame
        raise InputError("frame_b: no estimate")
    return est
