"""Reader of Censi et al.'s calibration tuple files, shared by the test and the benchmark.

The format is theirs (``AndreaCensi/calibration``, ``reference-output/*.tuple``); it is read
here, in the tests, because the toolkit itself has no use for it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

#: Encoder counts per wheel turn of the Khepera III: the l90 wheel increments are whole
#: multiples of ``2 pi / 2764.8`` rad (to 2e-5 of a count).
KHEPERA_TICKS_PER_TURN = 2764.8


def read_tuples(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Wheel angle increments and sensor motions from a Censi tuple file.

    Objects are separated by newlines, but some lines hold two (files concatenated without a
    final newline), so the text is decoded object by object.
    """
    text = path.read_text(encoding="utf-8")
    decoder = json.JSONDecoder()
    rows, i = [], 0
    while True:
        while i < len(text) and text[i].isspace():
            i += 1
        if i >= len(text):
            break
        obj, i = decoder.raw_decode(text, i)
        rows.append(obj)
    T = np.array([r["T"] for r in rows])
    dphi_l = np.array([r["phi_l"] for r in rows]) * T
    dphi_r = np.array([r["phi_r"] for r in rows]) * T
    return dphi_l, dphi_r, np.array([r["sm"] for r in rows], dtype=float)
