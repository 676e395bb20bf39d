"""Recordings with bad input (issue 12, section 2): each gives a clear error, a flag, or a
result as right as the input allows, never a silent wrong one; checked against the
simulator's ground truth.

One short simulated run in the folder format is made once; each case is a copy of it
(hard links, with the files a case changes written anew) with one thing broken.
"""

from __future__ import annotations

import math
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from datasets.simulator.presets import SimConfig
from datasets.simulator.robot import still, straight, turn
from datasets.simulator.run import simulate
from visiodometry import cli

# 0.12 m, a 60 degree spot turn, 0.12 m more: about 9 s, 230 frames per camera
PLAN = (still(0.3), straight(0.12, 0.08), turn(math.pi / 3, 0.3), straight(0.12, 0.08), still(0.3))


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bad-input") / "clean"
    cfg = SimConfig("bad-input", PLAN, ground="gravel", seed=7)
    simulate(out, cfg, format="folder", quiet=True)
    return out


def variant(clean: Path, where: Path, name: str) -> Path:
    """A copy of the clean run sharing its files (hard links): change files only through
    :func:`rewrite`, never in place."""
    out = where / name
    shutil.copytree(clean, out, copy_function=os.link)
    return out


def rewrite(path: Path, data: bytes | str) -> None:
    path.unlink()
    if isinstance(data, str):
        path.write_text(data, encoding="utf-8")
    else:
        path.write_bytes(data)


def frame_files(run: Path, camera: str) -> list[tuple[int, Path]]:
    """``(stamp_ns, png path)`` of a camera's frames, from its ``frames.csv``."""
    rows = (run / "cameras" / camera / "frames.csv").read_text().splitlines()[1:]
    return [(int(r.split(",")[0]), run / "cameras" / camera / r.split(",")[1]) for r in rows]


def write_png(path: Path, image: np.ndarray) -> None:
    ok, data = cv2.imencode(".png", image)
    assert ok
    rewrite(path, data.tobytes())


def one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str], *parts: str) -> str:
    assert cli.main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err, err
    for part in parts:
        assert part in err, (part, err)
    return err


def test_frames_not_the_rigs_size_are_an_error(
    clean: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # issue 12: frames of 128x128 px with a rig for 256x256 gave 50 % heading error and exit
    # 0 (each pixel is twice the ground the rig says). Now the first frame is an error.
    small = variant(clean, tmp_path, "small")
    for _, png in frame_files(small, "left"):
        img = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        write_png(png, cv2.resize(img, (128, 128), interpolation=cv2.INTER_AREA))
    rig = small / "truth_rig.yaml"
    argv = ["smooth", str(small), "--rig", str(rig), "-o", str(tmp_path / "o"), "-q"]
    one_line_error(
        capsys,
        argv,
        "cameras/left message 0 (t=",
        "camera 'left' gives 128x128 px frames",
        f"the rig (--rig {rig}) says 256x256 px",
    )
    # in one tracking process and in one per camera alike
    one_line_error(capsys, [*argv, "--threads", "1"], "camera 'left' gives 128x128 px frames")
    # a size change mid-stream names the frame, its stamp and topic
    changed = variant(clean, tmp_path, "changed")
    stamp, png = frame_files(changed, "right")[40]
    write_png(png, np.zeros((200, 256), np.uint8))
    one_line_error(
        capsys,
        ["track", str(changed), "-o", str(tmp_path / "o"), "-q"],
        f"cameras/right message 40 (t={stamp * 1e-9:.3f} s): image size changed from "
        "256x256 to 256x200 mid-stream",
    )
    assert not (tmp_path / "o").exists()
