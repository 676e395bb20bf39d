"""The joint calibration on real data: Censi et al. 2013, Khepera III, configuration B.

``l90.tuple`` (see ``../shared/data/README.md``) holds per interval the duration ``T``, the
mean wheel angular velocities ``phi_l``/``phi_r`` (rad/s; increment = phi * T) and the laser
scan-matching motion ``sm`` in the sensor frame: exactly ``calibrate_joint``'s input with V
the laser frame. The drive is twelve runs of about 270 intervals: spot rotations each way
(twice), then turns about the standing right wheel (left wheel forward, back; twice), then
about the standing left wheel.

The authors' own result is in ``l90_results.json``; the test asks for it within their stated
1-sigma (about 3 % on radii and wheelbase, 1.5 mm on the position, 3 degrees on the yaw),
and, far tighter, within 0.5 of their sigmas: both methods minimise nearly the same cost on
the same data. The other tests damage the real data the ways users do (signs, handedness,
units) and ask for the cause by name, and check the uncertainties on parts of the drive
against the whole.
"""

from __future__ import annotations

import json
import math
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from tests._censi import KHEPERA_TICKS_PER_TURN, read_tuples
from visiodometry.calibration.joint import (
    FAMILIES,
    PARAMETER_NAMES,
    WEAK_POSITION_M,
    WEAK_RELATIVE,
    WEAK_YAW_RAD,
    JointCalibration,
    calibrate_joint,
)
from visiodometry.calibration.joint.kinds import _kinds
from visiodometry.calibration.joint.model import _group
from visiodometry.core import se2
from visiodometry.core.errors import CalibrationError, CalibrationWarning
from visiodometry.core.rig import Wheels

Array = np.ndarray

#: The laser's mounting as a designer would give it: about -90 degrees, a few mm off centre.
NOMINAL_T = np.array([-0.003, 0.006, math.radians(-90.0)])


@dataclass(frozen=True)
class L90:
    dphi_l: Array
    dphi_r: Array
    sm: Array
    want: Array  # the authors' (r_L, r_R, b, x, y, yaw)
    sd: Array  # their 1-sigma

    def solve(
        self, idx: Array | None = None, **kwargs: object
    ) -> tuple[JointCalibration, list[str]]:
        sel = np.arange(len(self.sm)) if idx is None else idx
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", CalibrationWarning)
            res = calibrate_joint(
                self.dphi_l[sel],
                self.dphi_r[sel],
                self.sm[sel],
                **kwargs,  # type: ignore[arg-type]
            )
        return res, [str(w.message) for w in caught]


@pytest.fixture(scope="module")
def l90(shared_data: Path) -> L90:
    folder = shared_data / "censi2013"
    dphi_l, dphi_r, sm = read_tuples(folder / "l90.tuple")
    ref = json.loads((folder / "l90_results.json").read_text(encoding="utf-8"))
    want = np.array(
        [ref["l_diam"] / 2, ref["r_diam"] / 2, ref["axle"], ref["l_x"], ref["l_y"], ref["l_theta"]]
    )
    return L90(dphi_l, dphi_r, sm, want, np.sqrt(np.diag(ref["covariance"])))


@pytest.fixture(scope="module")
def full(l90: L90) -> JointCalibration:
    return l90.solve(nominal_T_robot_vis=NOMINAL_T)[0]


def test_reproduces_censi_l90(l90: L90, full: JointCalibration) -> None:
    assert len(l90.sm) == 3295
    got = full.values
    rel = np.abs(got[:3] / l90.want[:3] - 1)
    assert np.all(rel < 0.03), rel
    assert np.hypot(*(got[3:5] - l90.want[3:5])) < 1.5e-3
    assert abs(got[5] - l90.want[5]) < math.radians(3.0)
    assert np.all(np.abs(got - l90.want) < 0.5 * l90.sd), (got - l90.want) / l90.sd
    # the scan-matching failures are found, not fitted: a few per cent of the tuples
    assert 0.01 < np.mean(~full.inlier) < 0.1
    assert full.noise_estimated


