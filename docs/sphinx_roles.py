"""griffe extension of ``docs/mkdocs.yml``: Sphinx roles in docstrings become checked links.

The docstrings name other objects the numpydoc way, with Sphinx roles (``:class:`Fuser```,
``:func:`~visiodometry.core.atomic.claim_output```; a ``~`` shows the last part only).
mkdocstrings does not read roles, so each is resolved here in the scope of the object whose
docstring it is, as Python would resolve the name there:

- a name of the toolkit that the API reference shows becomes a cross-reference to it;
- a name of the toolkit that it does not show (private, or without a docstring) and a
  dotted name from another package (``warnings.warn``) become code;
- any other name (one that resolves to nothing) stays a cross-reference, which autorefs
  cannot find: a warning, and the strict build fails on it.
"""

from __future__ import annotations

import contextlib
import re
from typing import Any

from griffe import Extension, GriffeLoader, Object

_ROLE = re.compile(
    r":(?:py:)?(?:mod|class|func|meth|attr|data|exc|obj|const):`(~?)([\w.]+?)(?:\(\))?`"
)
TOP = "visiodometry"


def _shown(obj: Object) -> bool:
    """Whether the API reference renders ``obj`` (so that a link to it has a target)."""
    parts = obj.path.split(".")
    if any(p.startswith("_") for p in parts[1:]):
        return False
    return obj.is_module or bool(obj.docstring)


def _target(obj: Object, name: str, loader: GriffeLoader) -> tuple[str, Object | None]:
    """The full path ``name`` means in ``obj``'s docstring, and the object, if found."""
    head = name.split(".", 1)[0]
    candidates = [name]
    scope: Object | None = obj
    while scope is not None:  # the object's own members, then its parents' (a method's class)
        with contextlib.suppress(Exception):  # griffe raises several kinds: try the next scope
            candidates.append(scope.resolve(head) + name[len(head) :])
        scope = scope.parent
    for path in candidates:
        try:
            found = loader.modules_collection[path]
        except Exception:  # not an object of the loaded modules
            continue
        while found.is_alias:
            try:
                found = found.final_target
            except Exception:  # an alias to another package
                return found.target_path, None
        return found.path, found
    return candidates[-1] if len(candidates) > 1 else name, None


class SphinxRoles(Extension):
    """Sphinx roles in docstrings to cross-references or code, as the objects are loaded."""

    def on_object(self, *, obj: Object, loader: GriffeLoader, **kwargs: Any) -> None:
        if obj.is_alias or obj.docstring is None or ":`" not in obj.docstring.value:
            return

        def replace(match: re.Match[str]) -> str:
            short, name = match.group(1), match.group(2)
            path, found = _target(obj, name, loader)
            shown = name.rsplit(".", 1)[-1] if short else name
            if found is not None and _shown(found):
                return f"[`{shown}`][{found.path}]"
            if found is not None or ("." in path and path.split(".")[0] != TOP):
                return f"`{shown}`"  # not shown in the reference, or another package's
            return f"[`{shown}`][{path}]"  # resolves to nothing: autorefs will say so

        obj.docstring.value = _ROLE.sub(replace, obj.docstring.value)
