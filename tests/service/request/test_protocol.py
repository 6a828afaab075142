"""HTTP-level abuse of /detect and the other routes: wrong content types, broken multipart, missing
parts, bad query values, unknown routes and methods, internal failures (a JSON 500 without
details), request ids, and log and metric lines that a request cannot forge."""

from __future__ import annotations

import json

import pytest
from tests.support.error_responses import assert_error, assert_still_healthy, post_detect
from tests.support.service import app_client, detect_files

from service.request.middleware import method_label


# --- the request: content types, multipart, fields, query -------------------------------------

def test_wrong_request_content_type(client, scene) -> None:
    assert_error(client.post("/detect", json={"left": "x"}), 415, "unsupported_media_type")
    assert_error(client.post("/detect", content=scene["left_png"], headers={"content-type": "image/png"}),
                  415, "unsupported_media_type")
    assert_error(client.post("/detect", data={"fx": "1"}), 415, "unsupported_media_type")


def test_wrong_part_content_type(client, scene) -> None:
    resp = post_detect(client, scene, left_type="text/plain")
    assert_error(resp, 415, "unsupported_media_type", "left")


def test_malformed_multipart_body(client, scene) -> None:
    no_boundary = client.post("/detect", content=b"--x\r\n\r\n", headers={"content-type": "multipart/form-data"})
    assert_error(no_boundary, 400)
    garbage = client.post("/detect", content=b"\x00\x01garbage without any part",
                          headers={"content-type": "multipart/form-data; boundary=abc"})
    assert garbage.status_code in (400, 422)
    assert_error(garbage, garbage.status_code)
    assert_still_healthy(client, scene)


def test_form_part_counts_are_capped(client, scene) -> None:
    files = detect_files(scene["left_png"], scene["right_png"], scene["calib"])
    extra = [(f"x{i}", (None, "1")) for i in range(40)]
    resp = client.post("/detect", files=list(files.items()) + extra)
    err = assert_error(resp, 400)
    assert "fields" in err["message"].lower()


@pytest.mark.parametrize("missing", ["left", "right"])
def test_missing_image_field(client, scene, missing) -> None:
    files = detect_files(scene["left_png"], scene["right_png"], scene["calib"])
    del files[missing]
    assert_error(client.post("/detect", files=files), 422, "missing_field", missing)


@pytest.mark.parametrize("params, field", [
    ({"score_threshold": "2"}, "score_threshold"), ({"score_threshold": "abc"}, "score_threshold"),
    ({"score_threshold": "nan"}, "score_threshold"), ({"format": "xml"}, "format"), ({"align": "maybe"}, "align"),
    ({"min_score_3d": "-0.1"}, "min_score_3d"), ({"min_score_3d": "1.5"}, "min_score_3d"),
    ({"min_score_3d": "NaN"}, "min_score_3d"), ({"min_score_3d": "0.3x"}, "min_score_3d"),
    ({"min_score_3d": "inf"}, "min_score_3d"),
])
def test_bad_query(client, scene, params, field) -> None:
    assert_error(post_detect(client, scene, params=params), 422, "invalid_field", field)


def test_unknown_route_and_method(client) -> None:
    assert_error(client.get("/nope"), 404, "not_found", None)
    assert_error(client.get("/detect"), 405, "method_not_allowed", None)


# --- failures, request ids, log and metric lines ----------------------------------------------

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
        resp = post_detect(c, scene)
        assert_error(resp, 500, "internal_error", None)
        assert "secret" not in resp.text and "Traceback" not in resp.text
        c.app.dependency_overrides.clear()
        assert post_detect(c, scene).status_code == 200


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
            assert_error(resp, 500, "internal_error", None)
            assert "secret" not in resp.text
        assert c.get("/healthz").status_code == 200


def test_request_id_is_taken_or_made_echoed_and_logged(contract_model, scene, capfd) -> None:
    with app_client(contract_model, log_format="json") as c:
        given = c.get("/healthz", headers={"X-Request-ID": "abc-123"})
        made = c.get("/healthz")
        evil = c.get("/healthz", headers={"X-Request-ID": "x" * 300})
    assert given.headers["x-request-id"] == "abc-123"
    assert len(made.headers["x-request-id"]) == 32 and len(evil.headers["x-request-id"]) == 32
    lines = [json.loads(l) for l in capfd.readouterr().err.splitlines() if l.startswith("{")]
    access = [l for l in lines if l["logger"] == "service.access"]
    assert any(l["request_id"] == "abc-123" and l["http"]["status"] == 200 for l in access)
    assert any(l["logger"] == "service" and "loaded" in l["message"] for l in lines)  # INFO lines kept


def test_access_log_line_cannot_be_split_by_the_url(contract_model, capfd) -> None:
    with app_client(contract_model) as c:
        c.get("/nothing%0Ainjected")
    err = capfd.readouterr().err
    line = next(l for l in err.splitlines() if "service.access" in l and "nothing" in l)
    assert "%0A" in line and not any(l.startswith("injected") for l in err.splitlines())


def test_made_up_methods_share_one_metric_label(client) -> None:
    for i in range(30):
        client.request(f"X{i}", "/healthz")
    text = client.get("/metrics").text
    assert 'method="other"' in text and 'method="X1"' not in text
    assert method_label("GET") == "GET" and method_label("get") == "other"
    assert "/" not in text.split('file="')[1].split('"')[0]  # the model file's name, not its server path
