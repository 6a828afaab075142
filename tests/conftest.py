from pathlib import Path
from typing import Iterator

import pytest
from fastapi.testclient import TestClient

from geometry.calib import KITTI_P2, KITTI_P3, RectifiedStereo
from tests.support import TEST_DATA
from tests.support.contract_model import build_contract_model, render_pair
from tests.support.service import SCENE_OBJECTS, SCENE_SIZE, app_client, calib_text, encode_png

KITTI_DEMO = TEST_DATA / "kitti_demo"  # one real KITTI frame; see its SOURCES.md (CC BY-NC-SA 3.0)


@pytest.fixture(scope="session")
def kitti_demo() -> Path:
    return KITTI_DEMO


# The service and command-line fixtures: the contract ONNX model, a toy scene, an app client.
@pytest.fixture(scope="session")
def contract_model(tmp_path_factory) -> Path:
    """Contract graph with a fixed 0.5 resize (the ``tiny``/``lite`` style policy)."""
    return build_contract_model(tmp_path_factory.mktemp("models") / "contract.onnx", scale=0.5)


@pytest.fixture(scope="session")
def contract_model_no_score(tmp_path_factory) -> Path:
    """The contract graph without the optional keypoint_score output (an older export)."""
    return build_contract_model(tmp_path_factory.mktemp("models_ns") / "contract_ns.onnx", scale=0.5,
                                keypoint_score=None, name="contract-no-score")


@pytest.fixture(scope="session")
def contract_model_short_side(tmp_path_factory) -> Path:
    """Contract graph with a short-side policy (150 px, long side capped at 400): anisotropic rounding."""
    return build_contract_model(tmp_path_factory.mktemp("models_ss") / "contract_ss.onnx", scale=None,
                                short_side=150, max_side=400, pad_multiple=32, name="contract-ss")


@pytest.fixture(scope="session")
def scene_stereo() -> RectifiedStereo:
    """KITTI's P2/P3 with the principal point moved into the smaller test image."""
    p2, p3 = KITTI_P2.copy(), KITTI_P3.copy()
    w, h = SCENE_SIZE
    for p in (p2, p3):
        p[0, 2] = w / 2.0
        p[1, 2] = h / 2.0 - 20.0
    # keep P2/P3 translations consistent with the moved principal point (translations are K t)
    return RectifiedStereo(p2, p3)


@pytest.fixture(scope="session")
def scene(scene_stereo):
    """dict: left/right (H, W, 3) uint8 RGB, their PNG bytes, calib text, drawn boxes."""
    w, h = SCENE_SIZE
    left, right, drawn = render_pair(scene_stereo, SCENE_OBJECTS, width=w, height=h, seed=1)
    return {"left": left, "right": right, "left_png": encode_png(left), "right_png": encode_png(right),
            "calib": calib_text(scene_stereo), "drawn": drawn, "stereo": scene_stereo}


@pytest.fixture(scope="module")
def client(contract_model) -> Iterator[TestClient]:
    with app_client(contract_model, max_upload_bytes=4_000_000, max_pixels=400_000, max_side=2048) as c:
        yield c
