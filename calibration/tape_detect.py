"""Tape marks found in tape images: the straight edge, its graduations, their readings.

The input of the tape calibration (``visiodometry.calibration.tape``, paper §3.1) is where each
graduation's centre line meets the tape's straight edge, and its reading. A person can click
those; this module finds them, given the graduation pitch and one known reading per image
(the graduation nearest the image centre, which whoever takes the photographs notes).

Method, per image:

1. The tape is the bright region (Otsu threshold of a clearly two-level image, closed over
   the graduation lines). Its boundary holds one or two long straight edges (RANSAC lines).
2. The *reading* edge is the one with graduations: a strip just inside the tape, parallel to
   the edge, shows dark dips at a regular pitch there and none along the plain edge.
3. The edge is located to sub-pixel accuracy between the graduations: across it, where the
   intensity crosses halfway from ground to tape (blur and pixel integration are symmetric
   about the true edge, so the half-way crossing is unbiased), then a line through those.
4. Each graduation's centre line is fitted to the raw pixels of the rows (or columns) that
   cross it, in a depth band inside the tape: a dark box blurred by a Gaussian and
   integrated over each pixel, with the box width and the blur shared by all graduations of
   the image (a single line covers too few pixels to tell its position from its width).
   A darkness centroid of a line a pixel or two wide is biased by up to a tenth of a pixel,
   depending on where the line falls within the pixel; the fitted model is not. The mark is
   where that line meets the edge.
5. Readings: consecutive graduations differ by one pitch; the direction of increasing
   readings follows from the tape's convention (seen from above, the body lies to the right
   when facing increasing readings) and the camera's mirror, which flips left and right in
   the image; the graduation nearest the image centre (on the ground, through the nominal
   camera) carries the known reading. The longer graduations every 5 and 10 pitches check
   it and correct it by one graduation where the note is ambiguous.

When there is no tape, no straight edge, or no graduated edge in view, a
:class:`~visiodometry.core.errors.CalibrationError` says which and what was expected.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from visiodometry.calibration.tape_profiles import (
    _Edge,
    _fit_profiles,
    _Profiles,
    _profiles,
)
from visiodometry.core.checks import finite_array
from visiodometry.core.errors import CalibrationError, InputError
from visiodometry.core.rig import Camera
from visiodometry.core.tape_marks import TapeMarks

Array = npt.NDArray[np.float64]

#: Graduation pitch of a metric tape (1 mm).
PITCH_M = 1e-3

#: Otsu's separability (between-class over total variance) of the image smoothed by
#: ``REGION_BLUR_PX``: a bright band on darker ground is two-level (0.72 to 0.96 on the
#: simulator's carpet, concrete, grass and gravel); ground alone is one level (0.61 to 0.68
#: there; a Gaussian spread gives 2/pi = 0.64).
MIN_SEPARABILITY = 0.70

#: Blur (px, after a 5 px grey dilation that removes the graduation lines) before the tape
#: region is thresholded: it evens out ground texture, which does not belong in the
#: region's outline.
REGION_BLUR_PX = 3.0

#: Depth band inside the tape (in pitches) where graduations are sampled: deeper than the
#: blur of the edge, shallower than the shortest graduation (2.5 pitches on common tapes).
BAND = (0.3, 2.2)


@dataclass(frozen=True, eq=False)
class DetectedTape:
    """Marks found in one image.

    ``uv_px`` ``(n, 2)`` are the marks (graduation centre line meets the edge), ``reading_m``
    their readings, in order of increasing reading; ``edge_point_px`` and
    ``edge_direction_px`` the reading edge (unit direction of increasing readings),
    ``body_normal_px`` the unit normal into the tape; ``spacing_px`` the graduation spacing
    along the edge; ``length_class`` per mark 1, 5 or 10 (how long its graduation is) or 0
    where the line runs out of the image; ``edge_rms_px`` the scatter of the edge points
    about the fitted line; ``notes`` what the detector noticed (a corrected or unchecked
    reading).
    """

    uv_px: Array
    reading_m: Array
    edge_point_px: Array
    edge_direction_px: Array
    body_normal_px: Array
    spacing_px: float
    length_class: npt.NDArray[np.int64]
    edge_rms_px: float
    notes: tuple[str, ...] = field(default=())


def _no_tape(where: str, why: str) -> CalibrationError:
    return CalibrationError(
        f"tape detection: {where}: no tape found: {why}; expected a bright tape with dark "
        "graduations from its straight edge across the view"
    )


def _gray(image: npt.ArrayLike, where: str) -> Array:
    """The image as float grey levels in [0, 1] (0.5 and 99.5 percentiles)."""
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] in (3, 4):
        a = a[..., :3].mean(axis=2)
    if a.ndim != 2 or min(a.shape) < 16:
        raise InputError(f"tape detection: {where}: expected a grey image (H, W), got {a.shape}")
    g = a.astype(float)
    if not np.all(np.isfinite(g)):
        raise InputError(f"tape detection: {where}: the image holds NaN or infinite values")
    lo, hi = np.percentile(g, [0.5, 99.5])
    if hi - lo <= 0:
        raise _no_tape(where, "the image is uniform")
    return np.asarray((g - lo) / (hi - lo), dtype=float)


def _otsu(g: Array) -> tuple[float, float]:
    """Otsu threshold of ``g`` (in [0, 1]) and the separability it reaches."""
    hist, edges = np.histogram(np.clip(g, 0, 1), bins=256, range=(0.0, 1.0))
    p = hist.astype(float) / hist.sum()
    centres = 0.5 * (edges[:-1] + edges[1:])
    w0 = np.cumsum(p)
    m = np.cumsum(p * centres)
    mt = m[-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (mt * w0 - m) ** 2 / (w0 * (1 - w0))
    between[~np.isfinite(between)] = 0.0
    k = int(np.argmax(between))
    total = float(np.sum(p * (centres - mt) ** 2))
    return float(centres[k]), float(between[k] / total) if total > 0 else 0.0


def _sample(g: Array, u: Array, v: Array) -> Array:
    """Bilinear samples of ``g`` at float pixel coordinates (NaN outside), shaped like ``u``."""
    import cv2

    shape = np.shape(u)
    cols = 1024  # OpenCV's remap takes maps of fewer than 32767 columns
    flat_u = np.asarray(u, dtype=np.float32).ravel()
    pad = (-len(flat_u)) % cols
    zeros = np.zeros(pad, np.float32)
    map_u = np.concatenate([flat_u, zeros]).reshape(-1, cols)
    map_v = np.concatenate([np.asarray(v, dtype=np.float32).ravel(), zeros]).reshape(-1, cols)
    out = cv2.remap(
        g.astype(np.float32),
        map_u,
        map_v,
        interpolation=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=float("nan"),
    )
    return np.asarray(out, dtype=float).ravel()[: int(np.prod(shape))].reshape(shape)


def _strip(g: Array, edge: _Edge, s: Array, t: Array) -> Array:
    """Samples on the grid ``p0 + s e + t n``: rows ``t``, columns ``s``."""
    S, T = np.meshgrid(s, t)
    return _sample(
        g,
        edge.p0[0] + S * edge.e[0] + T * edge.n[0],
        edge.p0[1] + S * edge.e[1] + T * edge.n[1],
    )


def _ransac_lines(pts: Array, *, min_inliers: int, tol: float = 1.5) -> list[tuple[Array, Array]]:
    """Up to two dominant lines ``(point, unit direction)`` through boundary points."""
    rng = np.random.default_rng(0)  # deterministic: the same image gives the same marks
    lines: list[tuple[Array, Array]] = []
    remaining = pts
    for _ in range(2):
        if len(remaining) < min_inliers:
            break
        # 300 candidate lines through two points each (drawn one pair at a time, as the
        # seeded generator always gave them), scored together
        pairs = np.array([rng.choice(len(remaining), 2, replace=False) for _ in range(300)])
        d = remaining[pairs[:, 1]] - remaining[pairs[:, 0]]
        norm = np.hypot(d[:, 0], d[:, 1])
        long = np.flatnonzero(norm >= 10)
        if not len(long):
            break
        nrm = np.stack([-d[long, 1], d[long, 0]], axis=-1) / norm[long, None]
        rel = remaining[None] - remaining[pairs[long, 0]][:, None]  # (candidates, points, 2)
        inl = np.abs((rel @ nrm[:, :, None])[..., 0]) < tol
        best = inl[np.argmax(inl.sum(axis=1))]  # the first of the most supported
        if best.sum() < min_inliers:
            break
        sel = remaining[best]
        c = sel.mean(axis=0)
        _, _, vt = np.linalg.svd(sel - c, full_matrices=False)
        lines.append((c, vt[0]))
        remaining = remaining[~best]
    return lines


def _extent(p0: Array, e: Array, shape: tuple[int, ...], margin: float) -> tuple[float, float]:
    """Range of ``s`` for which ``p0 + s e`` lies ``margin`` inside the image."""
    h, w = shape
    lo, hi = -1e9, 1e9
    for k, size in ((0, w), (1, h)):
        if abs(e[k]) < 1e-12:
            if not margin <= p0[k] <= size - 1 - margin:
                return 0.0, 0.0
            continue
        a = (margin - p0[k]) / e[k]
        b = (size - 1 - margin - p0[k]) / e[k]
        lo, hi = max(lo, min(a, b)), min(hi, max(a, b))
    return (lo, hi) if hi > lo else (0.0, 0.0)


def _dips(profile: Array, max_width: float) -> Array:
    """Centres (in samples) of the dark dips of a 1-D profile (runs darker than 40 % of
    the deepest, narrower than ``max_width`` samples)."""
    finite = np.isfinite(profile)
    if finite.sum() < 8:
        return np.zeros(0)
    base = np.nanpercentile(profile, 80)
    dark = np.where(finite, base - profile, 0.0)
    peak = np.nanpercentile(dark, 99)
    if peak <= 0.08:  # no line darker than 8 % of the ground-to-tape range
        return np.zeros(0)
    above = dark > 0.4 * peak
    # the runs of dark samples, from where they start to where they stop
    change = np.diff(np.concatenate([[0], above.astype(np.int8), [0]]))
    start, stop = np.flatnonzero(change == 1), np.flatnonzero(change == -1)
    if not len(start):
        return np.zeros(0)
    # weighted sums over each run and the light gap after it, which weighs nothing
    w = np.where(above, dark, 0.0)
    mass = np.add.reduceat(w, start)
    moment = np.add.reduceat(w * np.arange(len(w)), start)
    return np.asarray((moment / mass)[stop - start < max_width], dtype=float)


def _coarse_graduations(g: Array, edge: _Edge, spacing_guess: float, unit: float) -> Array:
    """Graduation positions along the edge (px from ``p0``), to a pixel or so."""
    s0, s1 = edge.s_range
    s = np.arange(s0, s1, 0.25)
    t = np.linspace(BAND[0], BAND[1], 10) * unit
    block = _strip(g, edge, s, t)
    finite = np.isfinite(block)
    count = finite.sum(axis=0)
    profile = np.where(
        count > 0, np.where(finite, block, 0.0).sum(axis=0) / np.maximum(count, 1), np.nan
    )
    dips = _dips(profile, 0.6 * spacing_guess / 0.25)
    return np.asarray(np.interp(dips, np.arange(len(s)), s), dtype=float)


def _locate_edge(
    g: Array, edge: _Edge, coarse: Array, spacing: float, *, reach: float
) -> tuple[_Edge, float]:
    """The edge to sub-pixel accuracy from its half-way crossings between graduations.

    The ground and tape levels are taken ``reach / 2`` to ``reach`` px either side, and the
    crossing is searched within ``reach`` px: wide for the first estimate (from a blurred
    outline, off by a few pixels), narrow once the edge is close (a textured ground varies
    too much further out).
    """
    s0, s1 = edge.s_range
    t = np.arange(-2.0 * reach, 2.0 * reach + 0.01, 0.1)
    cols = np.arange(s0, s1, 1.0)
    if len(coarse):
        cols = cols[np.min(np.abs(cols[:, None] - coarse[None, :]), axis=1) > 0.3 * spacing]
    prof = _strip(g, edge, cols, t)  # rows t, columns s
    outside = prof[(t > -reach) & (t < -0.5 * reach)]
    inside = prof[(t > 0.5 * reach) & (t < reach)]
    ok_cols = np.all(np.isfinite(outside), axis=0) & np.all(np.isfinite(inside), axis=0)
    cross = np.full(len(cols), np.nan)
    ground = np.full(len(cols), np.nan)
    tape = np.full(len(cols), np.nan)
    ground[ok_cols] = np.median(outside[:, ok_cols], axis=0)
    tape[ok_cols] = np.median(inside[:, ok_cols], axis=0)
    half = 0.5 * (ground + tape)
    # per column, where the profile rises through the half-way level within reach
    cj = np.flatnonzero(ok_cols & (tape - ground > 0.2))
    col, hj = prof[:, cj], half[cj]
    up = (col[:-1] < hj) & (col[1:] >= hj) & (np.abs(t[:-1]) < reach)[:, None]
    rises = np.flatnonzero(up.any(axis=0))
    # the last rise before the (uniform) tape; texture may rise earlier
    k = len(t) - 2 - np.argmax(up[::-1, rises], axis=0)
    lo, hi, hj = col[k, rises], col[k + 1, rises], hj[rises]
    cross[cj[rises]] = t[k] + (hj - lo) / (hi - lo) * (t[k + 1] - t[k])
    ok = np.isfinite(cross)
    if ok.sum() < 10:
        return edge, float("nan")
    X = np.stack([np.ones(int(ok.sum())), cols[ok]], axis=-1)
    y = cross[ok]
    keep = np.ones(len(y), dtype=bool)
    for _ in range(3):
        coef = np.linalg.lstsq(X[keep], y[keep], rcond=None)[0]
        res = y - X @ coef
        keep = np.abs(res) < 4 * (1.4826 * np.median(np.abs(res[keep])) + 1e-6)
    a, b = coef  # the edge is t = a + b s in the old frame
    e = edge.e + b * edge.n
    e = e / np.hypot(*e)
    n = np.array([-e[1], e[0]])
    n = n if np.dot(n, edge.n) > 0 else -n
    return _Edge(edge.p0 + a * edge.n, e, n, edge.s_range), float(np.sqrt(np.mean(res[keep] ** 2)))


def _marks_on_edge(edge: _Edge, pr: _Profiles, theta: Array) -> Array:
    """Where each fitted line ``x = alpha + beta y`` meets the edge (along ``e`` from
    ``p0``); NaN where it does not (parallel to the edge, not finite, not dark)."""
    alpha, beta = theta[:, 0] - theta[:, 1] * pr.y_mid, theta[:, 1]
    denom = edge.e[pr.ax] - beta * edge.e[pr.ay]
    ok = (np.abs(denom) >= 1e-9) & np.all(np.isfinite(theta), axis=1) & (theta[:, 3] > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (alpha + beta * edge.p0[pr.ay] - edge.p0[pr.ax]) / denom
    return np.where(ok, s, np.nan)


def _graduation_lengths(g: Array, edge: _Edge, s_mark: Array, slope: Array, unit: float) -> Array:
    """How far (px, along the normal) each graduation runs into the tape; NaN where it
    leaves the image first."""
    t = np.arange(0.5, 12.0 * unit, 0.25)
    s = s_mark[:, None] + slope[:, None] * t[None]
    u = edge.p0[0] + s * edge.e[0] + t * edge.n[0]
    v = edge.p0[1] + s * edge.e[1] + t * edge.n[1]
    # on each line and beside it, in one sampling
    on, off = _sample(
        g,
        np.stack([u, u + 0.35 * unit * edge.e[0]]),
        np.stack([v, v + 0.35 * unit * edge.e[1]]),
    )
    contrast = off - on
    finite = np.isfinite(contrast)
    head = max(4, int(unit))
    seen = finite[:, :head].any(axis=1)
    top = np.max(np.where(finite[:, :head], contrast[:, :head], -np.inf), axis=1)
    dark = contrast > 0.5 * top[:, None]
    light = ~dark & finite
    end = np.argmax(light, axis=1)  # the first light sample
    # all samples on the line finite up to 4 past its end
    first_nan = np.where(np.isfinite(on).all(axis=1), len(t), np.argmin(np.isfinite(on), axis=1))
    ok = seen & light.any(axis=1) & (first_nan >= np.minimum(end + 4, len(t)))
    return np.where(ok, t[end], np.nan)


def _graduation_marks(
    g: Array, edge: _Edge, coarse: Array, spacing: float, unit: float
) -> tuple[Array, Array]:
    """Marks along the edge (px from ``p0``) and graduation lengths (px)."""
    t_rows = np.linspace(BAND[0], BAND[1], 12) * unit
    half_win = 0.4 * spacing
    offsets = np.arange(-half_win, half_win + 1e-9, 0.1)
    outer = np.abs(offsets) > 0.7 * half_win
    # all graduations at once: (graduation, depth row, offset)
    centre = np.repeat(np.asarray(coarse, dtype=float)[:, None], len(t_rows), axis=1)
    ok = np.ones(len(coarse), dtype=bool)
    for _ in range(3):
        # centroid of the darkness below the tape's own brightness, per depth row
        idx = np.flatnonzero(ok)
        if not len(idx):
            break
        S = centre[idx, :, None] + offsets[None, None, :]
        T = np.broadcast_to(t_rows[None, :, None], S.shape)
        blk = _sample(
            g,
            edge.p0[0] + S * edge.e[0] + T * edge.n[0],
            edge.p0[1] + S * edge.e[1] + T * edge.n[1],
        )
        inside = np.all(np.isfinite(blk), axis=(1, 2))
        ok[idx[~inside]] = False
        idx, S, blk = idx[inside], S[inside], blk[inside]
        base = np.median(blk[:, :, outer], axis=2, keepdims=True)
        dark = base - blk
        wgt = np.where(dark > 0.2 * dark.max(axis=2, keepdims=True), dark, 0.0)
        wsum = wgt.sum(axis=2)
        dark_rows = np.all(wsum > 0, axis=1)
        ok[idx[~dark_rows]] = False
        idx, S, wgt, wsum = idx[dark_rows], S[dark_rows], wgt[dark_rows], wsum[dark_rows]
        if len(idx):
            fit = np.polyfit(t_rows, ((wgt * S).sum(axis=2) / wsum).T, 1)
            centre[idx] = fit[0][:, None] * t_rows[None] + fit[1][:, None]
    if not ok.any():
        return np.zeros(0), np.zeros(0)
    fit = np.polyfit(t_rows, centre[ok].T, 1)
    s_mark, slope = fit[1], fit[0]  # the centroid line at the edge (t = 0), and its slope
    profiles, has_rows = _profiles(g, edge, s_mark, slope, t_rows)
    if has_rows.sum() >= 3:
        # the profile fit where it is possible and agrees; the centroid where it is not
        refined = np.full(len(s_mark), np.nan)
        refined[has_rows] = _marks_on_edge(edge, profiles, _fit_profiles(profiles)[0])
        agrees = np.abs(refined - s_mark) <= 1.0  # False where NaN
        s_mark = np.where(agrees, refined, s_mark)
    return s_mark, _graduation_lengths(g, edge, s_mark, slope, unit)


def _length_classes(lengths: Array) -> npt.NDArray[np.int64]:
    """1, 5 or 10 per graduation by its length relative to the short ones; 0 unknown."""
    out = np.zeros(len(lengths), dtype=np.int64)
    ok = np.isfinite(lengths)
    if ok.sum() < 3:
        return out
    ratio = lengths / float(np.percentile(lengths[ok], 30))
    out[ok & (ratio < 1.25)] = 1
    out[ok & (ratio >= 1.25) & (ratio < 1.95)] = 5
    out[ok & (ratio >= 1.95)] = 10
    return out


def _long_mark_offset(
    k_rel: npt.NDArray[np.int64], classes: npt.NDArray[np.int64], k_known: int, notes: list[str]
) -> int:
    """Graduations to add to the noted reading so that the long marks fall on multiples
    of 5 and 10 (0 when they agree, or when none is in view)."""
    if not np.any(classes >= 5):
        notes.append("no 5 or 10 pitch graduation in view: the noted reading is not cross-checked")
        return 0
    scores = {}
    for off in (-1, 0, 1):
        k = k_known + k_rel + off
        good = np.sum((classes == 5) & (k % 5 == 0) & (k % 10 != 0)) + np.sum(
            (classes == 10) & (k % 10 == 0)
        )
        bad = (
            np.sum((classes == 5) & (k % 5 != 0))
            + np.sum((classes == 10) & (k % 10 != 0))
            + np.sum((classes == 1) & (k % 5 == 0))
        )
        scores[off] = int(good - bad)
    best = max(scores, key=lambda o: (scores[o], -abs(o)))
    if best != 0 and scores[best] > scores[0]:
        notes.append(
            f"the long graduations put the noted reading {best:+d} graduation off; corrected"
        )
        return best
    return 0


def detect_tape(
    image: npt.ArrayLike,
    camera: Camera,
    known_reading_m: float,
    *,
    pitch_m: float = PITCH_M,
    name: str = "image",
) -> DetectedTape:
    """Find the tape's reading edge and graduation marks in one image, with their readings.

    Parameters
    ----------
    image
        Grey (or colour) image ``(H, W)`` of ``camera``.
    camera
        The (nominal) camera: its mirror decides the reading direction in the image, its
        scale the expected graduation spacing and which graduation is nearest the centre.
    known_reading_m
        Reading of the graduation nearest the image centre (on the ground: nearest the foot
        of the image centre on the edge), a multiple of ``pitch_m``.
    pitch_m
        Graduation pitch (1 mm); every 5th and 10th graduation is longer.
    name
        Names the image in messages.

    Raises
    ------
    CalibrationError
        No tape, no straight edge, or no graduated edge in view (the message says which).
    InputError
        Not a grey image of the camera's size, or a non-finite reading.
    """
    import cv2

    where = f"{name} ({camera.name})"
    finite_array("known_reading_m", [known_reading_m], (1,))
    if not pitch_m > 0:
        raise InputError(f"pitch_m: expected a positive number, got {pitch_m!r}")
    shape = np.shape(image)[:2]
    if len(np.shape(image)) >= 2 and shape != (camera.height_px, camera.width_px):
        raise InputError(
            f"tape detection: {where}: the image is {shape[1]}x{shape[0]}, camera "
            f"{camera.name!r} is {camera.width_px}x{camera.height_px}"
        )
    g = _gray(image, where)
    h, w = g.shape
    # a grey dilation removes the thin dark graduation lines (the tape's outline must not
    # follow them inward), the blur evens out ground texture
    smooth = np.asarray(
        cv2.GaussianBlur(cv2.dilate(g, np.ones((5, 5), np.uint8)), (0, 0), REGION_BLUR_PX),
        dtype=float,
    )
    thr, separability = _otsu(smooth)
    if separability < MIN_SEPARABILITY:
        raise _no_tape(where, "no region stands out brighter than the ground")
    bright = (smooth > thr).astype(np.uint8)
    frac = float(bright.mean())
    if not 0.02 < frac < 0.98:
        raise _no_tape(where, f"the bright region covers {100 * frac:.1f} % of the image")
    mask = np.asarray(cv2.morphologyEx(bright, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8)))
    boundary = mask - np.asarray(cv2.erode(mask, np.ones((3, 3), np.uint8)))
    boundary[:3, :] = boundary[-3:, :] = 0
    boundary[:, :3] = boundary[:, -3:] = 0
    vv, uu = np.nonzero(boundary)
    lines = _ransac_lines(
        np.stack([uu, vv], axis=-1).astype(float), min_inliers=max(30, min(h, w) // 6)
    )
    if not lines:
        raise _no_tape(where, "the bright region has no long straight edge")

    unit = pitch_m / float(np.sqrt(abs(np.linalg.det(camera.pixel_to_ground))))  # px per pitch
    best: tuple[int, _Edge] | None = None
    for c, d in lines:
        n = np.array([-d[1], d[0]])
        s0, s1 = _extent(c, d, (h, w), 2.0)
        if s1 - s0 < 4 * unit:
            continue
        # the tape is on the brighter side (all along the edge, on the smoothed image)
        sides = _strip(
            smooth, _Edge(c, d, n, (s0, s1)), np.linspace(s0, s1, 32), np.array([6.0, -6.0])
        )
        if np.nanmedian(sides[0]) < np.nanmedian(sides[1]):
            n = -n
        edge = _Edge(c, d, n, (s0, s1))
        count = len(_coarse_graduations(g, edge, unit, unit))
        if best is None or count > best[0]:
            best = (count, edge)
    if best is None or best[0] < 3:
        raise _no_tape(where, "no edge with graduations is in view (only a plain edge)")
    edge = best[1]
    spacing, rms = unit, float("nan")
    for reach in (8.0, 3.0, 3.0):
        coarse = _coarse_graduations(g, edge, spacing, unit)
        if len(coarse) < 3:
            raise _no_tape(where, f"only {len(coarse)} graduations along the edge")
        spacing = float(np.median(np.diff(np.sort(coarse))))
        edge, rms = _locate_edge(g, edge, coarse, spacing, reach=reach)
        if not math.isfinite(rms):
            raise _no_tape(where, "the edge could not be located between the graduations")
    coarse = _coarse_graduations(g, edge, spacing, unit)
    marks_s, lengths = _graduation_marks(g, edge, coarse, spacing, unit)
    if len(marks_s) < 3:
        raise _no_tape(where, f"only {len(marks_s)} graduations could be located")

    # increasing readings: the body to the right seen from above, which a mirrored image
    # shows to the left; in (u right, v down) that is cross(direction, normal) = -sign(det A)
    det = float(np.linalg.det(camera.pixel_to_ground))
    forward = 1.0 if (edge.e[0] * edge.n[1] - edge.e[1] * edge.n[0]) * det < 0 else -1.0
    order = np.argsort(forward * marks_s)
    marks_s, lengths = marks_s[order], lengths[order]
    k_rel = np.rint(forward * (marks_s - marks_s[0]) / spacing).astype(np.int64)
    keep = np.concatenate([[True], np.diff(k_rel) > 0])  # one mark per graduation
    marks_s, lengths, k_rel = marks_s[keep], lengths[keep], k_rel[keep]
    # the graduation nearest the image centre, on the ground (through the nominal camera)
    A = camera.pixel_to_ground
    ge = A @ edge.e
    foot = float(np.dot(A @ (camera.centre_px - edge.p0), ge) / np.dot(ge, ge))
    nearest = int(np.argmin(np.abs(marks_s - foot)))
    k_known = round(known_reading_m / pitch_m)
    notes: list[str] = []
    if abs(known_reading_m / pitch_m - k_known) > 1e-6:
        notes.append(f"the noted reading {known_reading_m} m is not a whole number of pitches")
    k_rel = k_rel - k_rel[nearest]
    classes = _length_classes(lengths)
    offset = _long_mark_offset(k_rel, classes, k_known, notes)
    return DetectedTape(
        uv_px=edge.p0 + marks_s[:, None] * edge.e,
        reading_m=known_reading_m + (k_rel + offset) * pitch_m,
        edge_point_px=edge.p0,
        edge_direction_px=forward * edge.e,
        body_normal_px=edge.n,
        spacing_px=spacing,
        length_class=classes,
        edge_rms_px=rms,
        notes=tuple(notes),
    )


def detect_marks(
    images: Sequence[npt.ArrayLike],
    cameras: Sequence[Camera],
    known_readings_m: Sequence[float],
    placements: Sequence[str | int],
    *,
    pitch_m: float = PITCH_M,
    skip_empty: bool = True,
) -> tuple[TapeMarks, tuple[str, ...]]:
    """Marks of many images, ready for :func:`visiodometry.calibration.tape.calibrate_tape`.

    ``images[i]`` was taken by ``cameras[i]`` of placement ``placements[i]``, and
    ``known_readings_m[i]`` is the reading noted for it (NaN: no tape in that image). With
    ``skip_empty``, images in which no tape is found are skipped and named in the returned
    notes (a placement across one camera leaves the other's image empty); otherwise the
    first such error is raised.
    """
    n = len(images)
    if not (len(cameras) == len(known_readings_m) == len(placements) == n):
        raise InputError("tape detection: expected one camera, reading and placement per image")
    parts: list[TapeMarks] = []
    notes: list[str] = []
    for img, cam, known, plc in zip(images, cameras, known_readings_m, placements):
        label = f"placement {plc}"
        if not math.isfinite(float(known)):
            notes.append(f"{label} ({cam.name}): no reading noted; skipped")
            continue
        try:
            det = detect_tape(img, cam, float(known), pitch_m=pitch_m, name=label)
        except CalibrationError as err:
            if not skip_empty:
                raise
            notes.append(str(err))
            continue
        notes += [f"{label} ({cam.name}): {m}" for m in det.notes]
        k = len(det.reading_m)
        parts.append(
            TapeMarks(
                placement=np.full(k, str(plc)),
                camera=np.full(k, cam.name),
                u_px=det.uv_px[:, 0],
                v_px=det.uv_px[:, 1],
                reading_m=det.reading_m,
            )
        )
    if not parts:
        raise CalibrationError(f"tape detection: no tape found in any of the {n} images")
    return TapeMarks.concatenate(parts), tuple(notes)
