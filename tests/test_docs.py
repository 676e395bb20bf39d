"""The documents: the README's size and links, an API page for every public module, and the
page the benchmarks write (skipped where the ``docs`` extra is not installed; ``.ci/run``
installs it, runs this file and builds the site with ``mkdocs build --strict``)."""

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


# -- the benchmarks' page -------------------------------------------------------------------

_report = _load(ROOT / "tests" / "bench" / "_report.py", "visiodometry_bench_report")


def test_benchmarks_page_has_one_section_per_benchmark() -> None:
    page = (PAGES / "benchmarks.md").read_text(encoding="utf-8")
    names = [m["name"] for m in _report._SECTION.finditer(page)]
    assert names == list(_report.ORDER)
    scripts = sorted(
        p.stem.removeprefix("bench_") for p in (ROOT / "tests" / "bench").glob("bench_*.py")
    )
    assert sorted(names) == scripts


def test_a_run_replaces_only_its_own_section(tmp_path: Path) -> None:
    page = tmp_path / "benchmarks.md"
    page.write_text((PAGES / "benchmarks.md").read_text(encoding="utf-8"), encoding="utf-8")
    before = {m["name"]: m.group(0) for m in _report._SECTION.finditer(page.read_text())}
    _report.record("fusion", "a table\n\nfusion: poses=3 poses_per_s_first10k=1.0\n", page)
    text = page.read_text(encoding="utf-8")
    after = {m["name"]: m.group(0) for m in _report._SECTION.finditer(text)}
    assert list(after) == list(_report.ORDER)
    assert {n: s for n, s in after.items() if n != "fusion"} == {
        n: s for n, s in before.items() if n != "fusion"
    }
    assert "Last line:\n\n```text\nfusion: poses=3 poses_per_s_first10k=1.0\n```" in after["fusion"]
    assert "a table" in after["fusion"] and "Seeded" not in after["fusion"]
    assert text.startswith("# Benchmarks\n")
    _report.record("fusion", "again\nfusion: poses=4\n", page)
    again = page.read_text(encoding="utf-8")
    assert again.count("<!-- bench:fusion -->") == 1 and "poses=3" not in again
    assert not list(tmp_path.glob(".*.tmp"))


def test_a_first_run_makes_the_page(tmp_path: Path) -> None:
    page = tmp_path / "benchmarks.md"
    _report.record("zeta", "only line\n", page)
    _report.record("shifts", "shifts: textured_rms_px=0.01\n", page)
    text = page.read_text(encoding="utf-8")
    assert text.startswith(_report.HEADER)
    assert text.index("<!-- bench:shifts -->") < text.index("<!-- bench:zeta -->")


def test_run_prints_as_before_and_records_only_a_success(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    page = tmp_path / "benchmarks.md"
    monkeypatch.setattr(_report, "PAGE", page)

    def failing() -> int:
        print("half a table")
        return 1

    assert _report.run(failing, "shifts") == 1
    assert not page.exists()
    assert capsys.readouterr().out == "half a table\n"

    def passing() -> int:
        print("table")
        print("shifts: textured_rms_px=0.0100")
        return 0

    assert _report.run(passing, "shifts") == 0
    assert capsys.readouterr().out.startswith("table\nshifts: textured_rms_px=0.0100\n")
    assert "```text\nshifts: textured_rms_px=0.0100\n```" in page.read_text(encoding="utf-8")


# -- Sphinx roles in docstrings -------------------------------------------------------------


def test_sphinx_roles_become_links_code_or_a_reference_autorefs_rejects(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    griffe = pytest.importorskip("griffe")
    roles = _load(ROOT / "docs" / "sphinx_roles.py", "visiodometry_docs_sphinx_roles")
    monkeypatch.setattr(roles, "TOP", "probe")  # a package of its own, not the checkout's
    modules = {
        "a.py": (
            "import warnings\n"
            "from probe.b import Shown\n\n"
            "def f():\n"
            '    """See :func:`g`, :class:`~probe.b.Shown`, :class:`Shown`,\n'
            "    :func:`_private`, :func:`warnings.warn` and :func:`nowhere`.\n"
            '    """\n\n'
            "def g():\n"
            '    """Documented."""\n\n'
            "def _private():\n"
            '    """Not shown."""\n'
        ),
        "b.py": 'class Shown:\n    """Documented."""\n',
    }
    with griffe.temporary_visited_package(
        "probe", modules, extensions=griffe.load_extensions(roles.SphinxRoles)
    ) as package:
        text = package["a.f"].docstring.value
    assert text.split("\n")[0] == (
        "See [`g`][probe.a.g], [`Shown`][probe.b.Shown], [`Shown`][probe.b.Shown],"
    )
    assert "`_private`, `warnings.warn` and [`nowhere`][" in text
