"""Issue 12, every section: each case names the test that checks it (``tests/issue12.py``).

``pytest -m issue12`` runs every case's check once; here the catalogue itself is checked:
each case names a test function that exists (and, for a parametrised one, one of its
parameters), every section of the issue has its cases, and no name is used twice.
"""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path

import pytest

from tests.issue12 import CASES, Case

TESTS = Path(__file__).resolve().parent


@cache
def _functions(module: Path) -> dict[str, ast.FunctionDef]:
    tree = ast.parse(module.read_text(encoding="utf-8"))
    return {n.name: n for n in tree.body if isinstance(n, ast.FunctionDef)}


def _strings(node: ast.AST) -> set[str]:
    return {
        n.value for n in ast.walk(node) if isinstance(n, ast.Constant) and isinstance(n.value, str)
    }


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_case_names_a_test_that_exists(case: Case) -> None:
    path, _, rest = case.test.partition("::")
    module = TESTS / path
    assert module.exists(), f"{case.name}: {path} does not exist"
    if not rest:
        return  # a module or folder of its own (section 4's catalogue, the fuzzing suite)
    name, _, param = rest.partition("[")
    functions = _functions(module)
    assert name in functions, f"{case.name}: {path} has no {name}"
    if param:
        params = set().union(*(_strings(d) for d in functions[name].decorator_list))
        assert param.rstrip("]") in params, f"{case.name}: {name} has no parameter {param}"


def test_every_section_has_its_cases_and_names_are_unique() -> None:
    assert {c.section for c in CASES} == {1, 2, 3, 4, 5, 6}
    names = [c.name for c in CASES]
    assert len(names) == len(set(names))


def test_the_section_4_catalogue_is_a_parameter_each() -> None:
    # section 4 keeps its own table: every case a parameter of its test_catalogue
    from tests.test_error_catalogue import CASES as SECTION_4

    assert len(SECTION_4) >= 20
    assert "test_catalogue" in _functions(TESTS / "test_error_catalogue.py")
