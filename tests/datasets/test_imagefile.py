"""PNG and JPEG frames are checked before decoding: damaged data never reaches a decoder
(which would print its own line on the terminal), whole data decodes as OpenCV decodes it."""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

from visiodometry.datasets.imagefile import decode_image_file, jpeg_problem, png_problem


def frame(dtype: type = np.uint8, channels: int = 1) -> np.ndarray:
    rng = np.random.default_rng(7)
    hi = 255 if dtype == np.uint8 else 65535
    shape = (24, 32) if channels == 1 else (24, 32, channels)
    return rng.integers(0, hi, shape, dtype=dtype)


def encode(img: np.ndarray, ext: str = ".png") -> bytes:
    ok, buf = cv2.imencode(ext, img)
    assert ok
    return buf.tobytes()


@pytest.mark.parametrize(
    "img",
    [frame(), frame(np.uint16), frame(channels=3), frame(channels=4)],
    ids=["mono8", "mono16", "bgr8", "bgra8"],
)
def test_whole_png_decodes_as_opencv_decodes_it(img: np.ndarray) -> None:
    data = encode(img)
    assert png_problem(data) is None
    got, why = decode_image_file(data)
    assert why is None and got is not None
    want = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if want.ndim == 3:
        want = cv2.cvtColor(want, cv2.COLOR_BGRA2GRAY if want.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    assert got.dtype == want.dtype and np.array_equal(got, want)


def test_every_flipped_byte_and_every_cut_of_a_png_is_refused() -> None:
    # the CRCs cover every byte but the signature and the chunk lengths; a changed length
    # moves the next chunk, whose CRC (or the file's end) then fails: nothing slips through
    data = encode(frame())
    assert len(data) > 500
    for pos in range(len(data)):
        damaged = bytearray(data)
        damaged[pos] ^= 0x10
        assert png_problem(bytes(damaged)) is not None, pos
    for n in range(len(data)):
        assert png_problem(data[:n]) is not None, n
    assert "cut short" in str(png_problem(data[:-20]))
    assert "fails its CRC check" in str(png_problem(data[:40] + b"\0" + data[41:]))


def test_damaged_png_never_reaches_the_decoder(capfd: pytest.CaptureFixture[str]) -> None:
    data = bytearray(encode(frame()))
    data[60] ^= 0xFF  # inside the image data
    img, why = decode_image_file(bytes(data))
    assert img is None and why is not None and "IDAT" in why
    assert capfd.readouterr().err == ""  # libpng would have said "libpng error: ..."


def test_jpeg_cut_short_is_refused_and_whole_jpeg_decodes() -> None:
    data = encode(frame(), ".jpg")
    assert jpeg_problem(data) is None
    img, why = decode_image_file(data)
    assert why is None and img is not None and img.shape == (24, 32)
    for n in range(2, len(data) - 2, 7):
        assert jpeg_problem(data[:n]) is not None, n


def test_other_formats_are_named_not_decoded() -> None:
    tiff = encode(frame().astype(np.float32), ".tiff")
    img, why = decode_image_file(tiff)
    assert img is None and why is not None and "a TIFF image" in why
    img, why = decode_image_file(b"not an image at all")
    assert img is None and "it begins with b'not an i'" in str(why)


def test_jpeg_damaged_inside_its_scan_is_refused_in_libjpegs_words(
    capfd: pytest.CaptureFixture[str],
) -> None:
    # found by the fuzzing suite: a flipped byte inside a JPEG frame's entropy-coded data
    # passed the marker checks; libjpeg printed "Corrupt JPEG data: ..." on the terminal and
    # made up the pixels it could not decode, and the run went on with that frame
    rng = np.random.default_rng(3)
    data = encode(rng.integers(0, 255, (64, 64), dtype=np.uint8), ".jpg")
    scan = data.index(b"\xff\xda") + 20  # past the start-of-scan segment's header
    refused = 0
    for pos in range(scan, len(data) - 2, 7):
        bad = bytearray(data)
        bad[pos] ^= 0x5A
        assert jpeg_problem(bytes(bad)) is None  # the markers cannot tell
        got, why = decode_image_file(bytes(bad))
        if why is not None:
            assert got is None and why.startswith("damaged: Corrupt JPEG data") and "\n" not in why
            refused += 1
    assert refused >= 10, refused  # (a flip may also decode without any warning)
    assert capfd.readouterr().err == ""  # nothing from libjpeg on the terminal
    # whole data decodes as before, and other output of the block goes on to the terminal
    got, why = decode_image_file(data)
    assert why is None and np.array_equal(got, cv2.imdecode(np.frombuffer(data, np.uint8), 0))
    from visiodometry.datasets.imagefile import _decoder_output

    with _decoder_output() as said:
        os.write(2, b"not the decoder's\n")
    assert said == ["not the decoder's\n"] and capfd.readouterr().err == "not the decoder's\n"