def test_kinds_of_manoeuvre_disagree_beyond_their_noise(l90: L90, full: JointCalibration) -> None:
    """The cause of the model error in the covariance, seen in the residuals themselves.

    Per run of one kind the mean heading residual has a standard error of 0.005-0.010
    degrees; the two runs of each kind agree within that, the kinds do not (clockwise spot
    rotations about -0.056 degrees, counter-clockwise -0.014, turns about one wheel -0.012
    to -0.003): an offset per kind of manoeuvre, not noise that averages out.
    """
    good = np.ones(len(l90.sm), dtype=bool)
    kinds = _kinds(_group(l90.dphi_l, l90.dphi_r, l90.sm, None, good, 1))[0]
    theta = full.residuals[:, 2]
    starts = np.flatnonzero(np.diff(kinds, prepend=-1) != 0)
    stops = np.append(starts[1:], len(kinds))
    runs = []
    for a, b in zip(starts, stops):
        if b - a < 100:
            continue
        r = theta[a:b][full.inlier[a:b]]
        runs.append((int(kinds[a]), r.mean(), r.std(ddof=1) / math.sqrt(len(r))))
    assert len(runs) == 12
    within, between = [], []
    for k in sorted({k for k, _, _ in runs}):
        (m1, s1), (m2, s2) = [(m, s) for kk, m, s in runs if kk == k]
        within.append((m1 - m2) / math.hypot(s1, s2))
        between.append(((m1 + m2) / 2, math.hypot(s1, s2) / 2))
    # repeated runs of a kind agree: chi-square with 6 dof, 99.9 % quantile 22.5
    assert float(np.sum(np.square(within))) < 22.5, within
    # the kinds do not: about their weighted mean, far beyond chi-square(5) at 1e-6 (35)
    m = np.array([b[0] for b in between])
    s = np.array([b[1] for b in between])
    w = 1 / s**2
    chi2 = float(np.sum(w * (m - np.sum(w * m) / np.sum(w)) ** 2))
    assert chi2 > 35, chi2
    assert full.model_sigma[2] > 0


# --------------------------------------------------------------------------- damaged inputs


def _inverted(sm: Array) -> Array:
    return se2.inverse(sm)


#: name -> (how the data are damaged, phrase the message must hold, nominal mounting given)
DAMAGE = {
    "both wheels negated": (
        lambda dl, dr, v: (-dl, -dr, v),
        r"both negative: both wheel increments have the wrong sign.*negate dphi_left_rad and "
        r"dphi_right_rad",
    ),
    "V motions inverted": (
        lambda dl, dr, v: (dl, dr, _inverted(v)),
        r"both negative: both wheel increments have the wrong sign \(or the V motions are "
        r"inverted",
    ),
    "left and right swapped": (
        lambda dl, dr, v: (dr, dl, v),
        r"both negative: the left and right wheels are swapped.*swap dphi_left_rad and "
        r"dphi_right_rad$",
    ),
    "sensor mirrored": (
        lambda dl, dr, v: (dl, dr, v * [1.0, -1.0, -1.0]),
        r"both negative: V's motion is mirrored.*negate y and theta of vis_motion$",
    ),
    "left encoder backwards": (
        lambda dl, dr, v: (-dl, dr, v),
        r"the left wheel increments have the wrong sign .*; negate dphi_left_rad$",
    ),
    "sensor yaw in degrees": (
        lambda dl, dr, v: (dl, dr, v * [1.0, 1.0, 180.0 / math.pi]),
        r"rotation of the V motions looks like degrees, not radians \(\|theta\| reaches .*; "
        r"convert theta of vis_motion with pi / 180$",
    ),
    "increments in degrees": (
        lambda dl, dr, v: (np.degrees(dl), np.degrees(dr), v),
        r"radii come out 0\.3\d+ mm .* not in radians; as degrees the radii would be 20\.\d mm",
    ),
    "increments in ticks": (
        lambda dl, dr, v: (
            dl * KHEPERA_TICKS_PER_TURN / (2 * math.pi),
            dr * KHEPERA_TICKS_PER_TURN / (2 * math.pi),
            v,
        ),
        r"radii come out 0\.04\d+ mm .* neither radians nor degrees \(encoder ticks\?\), as "
        r"ticks of the nominal 2765 per turn 20\.\d mm",
    ),
    "V translations in mm": (
        lambda dl, dr, v: (dl, dr, v * [1000.0, 1000.0, 1.0]),
        r"wheelbase of 8\.\d+e\+04 mm: the V translations look like millimetres, not metres "
        r"\(they would give a wheelbase of 8\d\.\d+ mm\)",
    ),
    "swapped and negated": (
        lambda dl, dr, v: (-dr, -dl, v),
        r"far from the nominal mounting .*: the wheels look swapped and negated \(the "
        r"robot's forward is its back\)",
    ),
}

