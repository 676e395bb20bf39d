"""The layering of the design: one namespace, and each layer imports only the layers below it.

From the bottom up: ``visiodometry.core`` (imports nothing of the project),
``visiodometry.calibration``, ``visiodometry.datasets``, ``visiodometry.fusion``,
``visiodometry.vision``, ``visiodometry.app``; the package's own top (``visiodometry``,
``__main__``) sits above them all. Every import counts, also those inside functions and under
``TYPE_CHECKING``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ["core", "calibration", "datasets", "fusion", "vision", "app", "top"]
#: where each layer's files are in the checkout (the package-dir mapping of pyproject.toml)
FOLDERS = {
    "core": ROOT / "visiodometry" / "core",
    "calibration": ROOT / "calibration",
    "datasets": ROOT / "datasets",
    "fusion": ROOT / "fusion",
    "vision": ROOT / "visiodometry" / "vision",
    "app": ROOT / "visiodometry" / "app",
}
#: the repository's folders that used to be import packages of their own
OLD_TOPLEVELS = {"calibration", "datasets", "fusion"}


def _files(layer: str) -> list[Path]:
    if layer == "top":
        return sorted((ROOT / "visiodometry").glob("*.py"))
    return sorted(FOLDERS[layer].rglob("*.py"))


def _imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.extend(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            assert node.level == 0, f"{path}: relative import of {node.module}"
            names.append(node.module)
            if node.module == "visiodometry":
                names.extend(f"visiodometry.{alias.name}" for alias in node.names)
    return names


def _layer_of(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "visiodometry":
        return None
    if len(parts) == 1 or parts[1] in {"_version", "__main__"}:
        return "top" if len(parts) > 1 and parts[1] == "__main__" else None
    return parts[1] if parts[1] in LAYERS else "top"


def test_every_module_of_the_checkout_belongs_to_a_layer() -> None:
    every = set(ROOT.joinpath("visiodometry").rglob("*.py"))
    for name in ("calibration", "datasets", "fusion"):
        every |= set(ROOT.joinpath(name).rglob("*.py"))
    placed = {p for layer in LAYERS for p in _files(layer)}
    assert every == placed


@pytest.mark.parametrize("layer", LAYERS)
def test_layer_imports_only_the_layers_below_it(layer: str) -> None:
    allowed = set(LAYERS[: LAYERS.index(layer) + 1])
    offenders = []
    files = _files(layer)
    assert files
    for path in files:
        for module in _imports(path):
            top = module.split(".")[0]
            if top in OLD_TOPLEVELS:
                offenders.append(f"{path.relative_to(ROOT)} imports {module} (not installed)")
            found = _layer_of(module)
            if found is not None and found not in allowed:
                offenders.append(f"{path.relative_to(ROOT)} imports {module} ({found})")
    assert not offenders, "; ".join(offenders)


def test_tests_and_benchmarks_import_the_installed_namespace() -> None:
    offenders = []
    for path in sorted((ROOT / "tests").rglob("*.py")):
        for module in _imports(path):
            if module.split(".")[0] in OLD_TOPLEVELS:
                offenders.append(f"{path.relative_to(ROOT)} imports {module}")
    assert not offenders, "; ".join(offenders)
