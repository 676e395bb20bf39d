"""An effectively infinite, deterministic ground texture, generated tile by tile on demand.

The ground is a function of the world point ``(x, y)`` (metres) sampled on a square grid of
texels ``texel_m`` apart: texel ``(col, row)`` is the world point ``(col * texel_m,
row * texel_m)``. It is built from a few small *source* images (the real texture photographs
scikit-image ships, or procedural images) by random patch blending:

- The plane is cut into square tiles of ``tile_texels`` texels. Grid node ``(a, b)`` owns a
  patch a little larger than its tile (``overlap`` texels more on each side), cut from a
  source image turned by one of eight angles (two for brick, whose rows stay level), maybe
  mirrored, at a random offset, all drawn from a hash of ``(seed, a, b)``: any part of the
  ground is reproducible on its own, without generating what lies between, and there is no
  repeat period (a 20 m x 20 m area holds about 2.4 million tiles; the cuts come from over
  ten million distinct ones, placed at random).
- Neighbouring patches are blended over their overlap with sine/cosine weights whose squares
  sum to one, applied to the patches' deviations from the source mean. Where two
  independent patches meet, the blend therefore keeps the mean and the variance of the
  texture (a variance-preserving blend): seams neither fade nor brighten.
- Tiles are computed when first needed and kept in a small cache.

Band limits (why texels are finer than camera pixels): the renderer samples this texture
with bilinear interpolation, whose phase error biases sub-pixel shifts unless the texture's
content lies well below the texel Nyquist frequency. Sources are therefore stored at
``texel_m`` = half the camera's pixel size (0.05 mm for the default rig) with content only
up to the *camera's* Nyquist frequency: the photographs (about 0.1 mm per photo pixel) are
upsampled 2x with a Lanczos kernel, the procedural images are generated band-limited. The
renderer's check of the resulting shift bias is in ``tests/datasets/test_render.py``.
"""

from __future__ import annotations

import functools
import math
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from visiodometry.core.errors import ConfigError

FloatImage = npt.NDArray[np.float32]

_MASK64 = (1 << 64) - 1


def hash_u64(*values: int) -> int:
    """A 64-bit hash of integers (splitmix64 chained): the simulator's seeded randomness.

    Used wherever a random choice must depend only on its coordinates (a tile, a frame), so
    that any part of a run can be regenerated on its own.
    """
    h = 0x9E3779B97F4A7C15
    for v in values:
        h = (h ^ (int(v) & _MASK64)) & _MASK64
        h = (h + 0x9E3779B97F4A7C15) & _MASK64
        z = h
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
        h = z ^ (z >> 31)
    return h


# --------------------------------------------------------------------------- sources


@dataclass(frozen=True)
class GroundKind:
    """How to make the source images of one kind of ground."""

    name: str
    description: str
    needs_skimage: bool
    any_angle: bool = True  # False: patches turned by 0 or 180 degrees only (keeps rows level)


GROUND_KINDS: dict[str, GroundKind] = {
    "carpet": GroundKind(
        "carpet",
        "plain low-pile carpet like the paper's (fig. 6): fine fibre texture of about 2.5 grey "
        "levels standard deviation on a mid-grey",
        False,
    ),
    "concrete": GroundKind(
        "concrete", "procedural concrete: 1/f noise with fine aggregate speckle", False
    ),
    "grass": GroundKind("grass", "scikit-image's grass photograph (skimage.data.grass)", True),
    "gravel": GroundKind("gravel", "scikit-image's gravel photograph (skimage.data.gravel)", True),
    "brick": GroundKind(
        "brick", "scikit-image's brick wall photograph (skimage.data.brick)", True, False
    ),
}


def _photo_source(name: str) -> FloatImage:
    try:
        import skimage.data
    except ImportError as err:
        raise ConfigError(
            f"ground {name!r}: the texture photographs need scikit-image "
            "(pip install 'visiodometry[sim]'); the procedural grounds 'carpet' and "
            "'concrete' work without it"
        ) from err
    photo = np.asarray(getattr(skimage.data, name)(), dtype=np.float32) / 255.0
    if photo.ndim == 3:
        photo = np.asarray(cv2.cvtColor(photo, cv2.COLOR_RGB2GRAY), dtype=np.float32)
    # 2x Lanczos upsampling: texels at half the photo pixel, content below the old Nyquist.
    h, w = photo.shape
    up = cv2.resize(photo, (2 * w, 2 * h), interpolation=cv2.INTER_LANCZOS4)
    return np.ascontiguousarray(np.clip(up, 0.0, 1.0), dtype=np.float32)


