"""Code shared by the tests: paths, service helpers, the contract model, process helpers."""

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
TEST_DATA = REPO / "tests" / "data"
