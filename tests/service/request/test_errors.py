"""Every bad input gets the section-5 error JSON with the right status, and the server stays healthy."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
from tests.support.service import app_client, detect_files, encode_jpeg, encode_png

from geometry.calib import KITTI_P2, KITTI_P3


def _assert_error(resp, status: int, code: str | None = None, field: str | None = "any") -> dict:
    assert resp.status_code == status, resp.text
    assert resp.headers["content-type"].startswith("application/json")
    body = resp.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message", "field"}
    assert isinstance(body["error"]["message"], str) and body["error"]["message"]
    if code is not None:
        assert body["error"]["code"] == code
    if field != "any":
        assert body["error"]["field"] == field
    return body["error"]


def _post(client, scene, *, left=None, right=None, calib="scene", params=None, data=None, **types):
    calib = scene["calib"] if calib == "scene" else calib
    files = detect_files(scene["left_png"] if left is None else left,
                         scene["right_png"] if right is None else right, calib, **types)
    return client.post("/detect", files=files, params=params or {}, data=data or {})


def _still_healthy(client, scene) -> None:
    assert client.get("/healthz").status_code == 200
    assert client.get("/readyz").status_code == 200
    resp = _post(client, scene)
    assert resp.status_code == 200 and len(resp.json()["objects"]) == 2


def _png_with_size(width: int, height: int) -> bytes:
    """A valid-looking PNG whose IHDR claims width x height but whose data is one tiny row."""
    def chunk(kind: bytes, payload: bytes) -> bytes:
        return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 16))
            + chunk(b"IEND", b""))


def _jpeg_with_size(jpeg: bytes, width: int, height: int) -> bytes:
    """Rewrite the SOF0 frame size of a real JPEG."""
    i = jpeg.index(b"\xff\xc0")
    return jpeg[:i + 5] + struct.pack(">HH", height, width) + jpeg[i + 9:]


def test_not_an_image(client, scene) -> None:
    _assert_error(_post(client, scene, left=b"this is not an image at all"), 400, "invalid_image", "left")
    _still_healthy(client, scene)


def test_truncated_png(client, scene) -> None:
    data = scene["right_png"]
    _assert_error(_post(client, scene, right=data[: len(data) // 2]), 400, "invalid_image", "right")
    _still_healthy(client, scene)


def test_truncated_jpeg(client, scene) -> None:
    data = encode_jpeg(scene["left"])
    _assert_error(_post(client, scene, left=data[: len(data) // 2], right=encode_jpeg(scene["right"])),
                  400, "invalid_image", "left")


def test_png_signature_only(client, scene) -> None:
    _assert_error(_post(client, scene, left=b"\x89PNG\r\n\x1a\n"), 400, "invalid_image", "left")


def test_empty_file(client, scene) -> None:
    _assert_error(_post(client, scene, left=b""), 400, "empty_file", "left")
    _still_healthy(client, scene)


def test_left_and_right_of_different_sizes(client, scene) -> None:
    smaller = encode_png(scene["right"][:-8, :-16])
    _assert_error(_post(client, scene, right=smaller), 422, "size_mismatch", "right")
    _still_healthy(client, scene)


def test_pixel_limit_from_png_header_before_decoding(client, scene) -> None:
    """A 60000 x 60000 PNG of a few dozen bytes (a decompression bomb) is refused from its IHDR."""
    bomb = _png_with_size(2000, 1500)  # 3e6 px > the fixture's 4e5 limit, side under the 2048 limit
    assert len(bomb) < 200
    err = _assert_error(_post(client, scene, left=bomb, right=bomb), 413, "payload_too_large", "left")
    assert "pixels" in err["message"]
    err = _assert_error(_post(client, scene, left=_png_with_size(60000, 10)), 413, "payload_too_large", "left")
    assert "side" in err["message"]
    _still_healthy(client, scene)


def test_pixel_limit_from_jpeg_header(client, scene) -> None:
    big = _jpeg_with_size(encode_jpeg(scene["left"]), 1000, 1000)
    _assert_error(_post(client, scene, left=encode_jpeg(scene["left"]), right=big), 413, "payload_too_large",
                  "right")


def test_real_image_over_pixel_limit(contract_model, scene) -> None:
    with app_client(contract_model, max_pixels=100_000) as c:  # the scene has 143360 px
        _assert_error(_post(c, scene), 413, "payload_too_large", "left")


def test_body_over_byte_limit(contract_model, scene) -> None:
    with app_client(contract_model, max_upload_bytes=50_000) as c:
        big = encode_png(np.random.default_rng(0).integers(0, 255, (224, 640, 3), dtype=np.uint8))
        assert len(big) > 50_000
        _assert_error(_post(c, scene, left=big), 413, "payload_too_large", None)
        assert c.get("/healthz").status_code == 200


@pytest.mark.parametrize("calib, fragment", [
    ("P2: 1 2 3\nP3: 1 2 3\n", "P2 needs 12 values"),
    ("just some text without a colon\n", "expected 'KEY: values'"),
    ("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n", "missing P2"),
    ("P2: " + " ".join(["nan"] * 12) + "\nP3: " + " ".join(["1"] * 12) + "\n", "non-finite"),
])
def test_malformed_calibration(client, scene, calib, fragment) -> None:
    err = _assert_error(_post(client, scene, calib=calib), 422, "invalid_calibration", "calib")
    assert fragment in err["message"]


def test_non_rectified_calibration(client, scene) -> None:
    p3 = KITTI_P3.copy()
    p3[1, 1] *= 1.01  # fy differs: not a rectified pair
    text = "P2: " + " ".join(map(str, KITTI_P2.ravel())) + "\nP3: " + " ".join(map(str, p3.ravel())) + "\n"
    err = _assert_error(_post(client, scene, calib=text), 422, "invalid_calibration", "calib")
    assert "rectified" in err["message"]
    right_left = "P2: " + " ".join(map(str, KITTI_P3.ravel())) + "\nP3: " + " ".join(map(str, KITTI_P2.ravel()))
    err = _assert_error(_post(client, scene, calib=right_left), 422, "invalid_calibration", "calib")
    assert "baseline" in err["message"]
    _still_healthy(client, scene)


def test_calibration_not_text(client, scene) -> None:
    files = detect_files(scene["left_png"], scene["right_png"])
    files["calib"] = ("calib.txt", b"\xff\xfe\x00\x81binary", "application/octet-stream")
    _assert_error(client.post("/detect", files=files), 422, "invalid_calibration", "calib")


@pytest.mark.parametrize("missing", ["left", "right"])
def test_missing_image_field(client, scene, missing) -> None:
    files = detect_files(scene["left_png"], scene["right_png"], scene["calib"])
    del files[missing]
    _assert_error(client.post("/detect", files=files), 422, "missing_field", missing)


def test_missing_calibration(client, scene) -> None:
    _assert_error(_post(client, scene, calib=None), 422, "missing_field", "calib")


def test_partial_intrinsics(client, scene) -> None:
    data = {"fx": 721.5, "fy": 721.5, "cx": 320.0, "cy": 92.0}
    _assert_error(_post(client, scene, calib=None, data=data), 422, "missing_field", "baseline")


def test_calib_and_intrinsics_together(client, scene) -> None:
    _assert_error(_post(client, scene, data={"fx": 700.0}), 422, "invalid_field", "fx")


@pytest.mark.parametrize("bad, field", [
    ({"fx": -721.5}, "fx"), ({"fy": 0.0}, "fy"), ({"baseline": -0.5}, "baseline"), ({"cx": -3.0}, "cx"),
    ({"fx": "nan"}, "fx"), ({"baseline": "inf"}, "baseline"),
])
def test_negative_or_nan_intrinsics(client, scene, bad, field) -> None:
    data = {"fx": 721.5, "fy": 721.5, "cx": 320.0, "cy": 92.0, "baseline": 0.54, **bad}
    _assert_error(_post(client, scene, calib=None, data=data), 422, "invalid_calibration", field)
    _still_healthy(client, scene)


def test_non_numeric_intrinsic(client, scene) -> None:
    data = {"fx": "seven hundred", "fy": 721.5, "cx": 320.0, "cy": 92.0, "baseline": 0.54}
    _assert_error(_post(client, scene, calib=None, data=data), 422, "invalid_field", "fx")


def test_wrong_request_content_type(client, scene) -> None:
    _assert_error(client.post("/detect", json={"left": "x"}), 415, "unsupported_media_type")
    _assert_error(client.post("/detect", content=scene["left_png"], headers={"content-type": "image/png"}),
                  415, "unsupported_media_type")
    _assert_error(client.post("/detect", data={"fx": "1"}), 415, "unsupported_media_type")


def test_wrong_part_content_type(client, scene) -> None:
    resp = _post(client, scene, left_type="text/plain")
    _assert_error(resp, 415, "unsupported_media_type", "left")


@pytest.mark.parametrize("params, field", [
    ({"score_threshold": "2"}, "score_threshold"), ({"score_threshold": "abc"}, "score_threshold"),
    ({"format": "xml"}, "format"), ({"align": "maybe"}, "align"),
])
def test_bad_query(client, scene, params, field) -> None:
    _assert_error(_post(client, scene, params=params), 422, "invalid_field", field)


def test_unknown_route_and_method(client) -> None:
    _assert_error(client.get("/nope"), 404, "not_found", None)
    _assert_error(client.get("/detect"), 405, "method_not_allowed", None)


def test_unexpected_failure_is_a_json_500_without_traceback(contract_model, scene) -> None:
    class Exploding:
        def __init__(self, real):
            self.info = real.info

        def detect(self, *a, **k):
            raise RuntimeError("secret internal detail /etc/passwd")

    from service.deps import get_detector

    with app_client(contract_model, raise_server_exceptions=False) as c:
        real = c.app.state.detector
        c.app.dependency_overrides[get_detector] = lambda: Exploding(real)
        resp = _post(c, scene)
        _assert_error(resp, 500, "internal_error", None)
        assert "secret" not in resp.text and "Traceback" not in resp.text
        c.app.dependency_overrides.clear()
        assert _post(c, scene).status_code == 200


def test_image_too_small_for_the_network(client, scene) -> None:
    """40 x 40 px at the model's 0.5 resize pads to 32 x 32: under the graph's minimum side."""
    tiny = encode_png(scene["left"][:40, :40])
    err = _assert_error(_post(client, scene, left=tiny, right=tiny), 422, "image_too_small", "left")
    assert "65" in err["message"]
    ok = encode_png(scene["left"][:130, :130])  # 65 px after the resize: accepted
    crop_camera = {"fx": "721.5", "fy": "721.5", "cx": "65", "cy": "65", "baseline": "0.54"}  # cx, cy inside
    assert _post(client, scene, left=ok, right=ok, calib=None, data=crop_camera).status_code == 200
    _still_healthy(client, scene)


def test_malformed_multipart_body(client, scene) -> None:
    no_boundary = client.post("/detect", content=b"--x\r\n\r\n", headers={"content-type": "multipart/form-data"})
    _assert_error(no_boundary, 400)
    garbage = client.post("/detect", content=b"\x00\x01garbage without any part",
                          headers={"content-type": "multipart/form-data; boundary=abc"})
    assert garbage.status_code in (400, 422)
    _assert_error(garbage, garbage.status_code)
    _still_healthy(client, scene)


def test_nan_score_threshold(client, scene) -> None:
    _assert_error(_post(client, scene, params={"score_threshold": "nan"}), 422, "invalid_field", "score_threshold")


def test_unexpected_failure_keeps_keep_alive_connections_usable(contract_model, scene) -> None:
    """Under a real server, a 500 must not reset the client's pooled connection."""
    import httpx
    from tests.support.service import live_server, wait_ready

    from service.app import create_app, load_detector
    from service.settings import ServiceSettings

    class Exploding:
        def __init__(self, real):
            self.real = real

        def __getattr__(self, name):
            return getattr(self.real, name)

        def detect(self, *a, **k):
            raise RuntimeError("secret internal detail")

    app = create_app(ServiceSettings(model=contract_model), detector_factory=lambda s: Exploding(load_detector(s)))
    files = detect_files(scene["left_png"], scene["right_png"], scene["calib"])
    with live_server(app) as url, httpx.Client(base_url=url, timeout=30) as c:
        wait_ready(c)
        for _ in range(3):  # same pooled connection each time
            resp = c.post("/detect", files=files)
            _assert_error(resp, 500, "internal_error", None)
            assert "secret" not in resp.text
        assert c.get("/healthz").status_code == 200
