"""Sizes a reader can hold: no library module over 600 lines, no function over 120.

Applies to the five packages (geometry, model, export, service, stereo_rcnn). A function is
counted from its ``def`` line to its last line (methods and nested functions included, each on
its own); decorators are not counted. Split where the logic splits, not mechanically.
"""

from __future__ import annotations

import ast

import pytest

from tests.support import REPO

PACKAGES = ("geometry", "model", "export", "service", "stereo_rcnn")
MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 120


def oversized(source: str, name: str) -> list[str]:
    """What in one module's ``source`` exceeds the limits, one line each (empty: nothing)."""
    found = []
    n_lines = len(source.splitlines())
    if n_lines > MAX_MODULE_LINES:
        found.append(f"{name}: {n_lines} lines (module limit {MAX_MODULE_LINES})")
    for node in ast.walk(ast.parse(source, filename=name)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            length = node.end_lineno - node.lineno + 1
            if length > MAX_FUNCTION_LINES:
                found.append(f"{name}:{node.lineno}: {node.name}() {length} lines (function limit "
                             f"{MAX_FUNCTION_LINES})")
    return found


def test_the_checker_names_long_modules_and_functions() -> None:
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))  # def + 120 lines: 121
    long_function = f"@decorator\ndef too_long():\n{body}\n"
    assert oversized(long_function, "m.py") == [f"m.py:2: too_long() {MAX_FUNCTION_LINES + 1} lines "
                                                f"(function limit {MAX_FUNCTION_LINES})"]
    method = "class C:\n    async def method(self):\n" + "\n".join(f"        y{i} = {i}" for i in range(130)) + "\n"
    assert [s.split(": ", 1)[1] for s in oversized(method, "c.py")] == ["method() 131 lines (function limit 120)"]
    just_fits = "def fits():\n" + "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES - 1)) + "\n"
    assert oversized(just_fits, "ok.py") == []
    long_module = "\n".join(f"x{i} = {i}" for i in range(MAX_MODULE_LINES + 1)) + "\n"
    assert oversized(long_module, "big.py") == [f"big.py: {MAX_MODULE_LINES + 1} lines (module limit 600)"]
    assert oversized("\n".join(f"x{i} = {i}" for i in range(MAX_MODULE_LINES)), "fine.py") == []


@pytest.mark.parametrize("package", PACKAGES)
def test_library_modules_and_functions_fit_the_limits(package: str) -> None:
    paths = sorted((REPO / package).rglob("*.py"))
    assert paths, f"no modules under {package}/"
    found = [line for path in paths
             for line in oversized(path.read_text(encoding="utf-8"), str(path.relative_to(REPO)))]
    assert not found, "split where the logic splits:\n" + "\n".join(found)