def _filtered_noise(
    rng: np.random.Generator, size: int, texel_m: float, gain: Callable[[np.ndarray], np.ndarray]
) -> FloatImage:
    """Periodic Gaussian noise with amplitude spectrum ``gain(f)`` (f in cycles per metre),
    normalised to zero mean and unit standard deviation."""
    white = rng.standard_normal((size, size), dtype=np.float32)
    fy = np.fft.fftfreq(size, d=texel_m).astype(np.float32)
    fx = np.fft.rfftfreq(size, d=texel_m).astype(np.float32)
    spec = np.fft.rfft2(white)  # float32 in, complex64 out (NumPy >= 2), half the spectrum
    spec *= gain(np.hypot(fy[:, None], fx[None, :])).astype(np.float32)
    spec[0, 0] = 0.0
    img = np.fft.irfft2(spec, s=(size, size)).astype(np.float32)
    img /= img.std()
    return img


def _band_limit(f: np.ndarray, nyquist_cpm: float) -> np.ndarray:
    """A smooth low-pass that is ~1e-3 at the camera's Nyquist frequency."""
    gain: np.ndarray = np.exp(-((f / (0.38 * nyquist_cpm)) ** 2))
    return gain


def _carpet_source(rng: np.random.Generator, size: int, texel_m: float) -> FloatImage:
    nyq = 0.25 / texel_m  # camera Nyquist: texels are half a camera pixel
    # Yarn loops of about 0.3-1 mm plus a faint mottle of a few millimetres.
    fibre = _filtered_noise(
        rng,
        size,
        texel_m,
        lambda f: np.exp(-(((f - 1500.0) / 900.0) ** 2)) * _band_limit(f, nyq),
    )
    mottle = _filtered_noise(rng, size, texel_m, lambda f: np.exp(-((f / 300.0) ** 2)))
    img = 0.45 + (2.3 * fibre + 0.9 * mottle) / 255.0
    return img.astype(np.float32)


def _concrete_source(rng: np.random.Generator, size: int, texel_m: float) -> FloatImage:
    nyq = 0.25 / texel_m
    base = _filtered_noise(
        rng, size, texel_m, lambda f: (np.maximum(f, 50.0) ** -0.8) * _band_limit(f, nyq)
    )
    speckle = _filtered_noise(
        rng, size, texel_m, lambda f: np.exp(-(((f - 2500.0) / 1200.0) ** 2)) * _band_limit(f, nyq)
    )
    img = 0.55 + (10.0 * base + 6.0 * np.maximum(speckle, 0.0)) / 255.0
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def make_sources(kind: str, *, seed: int, texel_m: float) -> tuple[FloatImage, ...]:
    """The source images of a ground kind (float32 in [0, 1], ``texel_m`` per texel).

    Cached: several renderers of one run (one per camera) share them; read-only.
    """
    if kind not in GROUND_KINDS:
        raise ConfigError(f"ground: unknown kind {kind!r}; expected one of {sorted(GROUND_KINDS)}")
    return _sources(kind, int(seed), float(texel_m))


#: Standard deviation (texels) of the blur built into the sources: a camera pixel's box
#: aperture is two texels wide, variance 4/12 texel^2.
APERTURE_SIGMA_TEXELS = math.sqrt(4.0 / 12.0)


@functools.lru_cache(maxsize=8)
def _sources(kind: str, seed: int, texel_m: float) -> tuple[FloatImage, ...]:
    if GROUND_KINDS[kind].needs_skimage:
        out = [_photo_source(kind)]
    else:
        rng = np.random.default_rng(hash_u64(seed, 0x5EED, len(kind)))
        make = _carpet_source if kind == "carpet" else _concrete_source
        out = [make(rng, 1024, texel_m) for _ in range(3)]
    for i, img in enumerate(out):
        # The camera's optics and pixel aperture, applied once to the sources: a Gaussian
        # with the variance of a one-pixel box (1/12 px^2, two texels to a pixel).
        blurred = cv2.GaussianBlur(
            img, (0, 0), APERTURE_SIGMA_TEXELS, borderType=cv2.BORDER_REFLECT
        )
        out[i] = np.ascontiguousarray(blurred, dtype=np.float32)
        out[i].setflags(write=False)
    return tuple(out)


# --------------------------------------------------------------------------- the ground

# Turned copies of the sources, shared by all textures of a process (one per camera).
_TURNED: dict[tuple[str, int, float, int, int, int, bool], FloatImage] = {}
_TURNED_LOCK = threading.Lock()


