"""Fixtures of the service tests: the contract ONNX model, a toy scene, app clients, a live server."""

from __future__ import annotations

import socket
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
import pytest
from contract_model import build_contract_model, render_pair
from fastapi.testclient import TestClient

from geometry.calib import KITTI_P2, KITTI_P3, RectifiedStereo
from service.app import create_app
from service.settings import ServiceSettings

# Two objects of the toy world (colour = class channel), drawn with KITTI's camera.
SCENE_OBJECTS = [{"colour": 0, "x": -2.0, "z": 15.0}, {"colour": 1, "x": 3.0, "z": 25.0, "texture": (140, 220)}]
SCENE_SIZE = (640, 224)  # (W, H): small keeps the tests fast; the camera's cx is moved to fit


def encode_png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
    assert ok
    return buf.tobytes()


def encode_jpeg(rgb: np.ndarray, quality: int = 95) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def calib_text(stereo: RectifiedStereo) -> str:
    return stereo.to_kitti_calib().to_text()


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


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


def wait_ready(client, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if client.get("/readyz").status_code == 200:
            return
        time.sleep(0.02)
    raise AssertionError("service did not become ready")


@contextmanager
def app_client(model: Path, *, raise_server_exceptions: bool = True, detector_factory=None,
               **settings) -> Iterator[TestClient]:
    app = create_app(ServiceSettings(model=model, **settings), detector_factory=detector_factory)
    with TestClient(app, raise_server_exceptions=raise_server_exceptions) as client:
        wait_ready(client)
        yield client


@pytest.fixture(scope="module")
def client(contract_model) -> Iterator[TestClient]:
    with app_client(contract_model, max_upload_bytes=4_000_000, max_pixels=400_000, max_side=2048) as c:
        yield c


def detect_files(left: bytes, right: bytes, calib: str | None = None, *, left_type="image/png",
                 right_type="image/png") -> dict:
    files = {"left": ("left.png", left, left_type), "right": ("right.png", right, right_type)}
    if calib is not None:
        files["calib"] = ("calib.txt", calib.encode(), "text/plain")
    return files


@contextmanager
def live_server(app) -> Iterator[str]:
    """Run ``app`` under uvicorn in a thread on 127.0.0.1 and a free port; yields the base URL."""
    import uvicorn

    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning",
                                           lifespan="on"))
    thread = threading.Thread(target=server.run, name="uvicorn-test", daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise AssertionError("uvicorn did not start")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=30)
