"""The built wheel: what it installs, and that output folders stay out of it."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: where the installed namespace's files are in the checkout (pyproject.toml's package-dir)
MAPPED = {"visiodometry": "visiodometry", "calibration": "visiodometry/calibration"}
MAPPED |= {"datasets": "visiodometry/datasets", "fusion": "visiodometry/fusion"}


def _source_copy(dest: Path) -> Path:
    """The repository's sources copied to ``dest`` (a build writes ``build/`` and
    ``*.egg-info`` beside the sources: never into the checkout)."""
    ignore = shutil.ignore_patterns(
        ".git", ".venv", "build", "dist", "*.egg-info", "__pycache__", "tests"
    )
    shutil.copytree(ROOT, dest, ignore=ignore)
    return dest


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> zipfile.ZipFile:
    src = _source_copy(tmp_path_factory.mktemp("src") / "visiodometry")
    # A demo output folder in the source tree, as `visiodometry demo` leaves one in the
    # working directory: it must not become part of the package.
    decoy = src / "visiodometry-demo" / "paper-run1"
    decoy.mkdir(parents=True)
    (decoy / "notes.py").write_text("x = 1\n")
    out = tmp_path_factory.mktemp("wheel")
    pip = [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation"]
    done = subprocess.run(
        [*pip, "--no-cache-dir", "-w", str(out), str(src)],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    (path,) = out.glob("visiodometry-*.whl")
    return zipfile.ZipFile(path)


def test_wheel_installs_one_namespace_visiodometry(wheel: zipfile.ZipFile) -> None:
    (top_level,) = (n for n in wheel.namelist() if n.endswith(".dist-info/top_level.txt"))
    assert wheel.read(top_level).decode().split() == ["visiodometry"]
    roots = {n.split("/", 1)[0] for n in wheel.namelist() if ".dist-info/" not in n}
    assert roots == {"visiodometry"}


def test_wheel_holds_every_module_of_the_checkout_and_nothing_else(
    wheel: zipfile.ZipFile,
) -> None:
    expected = set()
    for folder, installed in MAPPED.items():
        for path in (ROOT / folder).rglob("*"):
            if path.suffix in {".py", ".typed"} and "__pycache__" not in path.parts:
                rel = path.relative_to(ROOT / folder).as_posix()
                # the mapped folders are not also installed inside visiodometry/ itself
                expected.add(f"{installed}/{rel}")
    found = {n for n in wheel.namelist() if ".dist-info/" not in n}
    assert found == expected


def test_wheel_carries_the_licence_its_metadata_names(wheel: zipfile.ZipFile) -> None:
    (meta,) = (n for n in wheel.namelist() if n.endswith(".dist-info/METADATA"))
    text = wheel.read(meta).decode()
    assert "License-Expression: BSD-3-Clause" in text
    (lic,) = (n for n in wheel.namelist() if n.endswith("/licenses/LICENSE"))
    assert "BSD 3-Clause License" in wheel.read(lic).decode()
    assert wheel.read(lic) == (ROOT / "LICENSE").read_bytes()


def test_wheel_ships_the_type_marker_of_the_namespace(wheel: zipfile.ZipFile) -> None:
    # PEP 561: the top-level package's marker covers its subpackages
    assert "visiodometry/py.typed" in set(wheel.namelist())