#: The cause phrases: each damaged variant's message holds its own and no other.
CAUSES = (
    "both wheel increments have the wrong sign",
    "left and right wheels are swapped",
    "V's motion is mirrored",
    "left wheel increments have the wrong sign",
    "looks like degrees, not radians",
    "as degrees the radii would be",
    "neither radians nor degrees",
    "look like millimetres",
    "swapped and negated",
)


@pytest.mark.parametrize("name", list(DAMAGE))
def test_damaged_real_data_name_their_cause(l90: L90, name: str) -> None:
    damage, phrase = DAMAGE[name]
    dl, dr, sm = damage(l90.dphi_l, l90.dphi_r, l90.sm)
    nominal = Wheels(0.02, 0.02, 0.09, ticks_per_rev=round(KHEPERA_TICKS_PER_TURN))
    with pytest.raises(CalibrationError) as caught:
        calibrate_joint(dl, dr, sm, nominal=nominal, nominal_T_robot_vis=NOMINAL_T)
    msg = str(caught.value)
    assert "\n" not in msg
    assert re.search(phrase, msg), msg
    assert sum(cause in msg for cause in CAUSES) == 1, msg


def test_sign_errors_without_a_nominal_mounting_list_the_equal_fits(l90: L90) -> None:
    """Negated wheels, swapped wheels and a mirrored V fit the data equally well; without a
    nominal mounting the message lists all three with where each puts V, and the true
    mounting (the published one, to a millimetre and a degree) is among them."""
    for damage, key in (
        (DAMAGE["both wheels negated"][0], "both wheel increments have the wrong sign"),
        (DAMAGE["left and right swapped"][0], "the left and right wheels are swapped"),
        (DAMAGE["sensor mirrored"][0], "V's motion is mirrored"),
    ):
        with pytest.raises(CalibrationError) as caught:
            calibrate_joint(*damage(l90.dphi_l, l90.dphi_r, l90.sm))
        msg = str(caught.value)
        assert "pass nominal_T_robot_vis to choose" in msg
        mountings = {}
        for cause in (
            "both wheel increments have the wrong sign",
            "the left and right wheels are swapped",
            "V's motion is mirrored",
        ):
            found = re.search(
                re.escape(cause) + r"[^;]*?: V at \((\S+) mm, (\S+) mm, (\S+) degrees\)", msg
            )
            assert found, (cause, msg)
            x_mm, y_mm, yaw_deg = (float(v) for v in found.groups())
            mountings[cause] = np.array([x_mm * 1e-3, y_mm * 1e-3, math.radians(yaw_deg)])
        T = mountings[key]
        assert np.hypot(*(T[:2] - l90.want[3:5])) < 1e-3, (key, T)
        assert abs(se2.wrap_angle(T[2] - l90.want[5])) < math.radians(1.0), (key, T)


def test_correct_data_with_the_nominal_mounting_still_calibrate(full: JointCalibration) -> None:
    assert full.wheels.radius_left_m > 0 and full.wheels.wheelbase_m > 0


# --------------------------------------------------------------------------- parts of the drive


def _z(sub: JointCalibration, whole: JointCalibration) -> Array:
    """Deviation from the whole drive in the sigma of the difference of nested estimates,
    ``sqrt(sigma_sub^2 - sigma_full^2)``."""
    var = np.diag(sub.covariance) - np.diag(whole.covariance)
    assert np.all(var > 0), var / np.diag(whole.covariance)
    return np.asarray((sub.values - whole.values) / np.sqrt(var))


@dataclass(frozen=True)
class Parts:
    """Calibrations of parts of the drive: prefixes and seeded random subsets."""

    prefixes: dict[float, tuple[JointCalibration, list[str]]]
    random_own: tuple[JointCalibration, list[str]]  # the first subset, its own model error
    random_fixed: list[JointCalibration]  # every subset, the whole drive's model error
    subsets: list[Array]


