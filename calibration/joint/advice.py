"""Advice on a poorly determined parameter: the manoeuvre families a drive can add and
how much each would cut the parameter's variance, judged from the fitted covariance."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from visiodometry.calibration.joint.kinds import KIND_SECTORS, _kinds
from visiodometry.calibration.joint.model import _Groups, _jacobian
from visiodometry.calibration.joint.noise import _Noise, _Whitener
from visiodometry.calibration.joint.result import PARAMETER_NAMES
from visiodometry.core import kinematics, se2

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: 1-sigma bounds beyond which a parameter is reported as poorly determined.
WEAK_RELATIVE = 0.01  # radii and wheelbase: 1 %
WEAK_POSITION_M = 0.005
WEAK_YAW_RAD = math.radians(1.0)


@dataclass(frozen=True)
class _Family:
    """A manoeuvre a drive can add, both ways: its name in the advice, its short name in
    the drive's content, its wheel increment directions ``(dphi_L, dphi_R)`` (wheel motion
    ``|dphi_L| + |dphi_R|`` of 2) and their kinds (sectors of :func:`_kinds`)."""

    name: str
    short: str
    directions: tuple[tuple[float, float], ...]
    kinds: tuple[int, ...]


FAMILIES = (
    _Family("spot rotations both ways", "spot rotations", ((-1, 1), (1, -1)), (3, 7)),
    _Family("straight runs forward and back", "straight runs", ((1, 1), (-1, -1)), (1, 5)),
    _Family(
        "turns about the standing right wheel (left wheel forward and back)",
        "turns about the right wheel",
        ((2, 0), (-2, 0)),
        (0, 4),
    ),
    _Family(
        "turns about the standing left wheel (right wheel forward and back)",
        "turns about the left wheel",
        ((0, 2), (0, -2)),
        (2, 6),
    ),
)

#: Adding a family must cut a variance by this share to be advised.
MIN_GAIN = 0.2


def _weak_parameters(x: Array, cov: Array) -> list[tuple[int, str]]:
    """Parameters whose 1-sigma exceeds the bounds, with the 1-sigma as said."""
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    out = []
    for i in range(6):
        if i < 3:
            weak = sd[i] > WEAK_RELATIVE * abs(x[i])
            what = f"{100 * sd[i] / abs(x[i]):.2g} %"
        elif i < 5:
            weak = sd[i] > WEAK_POSITION_M
            what = f"{sd[i] * 1e3:.2g} mm"
        else:
            weak = sd[i] > WEAK_YAW_RAD
            what = f"{math.degrees(sd[i]):.2g} degrees"
        if weak:
            out.append((i, what))
    return out


def _content(kinds: IntArray, scale: Array, active: npt.NDArray[np.bool_]) -> str:
    """The drive's share of wheel motion in each manoeuvre family, as said."""
    total = float(np.sum(scale[active]))
    parts = []
    for fam in FAMILIES:
        share = float(np.sum(scale[active & np.isin(kinds, fam.kinds)]))
        parts.append(f"{100 * share / total if total > 0 else 0.0:.0f} % {fam.short}")
    return ", ".join(parts)


def _family_gains(
    groups: _Groups, x: Array, noise: _Noise, active: npt.NDArray[np.bool_]
) -> dict[str, Array]:
    """Per family: the share by which adding it would cut each parameter's variance.

    The addition is as many residuals per direction as the drive has in a typical kind,
    each with the drive's median wheel motion and noise, and V's motion exactly as the
    estimate predicts. A direction of a kind the drive already holds shares that kind's
    model error (more of the same helps only against the noise); a new kind brings its own.
    """
    kinds, scale = _kinds(groups)
    idx = np.flatnonzero(active)
    counts = np.bincount(kinds[idx], minlength=KIND_SECTORS + 1)[:KIND_SECTORS]
    n_add = max(10, int(np.median(counts[counts > 0])))
    sizes = (np.abs(groups.phi_l) + np.abs(groups.phi_r)).sum(axis=1)
    size = float(np.median(sizes[idx]))
    unit = float(np.median(sizes[sizes > 0]))  # what _kinds divides by
    block = np.median(noise.blocks[idx], axis=0)
    B = np.eye(6)
    B[3:5, 3:5] = se2.rot2(float(x[5]))
    J_all = _jacobian(groups, x)[idx]
    base = _Noise(noise.blocks[idx], None, kinds[idx], scale[idx], noise.model_var)
    Jw = _Whitener.build(base, np.ones(len(idx), dtype=bool)).apply(J_all).reshape(-1, 6)
    before = np.diag(B @ np.linalg.inv(Jw.T @ Jw) @ B.T)
    out: dict[str, Array] = {}
    for fam in FAMILIES:
        steps = np.array([d for d in fam.directions for _ in range(n_add)]) * (size / 2.0)
        W = kinematics.arc_motion(steps[:, 0] * x[0], steps[:, 1] * x[1], float(x[2]))
        extra = _Groups(
            steps[:, :1],
            steps[:, 1:],
            se2.conjugate(se2.inverse(x[3:]), W),  # T^-1 W T: what V sees, exactly
            None,
            np.zeros((len(steps), 2), dtype=np.int64),
            np.zeros(len(steps), dtype=np.int64),
        )
        aug = _Noise(
            np.concatenate([noise.blocks[idx], np.broadcast_to(block, (len(steps), 3, 3))]),
            None,
            np.concatenate([kinds[idx], _kinds(extra)[0]]),
            np.concatenate([scale[idx], np.full(len(steps), size / unit)]),
            noise.model_var,
        )
        J = np.concatenate([J_all, _jacobian(extra, x)])
        Jw = _Whitener.build(aug, np.ones(len(J), dtype=bool)).apply(J).reshape(-1, 6)
        after = np.diag(B @ np.linalg.inv(Jw.T @ Jw) @ B.T)
        out[fam.name] = 1.0 - after / before
    return out


def _advice(
    weak: list[tuple[int, str]],
    fit_weak: set[int],
    gains: dict[str, Array],
    content: str,
    kinds: IntArray,
    active: npt.NDArray[np.bool_],
) -> list[str]:
    """One warning per weak parameter, with the family that would help it most (or the
    camera scale, when only its uncertainty makes the parameter weak)."""
    out = []
    present = set(np.unique(kinds[active]).tolist())
    for i, what in weak:
        head = f"joint calibration: {PARAMETER_NAMES[i]} is poorly determined (1-sigma {what}"
        if i not in fit_weak:
            out.append(
                f"{head}, mostly from the camera scale's uncertainty); calibrate the camera "
                "scale more precisely (tape calibration: longer tape, more placements)"
            )
            continue
        best = max(gains, key=lambda name: float(gains[name][i]))
        gain = float(gains[best][i])
        head = f"{head}; the drive holds {content})"
        if gain >= MIN_GAIN:
            fam = next(f for f in FAMILIES if f.name == best)
            more = "more " if set(fam.kinds) <= present else ""
            out.append(
                f"{head}; add {more}{best} to the calibration drive (they would cut its "
                f"variance by {100 * gain:.0f} %)"
            )
        else:
            out.append(
                f"{head}; no manoeuvre would cut its variance by {100 * MIN_GAIN:.0f} %: the "
                "manoeuvres disagree by more than their noise (model error between kinds of "
                "manoeuvre); check the time alignment of wheels and V"
            )
    return out
