"""mkdocs hook of ``docs/mkdocs.yml``: the API reference reads the installed namespace.

The repository keeps the library layers in top-level folders (``calibration/``,
``datasets/``, ``fusion/``) that install as ``visiodometry.calibration``, ``.datasets`` and
``.fusion`` (the package-dir mapping in ``pyproject.toml``). griffe, which reads the
docstrings for mkdocstrings, follows folders, not that mapping (an editable install does not
help: it finds ``visiodometry/`` without the three). So, as ``.ci/typecheck`` does for mypy,
this lays the checkout out as the namespace in a temporary folder of symbolic links
(``visiodometry/*`` plus the three folders inside it), points the python handler there, and
removes the folder when mkdocs ends. Nothing is written into the checkout.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Any

from mkdocs.plugins import event_priority

ROOT = Path(__file__).resolve().parents[1]
MAPPED = ("calibration", "datasets", "fusion")  # folder name = name inside visiodometry
_views: list[Path] = []


def namespace_view(root: Path = ROOT) -> Path:
    """A temporary folder holding ``visiodometry/`` laid out as the installed namespace.

    Parameters
    ----------
    root : Path
        The checkout.

    Returns
    -------
    Path
        The folder to search for ``visiodometry`` (the caller removes it).
    """
    tmp = Path(tempfile.mkdtemp(prefix="visiodometry-docs."))
    view = tmp / "visiodometry"
    view.mkdir()
    for entry in (root / "visiodometry").iterdir():
        if entry.name != "__pycache__":
            (view / entry.name).symlink_to(entry)
    for name in MAPPED:
        (view / name).symlink_to(root / name)
    return tmp


@event_priority(100)  # before mkdocstrings makes its handlers from this configuration
def on_config(config: Any) -> Any:
    view = namespace_view()
    _views.append(view)
    handlers = config.plugins["mkdocstrings"].config.handlers
    handlers.setdefault("python", {})["paths"] = [str(view)]
    return config


def on_shutdown() -> None:
    while _views:
        shutil.rmtree(_views.pop(), ignore_errors=True)
