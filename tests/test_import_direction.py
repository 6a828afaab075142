"""The dependency direction of the project (docs/CONTRACTS.md, "Dependency direction"):

    geometry <- service          (numpy, OpenCV, numba; service adds onnxruntime + FastAPI, never torch)
    geometry <- model <- export  (torch lives only in model/ and export/)

Checked two ways: statically on every import statement, and dynamically by importing each
service and geometry module (and the torch-free subcommands: serve, detect, evaluate, oracle,
synth) in a fresh interpreter and asserting torch was not loaded.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest
from tests.support import REPO

PACKAGES = ("geometry", "model", "export", "service", "stereo_rcnn")
# package -> project packages it may import
ALLOWED = {
    "geometry": set(),
    "service": {"geometry"},
    "model": {"geometry"},
    "export": {"model", "geometry"},
    # the console script sits on top: its commands call the four library packages
    "stereo_rcnn": {"geometry", "model", "export", "service"},
}
NO_TORCH = ("geometry", "service")
# the subcommands that work in an install without torch (stereo_rcnn/cli.py)
NO_TORCH_COMMANDS = ("stereo_rcnn.cli", "stereo_rcnn.commands.serve", "stereo_rcnn.commands.detect",
                     "stereo_rcnn.commands.evaluate", "stereo_rcnn.commands.oracle", "stereo_rcnn.commands.synth")


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def _modules(pkg: str) -> list[Path]:
    return sorted((REPO / pkg).rglob("*.py"))


@pytest.mark.parametrize("pkg", PACKAGES)
def test_static_import_direction(pkg: str) -> None:
    bad = []
    for path in _modules(pkg):
        imported = _imports(path)
        project = imported & set(PACKAGES)
        for other in project - {pkg} - ALLOWED[pkg]:
            bad.append(f"{path.relative_to(REPO)} imports {other}")
        if pkg in NO_TORCH and imported & {"torch", "torchvision", "onnxscript"}:
            bad.append(f"{path.relative_to(REPO)} imports torch")
        if pkg == "geometry" and imported & {"onnxruntime", "fastapi"}:
            bad.append(f"{path.relative_to(REPO)} imports a serving dependency")
    assert not bad, "\n".join(bad)


def test_checker_sees_a_violation(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text("import os\nfrom torch import nn\nimport model.stereo_rcnn\n")
    assert {"torch", "model"} <= _imports(bad)


@pytest.mark.parametrize("pkg", (*NO_TORCH, "stereo_rcnn"))
def test_runtime_no_torch(pkg: str) -> None:
    mods = [".".join(p.relative_to(REPO).with_suffix("").parts) for p in _modules(pkg)]
    mods = [m.removesuffix(".__init__") for m in mods]
    if pkg == "stereo_rcnn":  # only the subcommands that must work without torch
        mods = list(NO_TORCH_COMMANDS)
    code = (
        "import importlib, sys\n"
        f"for m in {mods!r}:\n"
        "    importlib.import_module(m)\n"
        "bad = [m for m in ('torch', 'onnxscript') if m in sys.modules]\n"
        "print(bad)\n"
        "sys.exit(1 if bad else 0)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
