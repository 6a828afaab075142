"""Helpers of the service and command-line tests: image bytes, form parts, app clients, a live server."""

from __future__ import annotations

import socket
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
from fastapi.testclient import TestClient

from geometry.calib import RectifiedStereo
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
