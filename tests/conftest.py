from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data"
KITTI_DEMO = DATA / "kitti_demo"  # one real KITTI frame; see its SOURCES.md (CC BY-NC-SA 3.0)


@pytest.fixture(scope="session")
def kitti_demo() -> Path:
    return KITTI_DEMO
