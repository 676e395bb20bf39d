"""Tape-measure camera calibration as one least-squares problem (paper §3.1).

A measuring tape laid on the ground across the views of all cameras is a 1-D calibration
object with metric marks: its straight edge is a line, its graduations are points on that
line at known readings. For every placement of the tape and every camera we have the pixel
positions ``(u, v)`` of graduation marks on the edge and their readings ``r`` (metres).

Model (the affine camera of ``visiodometry.core.rig``): camera ``i`` maps a pixel to the V frame
as ``p = O_i + A_i ((u, v) - centre_i)`` with::

    A_i = R(yaw_i) @ diag(1, -1 if mirrored) @ s_i * [[1, shear_i], [0, aspect_i]]

Placement ``j`` is a line in V: the point at reading ``r`` is ``Q_j + (r - rbar_j) d(alpha_j)``,
with ``rbar_j`` the mean reading of its marks (which keeps ``Q_j`` inside the views and
uncorrelated with ``alpha_j``). The residual of a mark is the mapped mark minus that point,
``e_m = O_i + A_i w - Q_j - (r - rbar_j) d_j`` (metres); it is weighted as
``e_px = A_i^-1 e_m`` because marks are located in the image with isotropic pixel noise, which
makes the fit maximum-likelihood.

Unknowns: every camera's scale ``s_i``; optionally its aspect (PAL resampling); for every
camera but the first its ``yaw_i`` and origin ``O_i`` in V (camera 1's scene frame *is* V:
``yaw_1 = 0``, ``O_1 = 0``, the gauge); and ``(Q_j, alpha_j)`` of each placement as nuisance
parameters. The mirror and the shear come from the nominal cameras and are held fixed.

What the data determine: one placement crossing two cameras fixes both scales (the
readings), the second camera's yaw (the line's direction) and its origin (the readings
along the line, the line's offset across it). The pixel aspect needs placements that run at
different angles to the image axes; asked for without them it is kept at its nominal value
with a warning.

The paper's method (fit a line per image, rotate, read off scale and offsets, take
differences) is the closed-form start here; the joint fit then uses all marks of all
placements at once and gives uncertainties.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from visiodometry.calibration.tape_model import (
    _camera_values,
    _Fixed,
    _Layout,
    _levenberg_marquardt,
    _Problem,
    _upper,
)
from visiodometry.core import se2
from visiodometry.core.errors import CalibrationError, CalibrationWarning, InputError
from visiodometry.core.rig import Camera

# The marks are plain data of the core; importable from here as before.
from visiodometry.core.tape_marks import MarksLike as MarksLike
from visiodometry.core.tape_marks import TapeMarks as TapeMarks
from visiodometry.core.tape_marks import as_tape_marks as as_tape_marks

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: A mark is an outlier when its residual exceeds this many sigma: the chi-square (2 dof)
#: quantile at 1e-4, so a clean set of a few thousand marks flags none.
OUTLIER_SIGMA = math.sqrt(-2.0 * math.log(1e-4))

#: Placements must differ by at least this much in their (folded) angle to the image axes
#: for the pixel aspect to be observable: it changes the scale along v but not along u, so
#: only lines that run differently with respect to u and v separate it from the scale.
ASPECT_MIN_SPREAD_RAD = math.radians(30.0)


@dataclass(frozen=True, eq=False)
class TapeCalibration:
    """The result of :func:`calibrate_tape`.

    ``cameras`` are the calibrated cameras (same names, sizes, mirror and shear as the
    nominal ones). ``parameter_names`` label the rows of ``covariance``, the 1-sigma
    covariance of the camera parameters (placement lines marginalised), with the rig's
    dotted names: ``cameras[i].scale_m_per_px``, ``cameras[i].aspect``, ``cameras[i].yaw_rad``,
    ``cameras[i].origin_m[0]``, ``cameras[i].origin_m[1]``. Per mark (rows of the input
    ``marks``): ``residual_px`` (observed minus predicted pixel) and ``residual_m`` (mapped
    mark minus the point at its reading on its placement's line), and ``inlier`` (False for
    marks excluded as outliers). ``lines`` holds each placement's ``(x_m, y_m, angle_rad)``:
    the point at the placement's mean reading ``line_reading_m`` and the direction of
    increasing readings, in V. ``sigma_px`` is the mark noise used for the covariance (given,
    or estimated from the residuals).
    """

    cameras: tuple[Camera, ...]
    parameter_names: tuple[str, ...]
    covariance: Array
    marks: TapeMarks
    residual_px: Array
    residual_m: Array
    inlier: npt.NDArray[np.bool_]
    placements: tuple[str, ...]
    lines: Array
    line_reading_m: Array
    sigma_px: float
    sigma_estimated: bool
    aspect_estimated: tuple[bool, ...]
    warnings: tuple[str, ...] = field(default=())

    @property
    def uncertainty(self) -> dict[str, float]:
        """1-sigma of each camera parameter, keyed by its dotted rig name."""
        sd = np.sqrt(np.maximum(np.diag(self.covariance), 0.0))
        return {name: float(s) for name, s in zip(self.parameter_names, sd)}

    def residual_stats(self) -> dict[str, float | int]:
        """Residual statistics of the inlier marks (RMS and max in px and mm), and counts."""
        e_px = np.linalg.norm(self.residual_px[self.inlier], axis=1)
        e_mm = np.linalg.norm(self.residual_m[self.inlier], axis=1) * 1e3
        return {
            "marks": len(self.marks),
            "outliers": int(np.count_nonzero(~self.inlier)),
            "placements": len(self.placements),
            "rms_px": float(np.sqrt(np.mean(e_px**2))),
            "max_px": float(e_px.max()),
            "rms_mm": float(np.sqrt(np.mean(e_mm**2))),
            "max_mm": float(e_mm.max()),
            "sigma_px": self.sigma_px,
        }


# --------------------------------------------------------------------------- validation


def _check_groups(
    marks: TapeMarks, cam: IntArray, plc: IntArray, cameras: Sequence[Camera], placements: list[str]
) -> None:
    """Duplicates, too few marks, and placements that connect no cameras: one-line errors."""
    names = [c.name for c in cameras]
    for i, name in enumerate(names):
        count = int(np.count_nonzero(cam == i))
        if count < 3:
            raise CalibrationError(
                f"tape calibration: camera {name!r} has {count} marks, at least 3 are needed; "
                "lay the tape across its view so that several graduations are visible"
            )
    uv = marks.uv_px
    for j in range(len(placements)):
        for i in range(len(names)):
            rows = np.flatnonzero((plc == j) & (cam == i))
            if len(rows) < 2:
                continue
            r = marks.reading_m[rows]
            pts = uv[rows]
            d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=-1)
            iu = np.triu_indices(len(rows), 1)
            close = np.flatnonzero(d[iu] < 1e-6)
            if len(close):
                a, b = rows[iu[0][close[0]]], rows[iu[1][close[0]]]
                what = (
                    "the same mark twice"
                    if r[iu[0][close[0]]] == r[iu[1][close[0]]]
                    else ("two different readings at the same pixel")
                )
                raise InputError(
                    f"tape marks rows {a} and {b}: placement {placements[j]!r}, camera "
                    f"{names[i]!r} has {what}; each graduation must appear once, at the "
                    "pixel where its centre line meets the tape's edge"
                )


def _group_fit(w: Array, rho: Array, M: Array) -> tuple[Array, Array] | None:
    """Linear fit ``M U w ~ q0 + rho * b`` of one placement in one camera (unit scale)."""
    if np.ptp(rho) <= 0:
        return None
    X = np.stack([np.ones_like(rho), rho], axis=-1)
    coef, *_ = np.linalg.lstsq(X, w @ M.T, rcond=None)
    return coef[0], coef[1]


def _initial_guess(problem: _Problem, cameras: Sequence[Camera], placements: list[str]) -> Array:
    """Closed form (the paper's procedure): per image a line fit, then chain the frames."""
    lay, fixed = problem.lay, problem.fixed
    c, p = lay.n_cameras, lay.n_placements
    fits: dict[tuple[int, int], tuple[Array, Array]] = {}
    for j in range(p):
        for i in range(c):
            sel = (problem.plc == j) & (problem.cam == i)
            if np.count_nonzero(sel) < 2:
                continue
            MU = fixed.mirror[i] @ _upper(fixed.aspect[i : i + 1], fixed.shear[i : i + 1])[0]
            fit = _group_fit(problem.w[sel], problem.rho[sel], MU)
            if fit is not None and np.linalg.norm(fit[1]) > 0:
                fits[(j, i)] = fit
    scale = np.full(c, np.nan)
    for i in range(c):
        vals = [1.0 / np.linalg.norm(b) for (_, ii), (_, b) in fits.items() if ii == i]
        if not vals:
            raise CalibrationError(
                f"tape calibration: camera {cameras[i].name!r} has no placement with two "
                "different readings, so its scale is unknown; lay the tape so that at least "
                "two graduations are visible in one image"
            )
        scale[i] = float(np.median(vals))
    yaw = np.full(c, np.nan)
    origin = np.full((c, 2), np.nan)
    yaw[0], origin[0] = 0.0, (0.0, 0.0)
    line = np.full((p, 3), np.nan)
    changed = True
    while changed:
        changed = False
        for (j, i), (q0, b) in fits.items():
            if np.isfinite(yaw[i]) and not np.isfinite(line[j, 2]):
                R = se2.rot2(float(yaw[i]))
                line[j, :2] = origin[i] + R @ (scale[i] * q0)
                line[j, 2] = yaw[i] + math.atan2(b[1], b[0])
                changed = True
        for i in range(1, c):
            if np.isfinite(yaw[i]):
                continue
            known = [(j, f) for (j, ii), f in fits.items() if ii == i and np.isfinite(line[j, 2])]
            if not known:
                continue
            diffs = [line[j, 2] - math.atan2(b[1], b[0]) for j, (_, b) in known]
            yaw[i] = math.atan2(np.mean(np.sin(diffs)), np.mean(np.cos(diffs)))
            R = se2.rot2(float(yaw[i]))
            origin[i] = np.mean([line[j, :2] - R @ (scale[i] * q0) for j, (q0, _) in known], axis=0)
            changed = True
    for i in range(1, c):
        if not np.isfinite(yaw[i]):
            raise CalibrationError(
                f"tape calibration: no tape placement links camera {cameras[i].name!r} to "
                f"camera {cameras[0].name!r}; lay the tape so that it crosses both views at once"
            )
    for j in range(p):
        if not np.isfinite(line[j, 2]):
            raise CalibrationError(
                f"tape calibration: placement {placements[j]!r} has no image with two different "
                "readings; drop it or add its marks"
            )
    x = np.zeros(lay.size)
    for i in range(c):
        x[lay.scale_idx[i]] = scale[i]
        if lay.aspect_idx[i] >= 0:
            x[lay.aspect_idx[i]] = fixed.aspect[i]
        if lay.yaw_idx[i] >= 0:
            x[lay.yaw_idx[i]] = yaw[i]
            x[lay.origin_idx[i] : lay.origin_idx[i] + 2] = origin[i]
    x[lay.line_idx :] = line.ravel()
    return x


def _aspect_observable(problem: _Problem, i: int, n_placements: int) -> tuple[bool, float]:
    """Whether camera ``i``'s placements run at different angles to the image axes."""
    folded = []
    for j in range(n_placements):
        sel = (problem.plc == j) & (problem.cam == i)
        if np.count_nonzero(sel) < 2 or np.ptp(problem.rho[sel]) <= 0:
            continue
        w = problem.w[sel]
        X = np.stack([np.ones(len(w)), problem.rho[sel]], axis=-1)
        b = np.linalg.lstsq(X, w, rcond=None)[0][1]
        ang = abs(math.atan2(b[1], b[0])) % math.pi
        ang = min(ang, math.pi - ang)  # angle to the u axis, 0..90 degrees
        folded.append(ang)
    spread = float(np.ptp(folded)) if folded else 0.0
    return spread >= ASPECT_MIN_SPREAD_RAD, spread


def calibrate_tape(
    marks: TapeMarks | MarksLike,
    cameras: Sequence[Camera],
    *,
    estimate_aspect: bool = False,
    mark_sigma_px: float | None = None,
    reject_outliers: bool = True,
    outlier_floor_px: float = 0.5,
) -> TapeCalibration:
    """Calibrate the cameras' pixel-to-ground maps and scene origins from tape marks.

    Paper §3.1 as one least-squares problem over all placements and cameras (see the
    module docstring for the model and residual).

    Parameters
    ----------
    marks
        The graduation marks (one row per mark): :class:`TapeMarks` or any object with its
        five columns (``visiodometry.datasets.marks.read_marks`` gives one); ``marks.camera`` must
        name
        cameras of ``cameras``.
    cameras
        The nominal cameras, the first defining V. Their names, image sizes, mirror and
        shear are kept; their aspect is kept unless ``estimate_aspect``; their scale, yaw
        and origin are not used (the closed-form start needs no guess).
    estimate_aspect
        Also estimate each camera's pixel aspect (PAL resampling). Observable only from
        placements at different angles to the image axes; where it is not, the nominal
        aspect is kept and a :class:`~visiodometry.core.errors.CalibrationWarning` says so.
    mark_sigma_px
        1-sigma mark localisation noise in pixels for the covariance and the outlier test;
        by default it is estimated from the residuals.
    reject_outliers
        Exclude marks whose residual exceeds ``OUTLIER_SIGMA`` sigma (and
        ``outlier_floor_px``) and fit again; each is reported in a warning.

    Returns
    -------
    TapeCalibration
        Cameras, covariance of their parameters, per-mark residuals and warnings.

    Raises
    ------
    CalibrationError
        Too few marks in a camera, a camera no placement links to the first, a camera with
        no two different readings.
    InputError
        Unknown camera names, duplicate readings or duplicate pixels in one image.
    """
    marks = as_tape_marks(marks)
    cameras = tuple(cameras)
    if not cameras:
        raise InputError("tape calibration: expected at least one camera")
    names = [c.name for c in cameras]
    unknown = sorted(set(marks.camera.tolist()) - set(names))
    if unknown:
        raise InputError(
            f"tape marks: camera {unknown[0]!r} is not in the rig; cameras are {names}"
        )
    if mark_sigma_px is not None and not (math.isfinite(mark_sigma_px) and mark_sigma_px > 0):
        raise InputError(f"mark_sigma_px: expected a positive number, got {mark_sigma_px!r}")
    placements = list(dict.fromkeys(marks.placement.tolist()))
    cam_index = {n: i for i, n in enumerate(names)}
    plc_index = {n: j for j, n in enumerate(placements)}
    cam = np.array([cam_index[c] for c in marks.camera], dtype=np.int64)
    plc = np.array([plc_index[p] for p in marks.placement], dtype=np.int64)
    _check_groups(marks, cam, plc, cameras, placements)

    params = [c.parameters() for c in cameras]
    fixed = _Fixed(
        mirror=np.stack([np.diag([1.0, -1.0 if p["mirrored"] else 1.0]) for p in params]),
        shear=np.array([float(p["shear"]) for p in params]),
        aspect=np.array([float(p["aspect"]) for p in params]),
        centre=np.stack([c.centre_px for c in cameras]),
    )
    rbar = np.array([marks.reading_m[plc == j].mean() for j in range(len(placements))])
    w = marks.uv_px - fixed.centre[cam]
    rho = marks.reading_m - rbar[plc]
    messages: list[str] = []

    probe = _Problem(
        cam,
        plc,
        w,
        rho,
        _Layout.build(len(cameras), len(placements), [False] * len(cameras)),
        fixed,
    )
    aspect = [False] * len(cameras)
    if estimate_aspect:
        for i, name in enumerate(names):
            ok, spread = _aspect_observable(probe, i, len(placements))
            if ok:
                aspect[i] = True
            else:
                messages.append(
                    f"tape calibration: the pixel aspect of camera {name!r} is not observable: "
                    f"its placements run within {math.degrees(spread):.1f} degrees of the same "
                    f"angle to the image axes; kept the nominal aspect {fixed.aspect[i]:.6f}; "
                    "lay the tape once along the image rows and once at 45 degrees or more to them"
                )
    lay = _Layout.build(len(cameras), len(placements), aspect)

    inlier = np.ones(len(marks), dtype=bool)
    x0 = _initial_guess(_Problem(cam, plc, w, rho, lay, fixed), cameras, placements)
    for _ in range(8):
        sub = _Problem(cam[inlier], plc[inlier], w[inlier], rho[inlier], lay, fixed)
        _check_still_solvable(sub, cameras, placements)
        x, J = _levenberg_marquardt(sub, x0)
        full = _Problem(cam, plc, w, rho, lay, fixed)
        e_px, e_m, _ = full.residual(x)
        dof = 2 * int(np.count_nonzero(inlier)) - lay.size
        norm = np.linalg.norm(e_px, axis=1)
        if mark_sigma_px is not None:
            sigma = float(mark_sigma_px)
        else:
            # robust: the median of |e|^2 of 2-D Gaussian noise is 2 ln 2 sigma^2
            sigma = float(np.sqrt(np.median(norm[inlier] ** 2) / (2.0 * math.log(2.0))))
        if not reject_outliers:
            break
        threshold = max(OUTLIER_SIGMA * sigma, outlier_floor_px)
        new_inlier = norm <= threshold
        if np.array_equal(new_inlier, inlier) or np.count_nonzero(new_inlier) < lay.size:
            break
        inlier = new_inlier
        x0 = x
    for k in np.flatnonzero(~inlier):
        messages.append(
            f"tape calibration: mark {k} (placement {str(marks.placement[k])!r}, camera "
            f"{str(marks.camera[k])!r}, reading {marks.reading_m[k]:.4f} m) is {norm[k]:.2f} px "
            f"({norm[k] / max(sigma, 1e-12):.1f} sigma) off its line; excluded; "
            "check its reading and position"
        )
    if mark_sigma_px is None:
        # the unbiased estimate for the covariance, from the inliers
        sub_e = e_px[inlier]
        sigma = float(np.sqrt(np.sum(sub_e**2) / max(dof, 1)))
    H = J.T @ J
    scale = np.sqrt(np.maximum(np.diag(H), 1e-300))
    Hs = H / np.outer(scale, scale)
    cond = np.linalg.cond(Hs)
    if not np.isfinite(cond) or cond > 1e12:
        raise CalibrationError(
            f"tape calibration: the marks do not determine {_weakest(Hs, lay, placements)}; "
            "lay the tape across both views, with graduations visible along the whole view"
        )
    cov_full = np.linalg.inv(Hs) / np.outer(scale, scale) * sigma**2
    cov = cov_full[: lay.line_idx, : lay.line_idx]

    s, a, yaw, origin = _camera_values(x, lay, fixed)
    out_cams = tuple(
        Camera.from_parameters(
            cam_i.name,
            width_px=cam_i.width_px,
            height_px=cam_i.height_px,
            scale_m_per_px=float(s[i]),
            aspect=float(a[i]),
            shear=float(fixed.shear[i]),
            yaw_rad=float(yaw[i]),
            mirrored=bool(params[i]["mirrored"]),
            origin_m=origin[i],
        )
        for i, cam_i in enumerate(cameras)
    )
    for m in messages:
        warnings.warn(m, CalibrationWarning, stacklevel=2)
    lines = x[lay.line_idx :].reshape(-1, 3).copy()
    lines[:, 2] = se2.wrap_angle(lines[:, 2])
    return TapeCalibration(
        cameras=out_cams,
        parameter_names=tuple(lay.names()),
        covariance=cov,
        marks=marks,
        residual_px=e_px,
        residual_m=e_m,
        inlier=inlier,
        placements=tuple(placements),
        lines=lines,
        line_reading_m=rbar,
        sigma_px=sigma,
        sigma_estimated=mark_sigma_px is None,
        aspect_estimated=tuple(aspect),
        warnings=tuple(messages),
    )


def _check_still_solvable(
    problem: _Problem, cameras: Sequence[Camera], placements: list[str]
) -> None:
    """After excluding outliers, every camera still needs marks and every placement a line."""
    for i, cam in enumerate(cameras):
        if np.count_nonzero(problem.cam == i) < 3:
            raise CalibrationError(
                f"tape calibration: camera {cam.name!r} keeps fewer than 3 marks after removing "
                "outliers; check the marks' readings or add a placement"
            )
    for j, name in enumerate(placements):
        if np.count_nonzero(problem.plc == j) < 2:
            raise CalibrationError(
                f"tape calibration: placement {name!r} keeps fewer than 2 marks after removing "
                "outliers; check its marks or drop it"
            )


def _weakest(Hs: Array, lay: _Layout, placements: list[str]) -> str:
    """The parameter that dominates the least-determined direction of the normal matrix."""
    _, evecs = np.linalg.eigh(Hs)
    k = int(np.argmax(np.abs(evecs[:, 0])))
    if k < lay.line_idx:
        return lay.names()[k]
    return f"the line of placement {placements[(k - lay.line_idx) // 3]!r}"
