"""Differential-drive kinematics: exact arcs, their inverse, counter wrap-around."""

from __future__ import annotations

import numpy as np
import pytest

from visiodometry.core import kinematics, se2
from visiodometry.core.errors import InputError

RNG = np.random.default_rng(3)


def test_straight_and_spot_rotation() -> None:
    np.testing.assert_allclose(kinematics.arc_motion(0.1, 0.1, 0.33), [0.1, 0.0, 0.0])
    m = kinematics.arc_motion(-0.05, 0.05, 0.33)
    np.testing.assert_allclose(m, [0.0, 0.0, 0.1 / 0.33], atol=1e-15)


def test_arc_is_a_circle_of_the_right_radius() -> None:
    # Constant curvature: the end point lies on the circle of radius ds/dtheta about (0, R).
    dl, dr, b = 0.2, 0.3, 0.33
    x, y, th = kinematics.arc_motion(dl, dr, b)
    R = ((dl + dr) / 2) / ((dr - dl) / b)
    assert np.hypot(x, y - R) == pytest.approx(R, rel=1e-12)
    assert th == pytest.approx((dr - dl) / b)


def test_contact_distances_invert_arc_motion() -> None:
    dl = RNG.normal(size=500) * 0.05
    dr = RNG.normal(size=500) * 0.05
    m = kinematics.arc_motion(dl, dr, 0.33)
    l2, r2, lat = kinematics.contact_distances(m, 0.33)
    np.testing.assert_allclose(l2, dl, atol=1e-13)
    np.testing.assert_allclose(r2, dr, atol=1e-13)
    np.testing.assert_allclose(lat, 0.0, atol=1e-13)


def test_lateral_skid_is_reported() -> None:
    m = se2.expmap([0.0, 0.01, 0.0])
    _, _, lat = kinematics.contact_distances(m, 0.33)
    assert lat == pytest.approx(0.01)


def test_arc_jacobian_matches_finite_differences() -> None:
    for dl, dr in [(0.01, 0.012), (0.0, 0.0), (-0.02, 0.02), (0.05, 0.05), (0.01, -0.03)]:
        J = kinematics.arc_motion_jacobian(dl, dr, 0.33)
        eps = 1e-7
        num = np.stack(
            [
                (
                    kinematics.arc_motion(dl + eps, dr, 0.33)
                    - kinematics.arc_motion(dl - eps, dr, 0.33)
                )
                / (2 * eps),
                (
                    kinematics.arc_motion(dl, dr + eps, 0.33)
                    - kinematics.arc_motion(dl, dr - eps, 0.33)
                )
                / (2 * eps),
            ],
            axis=-1,
        )
        np.testing.assert_allclose(J, num, atol=1e-7)


@pytest.mark.parametrize("signed", [False, True])
def test_unwrap_counter_16_bit(signed: bool) -> None:
    true = np.cumsum(RNG.integers(-3000, 9000, size=400))
    raw = true % 65536
    if signed:
        raw = np.where(raw >= 32768, raw - 65536, raw)
    out = kinematics.unwrap_counter(raw, 16)
    np.testing.assert_array_equal(out - out[0], true - true[0])


def test_ticks_to_angle() -> None:
    ang = kinematics.ticks_to_angle([65000, 65500, 464], 500, 16)
    np.testing.assert_allclose(ang, np.array([0, 500, 1000]) * 2 * np.pi / 500)


def test_unwrap_counter_rejects_2d() -> None:
    with pytest.raises(InputError, match="1-D"):
        kinematics.unwrap_counter(np.zeros((2, 2)), 16)


def test_slip_ratio_signs_and_inverse() -> None:
    # spinning: the encoder rolls 10 cm while the ground moves 9 cm -> +10 %
    assert kinematics.slip_ratio(0.10, 0.09) == pytest.approx(0.10)
    # sliding: the ground moves 10 cm while the encoder shows 9 cm -> -10 %
    assert kinematics.slip_ratio(0.09, 0.10) == pytest.approx(-0.10)
    assert kinematics.slip_ratio(0.0, 0.0) == 0.0
    # spin in place: all of the rolling is slip
    assert kinematics.slip_ratio(0.05, 0.0) == pytest.approx(1.0)
    s = np.linspace(-0.9, 0.9, 19)
    enc = np.where(s > 0, 1.0, 1.0 + s)
    gnd = np.where(s > 0, 1.0 - s, 1.0)
    np.testing.assert_allclose(kinematics.slip_ratio(enc, gnd), s, atol=1e-15)


def test_slip_ratio_keeps_its_sign_when_driving_backwards() -> None:
    # reversing 10 cm on the encoder while the ground moves 9 cm back is still spinning
    assert kinematics.slip_ratio(-0.10, -0.09) == pytest.approx(0.10)
    assert kinematics.slip_ratio(-0.09, -0.10) == pytest.approx(-0.10)
    assert kinematics.slip_ratio(-0.05, 0.0) == pytest.approx(1.0)
    rng = np.random.default_rng(3)
    enc, gnd = rng.normal(size=50), rng.normal(size=50)
    np.testing.assert_allclose(
        kinematics.slip_ratio(-enc, -gnd), kinematics.slip_ratio(enc, gnd), atol=1e-15
    )