class GroundTexture:
    """The infinite ground of one kind, deterministic by ``seed``.

    Parameters
    ----------
    kind
        One of :data:`GROUND_KINDS` (``carpet``, ``concrete``, ``grass``, ``gravel``,
        ``brick``).
    seed
        Same seed, same ground, anywhere.
    texel_m
        Texel spacing in metres: half the camera pixel (see the module docstring).
    tile_texels, overlap_texels
        Tile size and the blend width between neighbouring patches.
    cache_tiles
        Number of tiles kept in memory (each ``tile_texels**2`` float32).

    Notes
    -----
    One texture serves one thread: the simulator gives each camera its own (they share
    the read-only sources).
    """

    def __init__(
        self,
        kind: str = "carpet",
        *,
        seed: int = 0,
        texel_m: float = 5.0e-5,
        tile_texels: int = 256,
        overlap_texels: int = 32,
        cache_tiles: int = 192,
    ) -> None:
        if not texel_m > 0:
            raise ConfigError(f"ground: texel_m must be positive, got {texel_m!r}")
        if not 0 < 2 * overlap_texels <= tile_texels:
            raise ConfigError(
                f"ground: overlap_texels must be in (0, tile_texels / 2], got {overlap_texels}"
            )
        self.kind = kind
        any_angle = GROUND_KINDS[kind].any_angle if kind in GROUND_KINDS else True
        self.n_angles = 8 if any_angle else 2
        self.seed = int(seed)
        self.texel_m = float(texel_m)
        self.tile = int(tile_texels)
        self.overlap = int(overlap_texels)
        self._sources = make_sources(kind, seed=self.seed, texel_m=self.texel_m)
        self._means = [float(s.mean()) for s in self._sources]
        self.mean = float(np.mean(self._means))
        self._cache: OrderedDict[tuple[int, int], FloatImage] = OrderedDict()
        self._cache_size = int(cache_tiles)
        # 1-D blend weights over one overlap: rising sine, squares of rise and fall sum to 1.
        L = self.overlap
        phase = (np.arange(2 * L) + 0.5) / (2 * L) * (np.pi / 2)
        self._rise = np.sin(phase).astype(np.float32)
        self._fall = np.cos(phase).astype(np.float32)
        self._layout = self._tile_layout()
        self._scratch = np.empty((self.tile, self.tile), dtype=np.float32)
        self.tiles_made = 0

    # Patch of node (a, b) covers texels [a*T - L, (a+1)*T + L) in each axis: 1 in the middle,
    # a sine ramp over the first 2L texels and a cosine ramp over the last 2L. Within one
    # tile the weights of the patches of the tile's node and of its 8 neighbours depend only
    # on the neighbour's offset, so they are computed once.
    def _tile_layout(self) -> list[tuple[int, int, slice, slice, FloatImage]]:
        T, L = self.tile, self.overlap
        spans = {-1: (0, L), 0: (0, T), 1: (T - L, T)}
        layout = []
        for db, (r0, r1) in spans.items():
            for da, (c0, c1) in spans.items():
                wy = self._weights(db, r0, r1)
                wx = self._weights(da, c0, c1)
                w = np.ascontiguousarray(np.outer(wy, wx), dtype=np.float32)
                layout.append((da, db, slice(r0, r1), slice(c0, c1), w))
        layout.sort(key=lambda e: (e[0], e[1]) != (0, 0))  # the tile's own patch first
        return layout

    def _weights(self, offset: int, lo: int, hi: int) -> npt.NDArray[np.float32]:
        """Weights of the patch ``offset`` nodes away on a tile's texels ``[lo, hi)``."""
        T, L = self.tile, self.overlap
        o = np.arange(lo, hi) - (offset * T - L)
        w = np.ones(hi - lo, dtype=np.float32)
        first = o < 2 * L
        w[first] = self._rise[o[first]]
        last = o >= T
        w[last] = self._fall[o[last] - T]
        return w

    def _oriented(self, src_i: int, turn: int, mirror: bool) -> FloatImage:
        """Source ``src_i`` turned by ``turn`` steps of ``2 pi / n_angles`` (and mirrored),
        cropped to the largest axis-aligned square inside it, minus the source mean
        (computed once per process, then shared; contiguous, for fast crops)."""
        key = (self.kind, self.seed, self.texel_m, self.n_angles, src_i, turn, mirror)
        img = _TURNED.get(key)
        if img is not None:
            return img
        src = self._sources[src_i]
        size = src.shape[0]
        angle = 2.0 * math.pi * turn / self.n_angles
        ca, sa = math.cos(angle), math.sin(angle)
        side = self._turned_side(src_i, turn)
        centre = (size - 1) / 2.0
        R = np.array([[ca, -sa], [sa, ca]])
        t = np.array([centre, centre]) - R @ np.array([(side - 1) / 2.0, (side - 1) / 2.0])
        img = np.asarray(
            cv2.warpAffine(
                src,
                np.hstack([R, t[:, None]]),
                (side, side),
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_REFLECT,
            ),
            dtype=np.float32,
        )
        img -= np.float32(self._means[src_i])
        if mirror:
            img = np.ascontiguousarray(img[:, ::-1])
        img.setflags(write=False)
        with _TURNED_LOCK:
            if len(_TURNED) > 256:
                _TURNED.clear()
            _TURNED[key] = img
        return img

    def patch_params(self, a: int, b: int) -> tuple[int, int, bool, int, int]:
        """The cut of node ``(a, b)``'s patch: source, turn, mirror, column and row offset."""
        h = hash_u64(self.seed, a, b)
        src_i = (h & 0xFF) % len(self._sources)
        turn = ((h >> 8) & 0xFF) % self.n_angles
        side = self._turned_side(src_i, turn)
        room = side - (self.tile + 2 * self.overlap)
        ox = ((h >> 24) & 0xFFFF) * (room + 1) >> 16
        oy = ((h >> 40) & 0xFFFF) * (room + 1) >> 16
        return src_i, turn, bool((h >> 16) & 1), int(ox), int(oy)

    def _turned_side(self, src_i: int, turn: int) -> int:
        angle = 2.0 * math.pi * turn / self.n_angles
        return (
            int(self._sources[src_i].shape[0] / (abs(math.cos(angle)) + abs(math.sin(angle)))) - 4
        )

    def _patch_piece(self, a: int, b: int, c0: int, r0: int, cols: int, rows: int) -> FloatImage:
        """Patch (a, b)'s deviation from its source mean on texels [c0, c0+cols) x [r0, ...).

        A patch is a crop, at a random offset, of a source turned by a random multiple of
        ``2 pi / n_angles`` and randomly mirrored: texel copies, no resampling per patch.
        """
        src_i, turn, mirror, ox, oy = self.patch_params(a, b)
        img = self._oriented(src_i, turn, mirror)
        T, L = self.tile, self.overlap
        lc = c0 - (a * T - L)
        lr = r0 - (b * T - L)
        return np.asarray(img[oy + lr : oy + lr + rows, ox + lc : ox + lc + cols])

    def _make_tile(self, ti: int, tj: int) -> FloatImage:
        T = self.tile
        tile = np.empty((T, T), dtype=np.float32)
        for da, db, rows, cols, w in self._layout:  # the tile's own patch first
            h, wd = w.shape
            piece = self._patch_piece(
                ti + da, tj + db, ti * T + cols.start, tj * T + rows.start, wd, h
            )
            if da == 0 and db == 0:
                np.multiply(piece, w, out=tile)
            else:
                part = self._scratch[:h, :wd]
                np.multiply(piece, w, out=part)
                tile[rows, cols] += part
        tile += np.float32(self.mean)
        self.tiles_made += 1
        return tile

    def tile_at(self, ti: int, tj: int) -> FloatImage:
        """Tile ``(ti, tj)``: texels ``[ti*T, (ti+1)*T)`` x ``[tj*T, (tj+1)*T)``, rows = y."""
        key = (ti, tj)
        tile = self._cache.get(key)
        if tile is not None:
            self._cache.move_to_end(key)
            return tile
        tile = self._make_tile(ti, tj)
        self._cache[key] = tile
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return tile

    def region(self, col0: int, row0: int, cols: int, rows: int) -> FloatImage:
        """Texels ``[col0, col0+cols)`` x ``[row0, row0+rows)`` as a ``(rows, cols)`` array."""
        T = self.tile
        out = np.empty((rows, cols), dtype=np.float32)
        for tj in range(row0 // T, (row0 + rows - 1) // T + 1):
            r0 = max(row0, tj * T)
            r1 = min(row0 + rows, (tj + 1) * T)
            for ti in range(col0 // T, (col0 + cols - 1) // T + 1):
                c0 = max(col0, ti * T)
                c1 = min(col0 + cols, (ti + 1) * T)
                tile = self.tile_at(ti, tj)
                out[r0 - row0 : r1 - row0, c0 - col0 : c1 - col0] = tile[
                    r0 - tj * T : r1 - tj * T, c0 - ti * T : c1 - ti * T
                ]
        return out
