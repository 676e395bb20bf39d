"""Validation of arrays handed to algorithms: shape and finiteness, with named errors."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from visiodometry.core.errors import InputError

Array = npt.NDArray[np.float64]


def finite_array(name: str, values: npt.ArrayLike, shape: tuple[int | None, ...]) -> Array:
    """``values`` as a float array of ``shape`` (``None`` = any length), all finite.

    Raises :class:`InputError` naming ``name``, the expected shape and, for non-finite
    values, the index of the first bad row.
    """
    try:
        a = np.asarray(values, dtype=float)
    except (TypeError, ValueError) as err:
        raise InputError(f"{name}: expected numbers, got {type(values).__name__}") from err
    want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ")"
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        raise InputError(f"{name}: expected shape {want}, got {a.shape}")
    bad = ~np.isfinite(a)
    if bad.any():
        first = np.argwhere(bad)[0]
        where = f" at index {int(first[0])}" if a.ndim >= 1 else ""
        raise InputError(f"{name}: NaN or infinite value{where}; expected finite numbers")
    return a
