"""The documents: the README's size and links, and an API page for every public module
(skipped where the ``docs`` extra is not installed; ``.ci/run`` installs it, runs this file
and builds the site with ``mkdocs build --strict``)."""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path
from types import ModuleType

import pytest

pytest.importorskip("mkdocs", reason="the docs extra is not installed (pip install -e '.[docs]')")
pytest.importorskip("mkdocstrings", reason="the docs extra is not installed")

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = ROOT / "docs" / "pages"
README_MAX_BYTES = 12 * 1024
_LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)")
_DIRECTIVE = re.compile(r"^::: ([\w.]+)\s*$", re.M)


def _load(path: Path, name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _package_dir() -> dict[str, str]:
    if sys.version_info < (3, 11):
        pytest.skip("reading pyproject.toml needs tomllib (Python 3.11)")
    import tomllib

    config = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    mapping: dict[str, str] = config["tool"]["setuptools"]["package-dir"]
    return mapping


def public_modules() -> set[str]:
    """Every module of the installed namespace whose dotted name has no ``_`` part, found
    in the checkout through pyproject.toml's package-dir mapping."""
    mapping = _package_dir()
    mapped_inside = {p.split(".", 1)[1] for p in mapping if "." in p}
    names = set()
    for package, folder in mapping.items():
        base = ROOT / folder
        for path in base.rglob("*.py"):
            parts = list(path.relative_to(base).with_suffix("").parts)
            if package == "visiodometry" and parts[0] in mapped_inside:
                continue  # a folder of that name inside visiodometry/ is not the package
            if parts[-1] == "__init__":
                parts.pop()
            if not any(p.startswith("_") for p in parts):
                names.add(".".join([package, *parts]))
    return names


def documented_modules() -> dict[str, Path]:
    """The identifier of every ``::: name`` directive of the API pages, with its page."""
    found: dict[str, Path] = {}
    for page in sorted((PAGES / "api").glob("*.md")):
        for name in _DIRECTIVE.findall(page.read_text(encoding="utf-8")):
            assert name not in found, f"{name} is documented twice: {found[name]} and {page}"
            found[name] = page
    return found


def test_every_public_module_has_an_api_page() -> None:
    documented = documented_modules()
    missing = sorted(public_modules() - set(documented))
    assert not missing, (
        "public modules without an API page (add '::: NAME' to its layer's page in "
        f"docs/pages/api/): {missing}"
    )


def test_api_pages_name_only_modules_that_exist() -> None:
    stale = {n: p.name for n, p in documented_modules().items() if n not in public_modules()}
    assert not stale, f"API pages name modules that are not there: {stale}"


def test_each_layer_has_its_own_api_page() -> None:
    documented = documented_modules()
    for name, page in documented.items():
        layer = name.split(".")[1] if "." in name else "index"
        assert page.stem == layer, f"{name} belongs on api/{layer}.md, not api/{page.name}"


def test_the_docs_namespace_view_follows_the_package_dir_mapping() -> None:
    view = _load(ROOT / "docs" / "namespace.py", "visiodometry_docs_namespace")
    mapping = _package_dir()
    assert {f"visiodometry.{n}": n for n in view.MAPPED} == {
        k: v for k, v in mapping.items() if k != "visiodometry"
    }
    assert mapping["visiodometry"] == "visiodometry"


def test_readme_is_at_most_12_kb() -> None:
    size = len(README.read_bytes())
    assert size <= README_MAX_BYTES, f"README.md is {size} bytes; move detail to docs/pages/"


def _slug(heading: str) -> str:
    """A heading's anchor as GitHub and mkdocs' toc make it (for the headings used here)."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    text = re.sub(r"```.*?```", "", page.read_text(encoding="utf-8"), flags=re.S)
    return {_slug(h) for h in re.findall(r"^#+ (.+)$", text, flags=re.M)}


@pytest.mark.parametrize(
    "page",
    [README, *sorted(PAGES.rglob("*.md"))],
    ids=lambda p: str(p.relative_to(ROOT)),
)
def test_relative_links_resolve(page: Path) -> None:
    text = re.sub(r"```.*?```", "", page.read_text(encoding="utf-8"), flags=re.S)
    broken = []
    for target in _LINK.findall(text):
        if re.match(r"[a-z]+:", target):
            continue  # an address, not a file of the repository
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            broken.append(f"{target} (no {dest.relative_to(ROOT)})")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            broken.append(f"{target} (no heading #{anchor} in {dest.relative_to(ROOT)})")
    assert not broken, f"{page.relative_to(ROOT)}: {broken}"


def test_readme_links_every_page_of_the_docs() -> None:
    text = README.read_text(encoding="utf-8")
    linked = {(ROOT / t.partition("#")[0]).resolve() for t in _LINK.findall(text)}
    pages = {p.resolve() for p in PAGES.glob("*.md")} | {(PAGES / "api" / "index.md").resolve()}
    assert not sorted(str(p.relative_to(ROOT)) for p in pages - linked)
