"""Chi-square tail probabilities and quantiles in closed form (no scipy at run time).

For an integer number of degrees of freedom ``k`` the chi-square survival function has a
closed form (Abramowitz and Stegun 26.4.4, 26.4.5)::

    k = 2m:      Q(x; k) = exp(-x/2) * sum_{i=0}^{m-1} (x/2)^i / i!
    k = 2m + 1:  Q(x; k) = erfc(sqrt(x/2))
                           + sqrt(2/pi) * exp(-x/2) * sum_{i=1}^{m} x^{i-1/2} / (1*3*...*(2i-1))

The quantile is found by bisection on this monotone function.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from visiodometry.core.errors import InputError

Array = npt.NDArray[np.float64]


def _check_dof(dof: int) -> None:
    if not (isinstance(dof, (int, np.integer)) and 1 <= dof <= 200):
        raise InputError(f"chi-square degrees of freedom: expected an integer 1..200, got {dof!r}")


def chi2_sf(x: float, dof: int) -> float:
    """Survival function ``P(X > x)`` of a chi-square variable with ``dof`` degrees of freedom.

    Exact closed form for integer ``dof`` (module docstring); ``1.0`` for ``x <= 0``.
    """
    _check_dof(dof)
    return _sf(x, dof)


def _sf(x: float, dof: int) -> float:
    """:func:`chi2_sf` without the argument check."""
    if not x > 0.0:
        return 1.0
    if math.isinf(x):
        return 0.0
    half = 0.5 * x
    if dof % 2 == 0:
        term, total = 1.0, 1.0
        for i in range(1, dof // 2):
            term *= half / i
            total += term
        return min(1.0, math.exp(-half) * total)
    if dof == 3:
        return _sf3(x)
    result = math.erfc(math.sqrt(half))
    if dof > 1:
        term = math.sqrt(x)  # x^(1/2) / 1
        total = term
        for i in range(2, (dof - 1) // 2 + 1):
            term *= x / (2 * i - 1)
            total += term
        result += math.sqrt(2.0 / math.pi) * math.exp(-half) * total
    return min(1.0, result)


_SQRT_2_PI = math.sqrt(2.0 / math.pi)


def _sf3(x: float) -> float:
    """:func:`_sf` for 3 degrees of freedom and ``0 < x < inf`` (the slip test's)."""
    half = 0.5 * x
    return min(1.0, math.erfc(math.sqrt(half)) + _SQRT_2_PI * math.exp(-half) * math.sqrt(x))


def chi2_sf_array(x: npt.ArrayLike, dof: int) -> Array:
    """:func:`chi2_sf` element-wise; NaN where ``x`` is NaN."""
    _check_dof(dof)
    a = np.asarray(x, dtype=float)
    flat = a.reshape(-1).tolist()
    if dof == 3:
        inf = math.inf
        values = [
            math.nan if v != v else (_sf3(v) if 0.0 < v < inf else (0.0 if v == inf else 1.0))
            for v in flat
        ]
    else:
        values = [math.nan if v != v else _sf(v, dof) for v in flat]
    return np.array(values, dtype=float).reshape(a.shape)


def chi2_isf(p: float, dof: int) -> float:
    """The bound ``x`` with ``chi2_sf(x, dof) == p`` (inverse survival function), ``0 < p < 1``."""
    _check_dof(dof)
    if not 0.0 < p < 1.0:
        raise InputError(f"chi-square tail probability: expected 0 < p < 1, got {p!r}")
    lo, hi = 0.0, float(dof)
    while chi2_sf(hi, dof) > p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if chi2_sf(mid, dof) > p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-12 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)
