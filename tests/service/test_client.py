"""``service.client.DetectClient`` against a live server (contract model) and a scripted transport."""

from __future__ import annotations

import json
import threading
from datetime import datetime, timedelta, timezone
from email.utils import format_datetime

import cv2
import httpx
import numpy as np
import pytest
from tests.support.service import free_port, live_server

from geometry.kitti.labels import parse_labels
from service.app import create_app, load_detector
from service.client import (DetectAPIError, DetectClient, DetectClientError, DetectConnectionError, encode_png,
                            retry_after_s)
from service.schemas import DetectedObject, DetectResponse
from service.settings import ServiceSettings


@pytest.fixture(scope="module")
def server_url(contract_model):
    with live_server(create_app(ServiceSettings(model=contract_model))) as url:
        with DetectClient(url) as c:
            for _ in range(300):
                try:
                    c.ready()
                    break
                except DetectAPIError:
                    threading.Event().wait(0.05)
        yield url


def _objects(resp: DetectResponse) -> list[dict]:
    return [o.model_dump(by_alias=True) for o in resp.objects]


def test_paths_bytes_and_arrays_give_the_same_typed_result(server_url, scene, tmp_path) -> None:
    (tmp_path / "l.png").write_bytes(scene["left_png"])
    (tmp_path / "r.png").write_bytes(scene["right_png"])
    (tmp_path / "calib.txt").write_text(scene["calib"])
    with DetectClient(server_url, timeout=30) as c:
        by_path = c.detect(tmp_path / "l.png", str(tmp_path / "r.png"), calib=tmp_path / "calib.txt")
        by_bytes = c.detect(scene["left_png"], scene["right_png"], calib=scene["calib"].encode())
        by_array = c.detect(scene["left"], scene["right"], calib=scene["stereo"])
        stereo = scene["stereo"]
        by_intrinsics = c.detect(scene["left"], scene["right"], intrinsics={
            "fx": stereo.fx, "fy": stereo.fy, "cx": stereo.cx, "cy": stereo.cy, "baseline": stereo.baseline_m})
    assert isinstance(by_path, DetectResponse) and isinstance(by_path.objects[0], DetectedObject)
    assert len(by_path.objects) == 2
    assert {o.class_ for o in by_path.objects} <= {"Car", "Pedestrian", "Cyclist"}
    assert by_path.image.width == scene["left"].shape[1]
    assert by_path.objects[0].corners_left is not None and len(by_path.objects[0].corners_left) == 8
    assert _objects(by_path) == _objects(by_bytes) == _objects(by_array)
    # intrinsics put the 3D frame at the left camera; the 2D boxes do not depend on it
    assert [o.box_left for o in by_intrinsics.objects] == [o.box_left for o in by_path.objects]


def test_kitti_png_options_and_raw_document(server_url, scene) -> None:
    with DetectClient(server_url) as c:
        doc = c.detect_document(scene["left_png"], scene["right_png"], calib=scene["stereo"], align=False)
        kitti = c.detect_kitti(scene["left_png"], scene["right_png"], calib=scene["stereo"], align=False)
        png = c.detect_png(scene["left_png"], scene["right_png"], calib=scene["stereo"])
        none = c.detect(scene["left_png"], scene["right_png"], calib=scene["stereo"], score_threshold=1.0)
    assert isinstance(doc, dict) and [o["aligned"] for o in doc["objects"]] == [False, False]
    assert len(parse_labels(kitti, "kitti")) == 2
    picture = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert picture.shape[:2] == (scene["left"].shape[0], scene["left"].shape[1] + scene["left"].shape[0])
    assert none.objects == []


def test_api_error_carries_the_json_error(server_url, scene) -> None:
    with DetectClient(server_url) as c:
        with pytest.raises(DetectAPIError) as info:
            c.detect(b"not an image", scene["right_png"], calib=scene["stereo"])
    err = info.value
    assert err.status == 400 and err.code == "invalid_image" and err.field == "left"
    assert err.body == {"error": {"code": "invalid_image", "message": err.message, "field": "left"}}
    assert isinstance(err, ValueError) and str(err).startswith("400 invalid_image: left:")


def test_bad_arguments_are_refused_before_sending(scene, tmp_path) -> None:
    with DetectClient("http://127.0.0.1:9", transport=httpx.MockTransport(lambda r: httpx.Response(500))) as c:
        with pytest.raises(DetectClientError, match="exactly one of calib or intrinsics"):
            c.detect(scene["left_png"], scene["right_png"])
        with pytest.raises(DetectClientError, match="missing cy, baseline"):
            c.detect(scene["left_png"], scene["right_png"], intrinsics={"fx": 1, "fy": 1, "cx": 1})
        with pytest.raises(DetectClientError, match="no such file"):
            c.detect(tmp_path / "none.png", scene["right_png"], calib=scene["stereo"])
        with pytest.raises(DetectClientError, match="uint8 or uint16"):
            c.detect(scene["left"].astype(np.float32), scene["right"], calib=scene["stereo"])


