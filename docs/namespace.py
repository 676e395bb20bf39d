"""mkdocs hook of ``docs/mkdocs.yml``: the API reference reads the installed namespace.

The repository keeps the library layers in top-level folders (``calibration/``,
``datasets/``, ``fusion/``) that install as ``visiodometry.calibration``, ``.datasets`` and
``.fusion`` (the package-dir mapping in ``pyproject.toml``). griffe, which reads the
docstrings for mkdocstrings, follows folders, not that mapping (an editable install does not
help: it finds ``visiodometry/`` without the three). So, as ``.ci/typecheck`` does for mypy,
this points the python handler at the view of ``.ci/namespace_view.py`` (a temporary folder
of symbolic links laid out as the namespace) and removes the folder when mkdocs ends.
Nothing is written into the checkout.
"""

from __future__ import annotations

import importlib.util
import shutil
import sys
from pathlib import Path
from typing import Any

from mkdocs.plugins import event_priority

ROOT = Path(__file__).resolve().parents[1]


def _view_module() -> Any:
    """``.ci/namespace_view.py`` (the view ``.ci/typecheck`` gives mypy), loaded by path."""
    spec = importlib.util.spec_from_file_location(
        "visiodometry_namespace_view", ROOT / ".ci" / "namespace_view.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


_view = _view_module()
MAPPED: tuple[str, ...] = _view.MAPPED
_views: list[Path] = []


def namespace_view(root: Path = ROOT) -> Path:
    """The view of ``.ci/namespace_view.py`` (the caller removes it)."""
    path: Path = _view.namespace_view(root, prefix="visiodometry-docs.")
    return path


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
