"""The repository's documents stand on their own: nothing cites a document a user of it does not have.

Docs, docstrings and comments point to README.md and docs/ instead (the contracts are in
docs/CONTRACTS.md, docs/SERVICE.md and docs/EVALUATION.md).
"""

from __future__ import annotations

import re
from pathlib import Path
from tests.support import REPO

_FOLDERS = ("bench", "docker", "docs", "export", "geometry", "model", "scripts", "service", "stereo_rcnn", "tests",
            ".ci")
_FILES = ("README.md", "Makefile", "pyproject.toml")
_SUFFIXES = {".py", ".md", ".toml", ".txt", ".sh", ".yml", ".yaml", ".js", ".css", ".html", ".cfg", ""}
# spelled in pieces so that this file does not match itself
_FOREIGN = re.compile("|".join([r"DESIGN" + r"\.md", r"DEVELOPERS" + r"\.md", r"\.\./" + r"shared\b",
                                "/" + "work" + r"/shared\b"]))


def _text_files() -> list[Path]:
    files = [REPO / f for f in _FILES]
    for folder in _FOLDERS:
        files += [p for p in (REPO / folder).rglob("*") if p.is_file() and p.suffix in _SUFFIXES
                  and "__pycache__" not in p.parts and p.stat().st_size < 2_000_000]
    return files


def test_no_document_cites_a_file_outside_the_repository() -> None:
    hits = []
    for path in _text_files():
        try:
            text = path.read_text(encoding="utf-8")
        except (UnicodeDecodeError, FileNotFoundError):
            continue
        for n, line in enumerate(text.splitlines(), 1):
            if _FOREIGN.search(line):
                hits.append(f"{path.relative_to(REPO)}:{n}: {line.strip()[:100]}")
    assert hits == [], "\n".join(hits)