def test_encode_png_round_trips_rgb_rgba_gray_and_16_bit(scene) -> None:
    rgb = scene["left"]
    rgba = np.dstack([rgb, np.full(rgb.shape[:2], 200, np.uint8)])
    gray16 = (rgb[:, :, 0].astype(np.uint16) * 257)
    back = cv2.imdecode(np.frombuffer(encode_png(rgb), np.uint8), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(back[:, :, ::-1], rgb)
    back = cv2.imdecode(np.frombuffer(encode_png(rgba), np.uint8), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(back[:, :, [2, 1, 0, 3]], rgba)
    back = cv2.imdecode(np.frombuffer(encode_png(gray16), np.uint8), cv2.IMREAD_UNCHANGED)
    assert back.dtype == np.uint16 and np.array_equal(back, gray16)


def _scripted(statuses: list[tuple[int, dict]], body: dict):
    """A transport answering the given (status, headers) in turn, then 200 with ``body``."""
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request)
        if len(calls) <= len(statuses):
            status, headers = statuses[len(calls) - 1]
            return httpx.Response(status, headers=headers,
                                  json={"error": {"code": "saturated", "message": "busy", "field": None}})
        return httpx.Response(200, json=body)

    return httpx.MockTransport(handler), calls


def test_503_is_retried_after_retry_after(scene, server_url) -> None:
    with DetectClient(server_url) as real:
        body = real.detect_document(scene["left_png"], scene["right_png"], calib=scene["stereo"])
    transport, calls = _scripted([(503, {"Retry-After": "2"}), (503, {"Retry-After": "100"})], body)
    waits: list[float] = []
    with DetectClient("http://server", transport=transport, sleep=waits.append, max_retry_wait_s=5) as c:
        result = c.detect(scene["left_png"], scene["right_png"], calib=scene["stereo"])
    assert len(calls) == 3 and waits == [2.0, 5.0]  # the second wait is capped
    assert len(result.objects) == 2
    assert calls[2].url.params["format"] == "json"

    transport, calls = _scripted([(503, {})] * 3, body)
    waits = []
    with DetectClient("http://server", transport=transport, sleep=waits.append, retries=2, backoff_s=0.25) as c:
        with pytest.raises(DetectAPIError) as info:
            c.detect(scene["left_png"], scene["right_png"], calib=scene["stereo"])
    assert info.value.status == 503 and info.value.code == "saturated"
    assert len(calls) == 3 and waits == [0.25, 0.5]  # no Retry-After: exponential backoff

    transport, calls = _scripted([(422, {})], body)
    with DetectClient("http://server", transport=transport, sleep=waits.append) as c:
        with pytest.raises(DetectAPIError):
            c.detect(scene["left_png"], scene["right_png"], calib=scene["stereo"])
    assert len(calls) == 1  # other errors are not retried


def test_retries_while_the_model_loads(contract_model, scene) -> None:
    """A real 503 ``model_not_ready`` (Retry-After: 1) is waited out."""
    release = threading.Event()

    def slow_factory(settings):
        release.wait(10)
        return load_detector(settings)

    app = create_app(ServiceSettings(model=contract_model, retry_after_s=1), detector_factory=slow_factory)
    waits: list[float] = []

    def sleep(seconds: float) -> None:
        waits.append(seconds)
        release.set()  # the model finishes loading while the client waits
        threading.Event().wait(seconds)

    with live_server(app) as url, DetectClient(url, sleep=sleep) as c:
        result = c.detect(scene["left_png"], scene["right_png"], calib=scene["stereo"])
    assert waits[0] == 1.0 and len(result.objects) == 2


def test_connection_refused_is_retried_then_raised(scene) -> None:
    waits: list[float] = []
    url = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    with DetectClient(url, sleep=waits.append, retries=2, backoff_s=0.1) as c:
        with pytest.raises(DetectConnectionError, match="cannot reach"):
            c.detect(scene["left_png"], scene["right_png"], calib=scene["stereo"])
    assert waits == [0.1, 0.2]


def test_non_json_error_page(scene) -> None:
    transport = httpx.MockTransport(lambda r: httpx.Response(502, text="<html>Bad Gateway</html>"))
    with DetectClient("http://server", transport=transport) as c:
        with pytest.raises(DetectAPIError) as info:
            c.detect(scene["left_png"], scene["right_png"], calib=scene["stereo"])
    assert info.value.status == 502 and info.value.code == "http_502" and info.value.body is None


def test_retry_after_parsing() -> None:
    now = datetime(2026, 1, 1, 12, 0, 0, tzinfo=timezone.utc)
    assert retry_after_s("3") == 3.0 and retry_after_s(" 1.5 ") == 1.5 and retry_after_s("-4") == 0.0
    assert retry_after_s(format_datetime(now + timedelta(seconds=7), usegmt=True), now=now) == 7.0
    assert retry_after_s(format_datetime(now - timedelta(seconds=7), usegmt=True), now=now) == 0.0
    assert retry_after_s(None) is None and retry_after_s("soon") is None and retry_after_s("") is None


def test_cli_url_uses_the_client(server_url, scene, tmp_path, capsys) -> None:
    from stereo_rcnn.cli import main

    for name, data in (("l.png", scene["left_png"]), ("r.png", scene["right_png"]), ("bad.png", b"nope")):
        (tmp_path / name).write_bytes(data)
    (tmp_path / "c.txt").write_text(scene["calib"])
    out = tmp_path / "out.json"
    assert main(["detect", "--left", str(tmp_path / "l.png"), "--right", str(tmp_path / "r.png"), "--calib",
                 str(tmp_path / "c.txt"), "--url", server_url, "-o", str(out)]) == 0
    assert len(json.loads(out.read_text())["objects"]) == 2
    assert main(["detect", "--left", str(tmp_path / "bad.png"), "--right", str(tmp_path / "r.png"), "--calib",
                 str(tmp_path / "c.txt"), "--url", server_url]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "400 invalid_image" in err[0] and "Traceback" not in err[0]
    assert main(["detect", "--left", str(tmp_path / "l.png"), "--right", str(tmp_path / "r.png"), "--calib",
                 str(tmp_path / "c.txt"), "--url", server_url, "--retries", "-1"]) == 2
    assert "retries must be >= 0" in capsys.readouterr().err
