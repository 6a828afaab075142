"""/healthz, /readyz (503 until loaded), /v1/model, /metrics, /docs; settings; the ORT session."""

from __future__ import annotations

import threading

import pytest
from tests.support.service import app_client, detect_files, wait_ready
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from service.app import create_app, create_app_from_env, load_detector
from service.inference.backends.base import ModelError
from service.inference.backends.onnxruntime import session_options
from service.inference.detector import Detector
from service.settings import ServiceSettings, get_settings


def _samples(text: str) -> dict:
    out = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def test_readyz_is_503_until_the_model_is_loaded(contract_model) -> None:
    release = threading.Event()

    def slow_factory(settings: ServiceSettings) -> Detector:
        assert release.wait(30)
        return load_detector(settings)

    app = create_app(ServiceSettings(model=contract_model), detector_factory=slow_factory)
    with TestClient(app) as c:
        assert c.get("/healthz").json() == {"status": "ok"}
        resp = c.get("/readyz")
        assert resp.status_code == 503 and resp.json()["error"]["code"] == "model_not_ready"
        assert "retry-after" in resp.headers
        assert c.post("/detect", files=detect_files(b"x", b"y", "c")).status_code == 503
        assert c.get("/v1/model").status_code == 503
        release.set()
        wait_ready(c)
        assert c.get("/readyz").json() == {"status": "ready", "model": "contract"}


def test_a_failed_load_is_reported_and_the_process_keeps_answering(tmp_path) -> None:
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not an onnx file")
    with TestClient(create_app(ServiceSettings(model=bad))) as c:
        for _ in range(500):
            resp = c.get("/readyz")
            if resp.json()["error"]["code"] == "model_load_failed":
                break
        assert resp.status_code == 503 and resp.json()["error"]["code"] == "model_load_failed"
        message = resp.json()["error"]["message"]
        # no server path or library message on an unauthenticated endpoint (they go to the log)
        assert "bad.onnx" not in message and str(tmp_path) not in message and "ONNXRuntime" not in message
        assert c.get("/healthz").status_code == 200


def test_model_document(client, contract_model) -> None:
    doc = client.get("/v1/model").json()
    assert doc["name"] == "contract" and doc["preset"] == "contract" and doc["classes"] == ["Car"]
    assert doc["input_policy"]["scale"] == 0.5 and doc["input_policy"]["pad_multiple"] == 32
    assert doc["dimension_priors"] == {"Car": [1.5, 1.6, 3.9]}
    assert doc["size_bytes"] == contract_model.stat().st_size and len(doc["sha256"]) == 64


def test_openapi_and_docs(client) -> None:
    assert client.get("/docs").status_code == 200
    spec = client.get("/openapi.json").json()
    assert "/detect" in spec["paths"] and "/readyz" in spec["paths"] and "/metrics" in spec["paths"]
    props = spec["components"]["schemas"]["DetectedObject"]["properties"]
    assert "class" in props and "corners" in props


def test_metrics_count_requests_stages_and_model(contract_model, scene) -> None:
    with app_client(contract_model) as c:
        files = detect_files(scene["left_png"], scene["right_png"], scene["calib"])
        assert c.post("/detect", files=files).status_code == 200
        assert c.post("/detect", files=detect_files(b"", scene["right_png"], scene["calib"])).status_code == 400
        assert c.get("/nowhere").status_code == 404
        resp = c.get("/metrics")
        assert resp.status_code == 200 and resp.headers["content-type"].startswith("text/plain")
        s = _samples(resp.text)
    req = "stereo_rcnn_requests_total"
    assert s[(req, (("method", "POST"), ("route", "/detect"), ("status", "200")))] == 1
    assert s[(req, (("method", "POST"), ("route", "/detect"), ("status", "400")))] == 1
    assert s[(req, (("method", "GET"), ("route", "unmatched"), ("status", "404")))] == 1
    for stage in ("decode", "preprocess", "network", "estimate", "align", "total"):
        assert s[("stereo_rcnn_stage_duration_seconds_count", (("stage", stage),))] == 1
    assert s[("stereo_rcnn_objects_detected_total", ())] == 2
    assert s[("stereo_rcnn_requests_in_flight", ())] == 1  # the /metrics request itself
    assert s[("stereo_rcnn_model_loaded", ())] == 1
    info = [k for k in s if k[0] == "stereo_rcnn_model_info"]
    assert info and dict(info[0][1])["name"] == "contract" and dict(info[0][1])["preset"] == "contract"


def test_each_app_has_its_own_registry(contract_model) -> None:
    with app_client(contract_model) as a, app_client(contract_model) as b:
        a.get("/healthz")
        a.get("/healthz")
        b.get("/healthz")
        key = ("stereo_rcnn_requests_total", (("method", "GET"), ("route", "/healthz"), ("status", "200")))
        assert _samples(a.get("/metrics").text)[key] == 2
        assert _samples(b.get("/metrics").text)[key] == 1


def test_settings_from_environment(monkeypatch, contract_model) -> None:
    monkeypatch.setenv("STEREO_RCNN_MODEL", str(contract_model))
    monkeypatch.setenv("STEREO_RCNN_THREADS", "3")
    monkeypatch.setenv("STEREO_RCNN_MAX_CONCURRENT", "2")
    monkeypatch.setenv("STEREO_RCNN_MAX_UPLOAD_BYTES", "12345")
    monkeypatch.setenv("STEREO_RCNN_MAX_PIXELS", "999")
    get_settings.cache_clear()
    try:
        s = get_settings()
        assert (s.model, s.threads, s.max_concurrent, s.max_upload_bytes, s.max_pixels) == \
            (contract_model, 3, 2, 12345, 999)
        assert get_settings() is s  # cached
        app = create_app_from_env()
        assert app.state.settings.max_upload_bytes == 12345
        # round trip used by `serve --workers N`
        assert ServiceSettings(**{k: v for k, v in s.model_dump().items()}) == s
    finally:
        get_settings.cache_clear()


def test_settings_validation(monkeypatch) -> None:
    monkeypatch.setenv("STEREO_RCNN_THREADS", "0")
    with pytest.raises(ValueError):
        ServiceSettings()


def test_default_model_is_the_packaged_path(monkeypatch) -> None:
    from pathlib import Path

    import service

    monkeypatch.delenv("STEREO_RCNN_MODEL", raising=False)
    assert ServiceSettings().model == Path(service.__file__).resolve().parent / "models" / "default.onnx"


def test_session_options_disable_spinning() -> None:
    so = session_options(3, 1)
    assert so.intra_op_num_threads == 3 and so.inter_op_num_threads == 1
    assert so.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert so.get_session_config_entry("session.inter_op.allow_spinning") == "0"


def test_detector_rejects_models_off_contract(tmp_path, contract_model) -> None:
    import onnx

    with pytest.raises(ModelError, match="not found"):
        Detector(tmp_path / "missing.onnx")
    model = onnx.load(str(contract_model))
    del model.metadata_props[:]
    path = tmp_path / "nometa.onnx"
    onnx.save(model, str(path))
    with pytest.raises(ModelError, match="classes"):
        Detector(path)
    model = onnx.load(str(contract_model))
    model.graph.output[0].name = "renamed"
    model.graph.node[-len(model.graph.output)].output[0] = "renamed"
    path = tmp_path / "renamed.onnx"
    onnx.save(model, str(path))
    with pytest.raises(ModelError, match="outputs lack"):
        Detector(path)
