"""Chi-square tail probabilities in closed form, checked against scipy."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from visiodometry.core.errors import InputError
from visiodometry.fusion.stats import chi2_isf, chi2_sf, chi2_sf_array


@pytest.mark.parametrize("dof", [1, 2, 3, 4, 5, 6, 9])
def test_sf_matches_scipy(dof: int) -> None:
    for x in [0.0, 1e-6, 0.3, 1.0, 3.0, 7.8, 20.0, 60.0]:
        assert chi2_sf(x, dof) == pytest.approx(stats.chi2.sf(x, dof), rel=1e-10, abs=1e-300)


@pytest.mark.parametrize("dof", [1, 3])
def test_isf_inverts_sf(dof: int) -> None:
    for p in [0.5, 0.05, 1e-3, 1e-6, 1e-9]:
        x = chi2_isf(p, dof)
        assert chi2_sf(x, dof) == pytest.approx(p, rel=1e-8)
        assert x == pytest.approx(stats.chi2.isf(p, dof), rel=1e-8)


def test_array_form_and_edges() -> None:
    out = chi2_sf_array([0.0, math.nan, math.inf], 3)
    assert out[0] == 1.0 and math.isnan(out[1]) and out[2] == 0.0
    np.testing.assert_allclose(chi2_sf_array([[1.0, 2.0]], 2), [[math.exp(-0.5), math.exp(-1)]])


def test_bad_arguments() -> None:
    with pytest.raises(InputError, match="degrees of freedom"):
        chi2_sf(1.0, 0)
    with pytest.raises(InputError, match="0 < p < 1"):
        chi2_isf(1.5, 1)