@pytest.fixture(scope="module")
def parts(l90: L90, full: JointCalibration) -> Parts:
    n = len(l90.sm)
    rng = np.random.default_rng(2013)
    subsets = [np.sort(rng.choice(n, int(s * n), replace=False)) for s in (0.35, 0.5, 0.65)]
    return Parts(
        {share: l90.solve(np.arange(int(share * n))) for share in (0.4, 0.6)},
        l90.solve(subsets[0]),
        [l90.solve(idx, model_sigma=full.model_sigma)[0] for idx in subsets],
        subsets,
    )


def test_prefixes_deviate_within_their_sigma(full: JointCalibration, parts: Parts) -> None:
    """The first 40 and 60 % of the drive lack the turns about the left wheel: the
    manoeuvre kinds that fix the scale differ from the whole drive's, and each kind brings
    its own offset. Before the model error was in the covariance, these prefixes came out
    3-6 of their sigmas from the whole (radii and wheelbase -3 to -5, V's y +4 to +6)."""
    z = []
    for sub, _ in parts.prefixes.values():
        # lacking kinds of manoeuvre, a prefix knows radii and wheelbase less well
        assert np.all(np.diag(sub.covariance)[:3] > 1.5 * np.diag(full.covariance)[:3])
        z.append(_z(sub, full))
    assert np.all(np.abs(z) < 3.0), np.round(z, 2)


def test_random_subsets_deviate_within_their_sigma(full: JointCalibration, parts: Parts) -> None:
    """Random subsets hold every kind of manoeuvre and share its offset with the whole: they
    differ from it by noise alone, a few tenths of the sigmas. Compared under the whole
    drive's model error (a subset's own estimate of it scatters by more than that
    difference), the deviations are N(0, 1): 18 values, none beyond 3.5, mean square below
    the chi-square(18) 99.9 % bound of 2.4."""
    z = [_z(sub, full) for sub in parts.random_fixed]
    assert np.all(np.abs(z) < 3.5), np.round(z, 2)
    assert float(np.mean(np.square(z))) < 2.4, np.round(z, 2)


def _weak(res: JointCalibration) -> set[str]:
    sd = np.sqrt(np.diag(res.covariance))
    x = res.values
    bound = np.array(
        [WEAK_RELATIVE * abs(x[0]), WEAK_RELATIVE * abs(x[1]), WEAK_RELATIVE * abs(x[2])]
        + [WEAK_POSITION_M] * 2
        + [WEAK_YAW_RAD]
    )
    return {name for name, s, b in zip(PARAMETER_NAMES, sd, bound) if s > b}


def test_warnings_follow_the_sigmas_and_the_missing_manoeuvres(l90: L90, parts: Parts) -> None:
    """On every part of the drive a parameter is warned about exactly when its 1-sigma is
    beyond the bound, and the advice is a manoeuvre the part lacks (never spot rotations
    for a part made mostly of them), judged from the covariance; a part of spot rotations
    alone cannot calibrate and says to add straight runs."""
    n = len(l90.sm)
    with pytest.raises(CalibrationError, match=r"almost no translation.*add straight runs"):
        l90.solve(np.arange(int(0.3 * n)))
    cases = [(np.arange(int(s * n)), r) for s, r in parts.prefixes.items()]
    cases.append((parts.subsets[0], parts.random_own))
    warned = 0
    for idx, (res, said) in cases:
        weak = [m for m in said if "poorly determined" in m]
        named = {m.split(": ")[1].split(" is poorly")[0] for m in weak}
        assert named == _weak(res), (named, _weak(res))
        warned += bool(weak)
        good = np.ones(len(idx), dtype=bool)
        kinds, scale = _kinds(_group(l90.dphi_l[idx], l90.dphi_r[idx], l90.sm[idx], None, good, 1))
        kinds, scale = kinds[res.inlier], scale[res.inlier]
        for m in weak:
            advised = [f for f in FAMILIES if re.search(f"add (more )?{re.escape(f.name)}", m)]
            assert len(advised) == 1, m
            share = scale[np.isin(kinds, advised[0].kinds)].sum() / scale.sum()
            assert share < 0.05 or "add more" in m, (m, share)
    # both prefixes lack the turns about the left wheel: their radii and wheelbase are warned
    # about (at 1.7-2.3 %); before, the 60 % prefix said 0.54 % and nothing
    assert warned >= 2
