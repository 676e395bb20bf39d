"""PNG and JPEG frames, checked before they are decoded.

The decoders OpenCV uses print their own lines on damaged data (``libpng error: IDAT:
invalid distance too far back``, ``Corrupt JPEG data: ...``) straight to the terminal, before
the toolkit can say which frame it was. So the structure is checked first, cheaply, and a
damaged frame is refused with one line naming it:

- PNG: the signature, then every chunk's length and CRC-32 up to ``IEND`` (the CRCs cover
  every byte of the file but the signature and the chunk lengths, so a flipped byte or a
  file cut short anywhere is caught), a valid ``IHDR`` first, and image data before
  ``IEND``. About 2-3 % of the decoding time of a 256x256 frame (40 us of 1.5 ms).
- JPEG: the start-of-image marker, the marker segments up to the scan, and the
  end-of-image marker (a file cut short). JPEG has no checksums: damage inside the
  entropy-coded data shows only while decoding, where libjpeg prints a warning ("Corrupt
  JPEG data: premature end of data segment") and makes up the pixels it could not decode.
  So what the decoder writes to the standard error is caught while it decodes a JPEG frame
  (a few microseconds): such a warning refuses the frame, with libjpeg's words; anything
  else caught there is passed on to the standard error as it was.

What remains: a PNG stream damaged before its CRCs were computed (a faulty encoder, not
the disk or the transfer) still makes libpng print its line, and a flipped bit in JPEG data
that still decodes without a warning gives a frame with a damaged block.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import threading
import zlib
from collections.abc import Iterator
from typing import IO, Any

import cv2
import numpy as np
import numpy.typing as npt

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
JPEG_START = b"\xff\xd8\xff"

# PNG colour type -> allowed bit depths (PNG specification, 11.2.2)
_PNG_DEPTHS = {0: (1, 2, 4, 8, 16), 2: (8, 16), 3: (1, 2, 4, 8), 4: (8, 16), 6: (8, 16)}
# what else an image file may be (some hold float pixels, which no frame may)
_OTHER_FORMATS = (
    (b"II*\x00", "TIFF"),
    (b"MM\x00*", "TIFF"),
    (b"v/1\x01", "OpenEXR"),
    (b"BM", "BMP"),
    (b"GIF8", "GIF"),
    (b"RIFF", "RIFF (WebP?)"),
    (b"PF", "PFM"),
    (b"Pf", "PFM"),
)
# markers without a length: TEM, RST0-7 (SOI and EOI are handled apart)
_JPEG_BARE = {0x01, *range(0xD0, 0xD8)}


def image_kind(data: Any) -> str | None:
    """``"png"``, ``"jpeg"`` or ``None`` from the first bytes of ``data``."""
    head = bytes(memoryview(data)[:8])
    if head == PNG_SIGNATURE:
        return "png"
    if head[:3] == JPEG_START:
        return "jpeg"
    return None


def _chunk_name(ctype: bytes) -> str:
    return ctype.decode("ascii") if ctype.isalpha() else repr(ctype)


def png_problem(data: Any) -> str | None:
    """Why ``data`` is not a complete, undamaged PNG file, in words; ``None`` if it is."""
    buf = memoryview(data).cast("B")
    n = len(buf)
    if bytes(buf[:8]) != PNG_SIGNATURE:
        return "not PNG data (no PNG signature)"
    pos, seen_data, palette, colour = 8, False, False, -1
    while True:
        if pos + 12 > n:
            return f"cut short: the data ends at byte {n}, before the IEND chunk"
        length = int.from_bytes(buf[pos : pos + 4], "big")
        ctype = bytes(buf[pos + 4 : pos + 8])
        end = pos + 12 + length
        if end > n:
            return (
                f"cut short: the {_chunk_name(ctype)} chunk at byte {pos} needs {length} "
                f"bytes, the data ends at byte {n}"
            )
        if zlib.crc32(buf[pos + 4 : end - 4]) != int.from_bytes(buf[end - 4 : end], "big"):
            return f"damaged: the {_chunk_name(ctype)} chunk at byte {pos} fails its CRC check"
        if pos == 8:
            if ctype != b"IHDR" or length != 13:
                return "damaged: it does not begin with an IHDR chunk"
            width = int.from_bytes(buf[16:20], "big")
            height = int.from_bytes(buf[20:24], "big")
            depth, colour = buf[24], buf[25]
            if width == 0 or height == 0:
                return f"an empty image ({width}x{height})"
            if depth not in _PNG_DEPTHS.get(colour, ()):
                return f"damaged: colour type {colour} with bit depth {depth}"
        elif ctype == b"PLTE":
            palette = True
        elif ctype == b"IDAT":
            if colour == 3 and not palette:
                return "damaged: a palette image without its PLTE chunk"
            seen_data = True
        elif ctype == b"IEND":
            return None if seen_data else "damaged: no image data (IDAT) before IEND"
        pos = end


def jpeg_problem(data: Any) -> str | None:
    """Why ``data`` is not a complete JPEG file, in words; ``None`` if it looks whole
    (markers up to the scan, and the end-of-image marker)."""
    buf = bytes(memoryview(data).cast("B"))
    n = len(buf)
    if buf[:3] != JPEG_START:
        return "not JPEG data (no start-of-image marker)"
    pos = 2
    while True:
        if pos + 4 > n:
            return f"cut short: the data ends at byte {n}, before the image data"
        if buf[pos] != 0xFF:
            return f"damaged: no marker at byte {pos}"
        marker = buf[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in _JPEG_BARE:
            pos += 2
            continue
        if marker in (0xD8, 0xD9):
            return f"damaged: an unexpected {'start' if marker == 0xD8 else 'end'} marker"
        length = int.from_bytes(buf[pos + 2 : pos + 4], "big")
        if length < 2 or pos + 2 + length > n:
            return f"cut short: the segment at byte {pos} runs past the data's end at {n}"
        pos += 2 + length
        if marker == 0xDA:  # start of scan: entropy-coded data follows, up to EOI
            break
    if not buf.rstrip(b"\0").endswith(b"\xff\xd9"):
        return "cut short: no end-of-image marker"
    return None


def decode_image_file(data: Any) -> tuple[npt.NDArray[np.generic] | None, str | None]:
    """A PNG or JPEG image as a 2-D grey array (uint8 or uint16; colour converted), or
    ``(None, why)`` without any decoder having seen damaged data."""
    arr = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data
    kind = image_kind(arr)
    if kind is None:
        head = bytes(arr[:8])
        other = next((name for sig, name in _OTHER_FORMATS if head.startswith(sig)), None)
        what = f"a {other} image" if other else f"it begins with {head!r}"
        return None, f"neither PNG nor JPEG data ({what}); expected 8- or 16-bit PNG or JPEG"
    problem = png_problem(arr) if kind == "png" else jpeg_problem(arr)
    if problem is not None:
        return None, problem
    if kind == "jpeg":
        with _decoder_output() as said:
            img = cv2.imdecode(arr.reshape(-1), cv2.IMREAD_UNCHANGED)
        damage = [x for x in said if x.startswith(_LIBJPEG_DAMAGE)]
        if damage:
            return None, f"damaged: {damage[0].strip()} (libjpeg)"
    else:
        img = cv2.imdecode(arr.reshape(-1), cv2.IMREAD_UNCHANGED)
    if img is None:
        return None, f"the {kind} data cannot be decoded"
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    return np.asarray(img), None


# libjpeg's warnings about damaged data (jerror.h): the decoded image is made up in part
_LIBJPEG_DAMAGE = ("Corrupt JPEG data", "Premature end of JPEG file")
_CAPTURE: dict[int, IO[bytes]] = {}  # process id -> the file the decoder's output goes to
_CAPTURE_LOCK = threading.Lock()  # one decoder's output at a time (file descriptor 2)


@contextlib.contextmanager
def _decoder_output() -> Iterator[list[str]]:
    """Catch what compiled code writes to file descriptor 2 within the block: the lines
    are in the yielded list afterwards; lines of other origins go on to descriptor 2."""
    said: list[str] = []
    with _CAPTURE_LOCK:
        try:
            f = _CAPTURE.get(os.getpid())
            if f is None:  # a forked process writes its own file, not its parent's
                _CAPTURE.clear()
                f = _CAPTURE[os.getpid()] = tempfile.TemporaryFile()  # noqa: SIM115 (kept)
            saved = os.dup(2)
        except OSError:  # no descriptor 2, or no temporary folder: decode as it is
            yield said
            return
        fd = f.fileno()
        os.dup2(fd, 2)
        try:
            yield said
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            size = os.fstat(fd).st_size
            if size:
                text = os.pread(fd, size, 0).decode("utf-8", "replace")
                os.ftruncate(fd, 0)
                os.lseek(fd, 0, os.SEEK_SET)
                said += text.splitlines(keepends=True)
                other = "".join(x for x in said if not x.startswith(_LIBJPEG_DAMAGE))
                if other:
                    with contextlib.suppress(OSError):
                        os.write(2, other.encode("utf-8", "replace"))
