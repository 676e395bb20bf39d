"""The checkout laid out as the installed namespace, for tools that follow folders.

The repository keeps the library layers in top-level folders (``calibration/``,
``datasets/``, ``fusion/``) that install as ``visiodometry.calibration``, ``.datasets`` and
``.fusion`` (the package-dir mapping in ``pyproject.toml``). mypy (``.ci/typecheck``) and
griffe (the docs' API reference, ``docs/namespace.py``) follow folders, not that mapping, so
both read a temporary folder of symbolic links made here: ``visiodometry/*`` plus the three
folders inside it. Nothing is written into the checkout.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAPPED = ("calibration", "datasets", "fusion")  # folder name = name inside visiodometry


def namespace_view(root: Path = ROOT, *, prefix: str = "visiodometry-view.") -> Path:
    """A new temporary folder holding ``visiodometry/`` laid out as the installed namespace.

    Parameters
    ----------
    root : Path
        The checkout.
    prefix : str
        The temporary folder's name prefix.

    Returns
    -------
    Path
        The folder to search for ``visiodometry`` (the caller removes it).
    """
    tmp = Path(tempfile.mkdtemp(prefix=prefix))
    view = tmp / "visiodometry"
    view.mkdir()
    for entry in (root / "visiodometry").iterdir():
        if entry.name != "__pycache__":
            (view / entry.name).symlink_to(entry)
    for name in MAPPED:
        (view / name).symlink_to(root / name)
    return tmp
