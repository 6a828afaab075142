"""Hostile inputs and operations: the structure walk and the decoders' own limits, decode work,
calibration caps and rules, memory budget, slow uploads, gone clients, metric labels, request ids."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import os
import socket
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import anyio
import cv2
import httpx
import numpy as np
import pytest
from tests.support import REPO
from tests.support.service import app_client, detect_files, encode_jpeg, encode_png, live_server, wait_ready

from service.app import create_app
from service.request.calibration import read_calib_bytes
from service.inference.detector import Detector
from service.errors import ServiceError
from service.request.images import ImageHeader, decode_bytes, read_header
from service.request.limits import InferenceLimiter
from service.request.middleware import method_label
from service.settings import ServiceSettings, oversubscription

ROOT = REPO


def _post(client, scene, *, left=None, right=None, calib="scene", data=None, params=None):
    calib = scene["calib"] if calib == "scene" else calib
    files = detect_files(scene["left_png"] if left is None else left,
                         scene["right_png"] if right is None else right, calib)
    return client.post("/detect", files=files, data=data or {}, params=params or {})


def _error(resp, status: int, field: str | None = "any") -> dict:
    assert resp.status_code == status, resp.text
    err = resp.json()["error"]
    if field != "any":
        assert err["field"] == field, err
    return err


def _segment(marker: int, payload: bytes) -> bytes:
    return bytes([0xFF, marker]) + struct.pack(">H", len(payload) + 2) + payload


def _sof(width: int, height: int) -> bytes:
    return _segment(0xC0, struct.pack(">BHHB", 8, height, width, 3) + b"\x01\x22\x00\x02\x11\x01\x03\x11\x01")


def _scans(jpeg: bytes) -> list[int]:
    return [i for i in range(len(jpeg) - 1) if jpeg[i] == 0xFF and jpeg[i + 1] == 0xDA]


# --- images: the structure walk ---------------------------------------------------------------

def test_a_second_frame_header_is_refused(client, scene) -> None:
    """A frame header hidden after the first (before or after the scan): refused, not decoded."""
    jpeg = encode_jpeg(scene["left"])
    first_scan = _scans(jpeg)[0]
    for at in (2, first_scan):  # right after SOI (ahead of the real one) or before the scan
        bad = jpeg[:at] + _sof(16000, 8000) + jpeg[at:]
        err = _error(_post(client, scene, left=bad, right=encode_jpeg(scene["right"])), 400, "left")
        assert "frame header" in err["message"]
    # a frame header inside an APP segment's payload is data, not a marker: the walk and libjpeg agree
    hidden = jpeg[:2] + _segment(0xE1, _sof(16000, 8000)) + jpeg[2:]
    assert read_header(hidden, "left").width == scene["left"].shape[1]


@pytest.mark.parametrize("code", [0x00, 0xC8, 0xF0, 0x02])
def test_a_segment_the_decoder_would_not_skip_is_refused(client, scene, code) -> None:
    """FF00 outside a scan is a stuffed byte to libjpeg, which scans on and would find a frame header
    hidden in the "segment" a length-trusting walk skips; reserved codes are refused the same way."""
    jpeg = encode_jpeg(scene["left"])
    bad = jpeg[:2] + _segment(code, _sof(16000, 8000) + b"\x00" * 8) + jpeg[2:]
    err = _error(_post(client, scene, left=bad, right=encode_jpeg(scene["right"])), 400, "left")
    assert "unexpected marker" in err["message"]


def test_multi_image_and_hierarchical_jpeg_and_animated_png_are_refused(client, scene) -> None:
    jpeg = encode_jpeg(scene["left"])
    right = encode_jpeg(scene["right"])
    mpo = jpeg + jpeg  # a second image after EOI, as in multi-picture (MPO) files
    assert "second image" in _error(_post(client, scene, left=mpo, right=right), 400, "left")["message"]
    dhp = jpeg[:2] + _segment(0xDE, b"\x08" + b"\x00" * 8) + jpeg[2:]
    assert "hierarchical" in _error(_post(client, scene, left=dhp, right=right), 400, "left")["message"]
    png = scene["left_png"]
    actl = struct.pack(">I", 8) + b"acTL" + struct.pack(">II", 2, 0)
    apng = png[:33] + actl + struct.pack(">I", zlib.crc32(actl[4:])) + png[33:]
    assert "animated" in _error(_post(client, scene, left=apng), 400, "left")["message"]
    no_eoi = jpeg[:-2]
    _error(_post(client, scene, left=no_eoi, right=right), 400, "left")
    assert client.get("/healthz").status_code == 200


def _many_scans(jpeg: bytes, extra: int) -> bytes:
    """A progressive JPEG with its last scan repeated ``extra`` times (libjpeg decodes it all)."""
    last = _scans(jpeg)[-1]
    return jpeg[:-2] + jpeg[last:-2] * extra + b"\xff\xd9"


def test_jpeg_scan_count_and_scan_work_are_bounded(contract_model, scene) -> None:
    prog = cv2.imencode(".jpg", scene["left"][:, :, ::-1].copy(), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    prog_r = cv2.imencode(".jpg", scene["right"][:, :, ::-1].copy(), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    n = read_header(prog, "left").scans
    assert n > 1
    with app_client(contract_model, max_jpeg_scans=n + 5) as c:
        assert _post(c, scene, left=_many_scans(prog, 5), right=prog_r).status_code == 200
        err = _error(_post(c, scene, left=_many_scans(prog, 6), right=prog_r), 413, "left")
        assert "scans" in err["message"]
    pixels = scene["left"].shape[0] * scene["left"].shape[1]
    with app_client(contract_model, max_scan_pixels=pixels * (n + 1)) as c:  # work = scans x pixels
        assert _post(c, scene, left=_many_scans(prog, 1), right=prog_r).status_code == 200
        err = _error(_post(c, scene, left=_many_scans(prog, 2), right=prog_r), 413, "left")
        assert "decode work" in err["message"]


def test_the_decoder_itself_refuses_pixels_over_the_limit(tmp_path) -> None:
    """Whatever the walk says: in a process where the service set the limits before cv2 loaded,
    libjpeg's and libpng's own headers are checked against them before any pixel is allocated."""
    big = np.zeros((300, 400, 3), np.uint8)
    (tmp_path / "big.jpg").write_bytes(cv2.imencode(".jpg", big)[1].tobytes())
    (tmp_path / "big.png").write_bytes(cv2.imencode(".png", big)[1].tobytes())
    code = f"""
import sys
import service  # sets OPENCV_IO_MAX_IMAGE_* before cv2 is imported
from service.request import decoder_env
from service.errors import ServiceError
from service.request.images import ImageHeader, decode_rgb8
assert decoder_env.applied_limits() == (50000, 1000), decoder_env.applied_limits()
for name, fmt in (("big.jpg", "jpeg"), ("big.png", "png")):
    data = open(r"{tmp_path}/" + name, "rb").read()
    lie = ImageHeader(fmt, 100, 100, 8, 3)  # a walk fooled into a small size
    try:
        decode_rgb8(data, lie, "left")
    except ServiceError as exc:
        print(name, exc.status, exc.message)
    else:
        print(name, "decoded")
"""
    env = {**os.environ, "STEREO_RCNN_MAX_PIXELS": "50000", "STEREO_RCNN_MAX_SIDE": "1000",
           "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    for k in ("OPENCV_IO_MAX_IMAGE_PIXELS", "OPENCV_IO_MAX_IMAGE_WIDTH", "OPENCV_IO_MAX_IMAGE_HEIGHT"):
        env.pop(k, None)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert lines == [l for l in lines if " 413 " in l] and len(lines) == 2, out.stdout


def test_decode_budget_counts_bit_depth_and_channels() -> None:
    h8 = ImageHeader("png", 100, 50, 8, 3)
    h16 = ImageHeader("png", 100, 50, 16, 3)
    ga = ImageHeader("png", 100, 50, 8, 2)  # gray + alpha decodes as BGRA
    assert decode_bytes(h16) > 2 * decode_bytes(h8) - 100 * 50 * 3
    assert decode_bytes(ga) == 100 * 50 * 4 + 100 * 50 * 3


def test_memory_budget_is_a_413_before_decoding(contract_model, scene) -> None:
    with app_client(contract_model, max_request_bytes=64 * 2**20) as c:
        assert _post(c, scene).status_code == 200
    with app_client(contract_model, max_request_bytes=4 * 2**20) as c:
        err = _error(_post(c, scene), 413)
        assert "memory budget" in err["message"]
        sixteen = encode_png(scene["left"].astype(np.uint16) * 257)
        assert _error(_post(c, scene, left=sixteen, right=sixteen), 413)


# --- calibration --------------------------------------------------------------------------------

def _p(fx=721.5377, cx=320.0, cy=92.0, tx=0.0, tz=0.0, fy=None):
    fy = fx if fy is None else fy
    return [fx, 0, cx, tx, 0, fy, cy, 0, 0, 0, 1, tz]


def _calib(p2, p3) -> str:
    row = lambda v: " ".join(repr(float(x)) for x in v)  # noqa: E731
    return f"P2: {row(p2)}\nP3: {row(p3)}\n"


@pytest.mark.parametrize("p2, p3, quantity", [
    (_p(tx=1e308), _p(tx=-1e308), "baseline"),              # overflowing baseline
    (_p(), _p(tx=-721.5377 * 1e297), "baseline"),           # a 1e297 m baseline
    (_p(fx=1e308), _p(fx=1e308, tx=-1e308 * 0.5), "fx"),    # absurd focal length
    (_p(cx=1e12), _p(cx=1e12, tx=-390.0), "cx"),            # principal point far outside
    (_p(cx=-1e6), _p(cx=-1e6, tx=-390.0), "cx"),
    (_p(tz=5.0), _p(tz=5.0, tx=-390.0), "tz"),
    (_p(), _p(tx=390.0 * 0 - 721.5377 * 12), "baseline"),   # 12 m: over the 10 m cap
])
def test_absurd_calib_file_is_a_422(client, scene, p2, p3, quantity) -> None:
    err = _error(_post(client, scene, calib=_calib(p2, p3)), 422, "calib")
    assert quantity in err["message"] and err["code"] == "invalid_calibration"


@pytest.mark.parametrize("fields, bad", [
    ({"fx": "1e308"}, "fx"), ({"cx": "1e12"}, "cx"), ({"cx": "-1e6"}, "cx"), ({"cy": "5000"}, "cy"),
    ({"baseline": "1e297"}, "baseline"), ({"baseline": "11"}, "baseline"), ({"fy": "1"}, "fy"),
])
def test_absurd_intrinsics_fields_are_a_422_naming_the_field(client, scene, fields, bad) -> None:
    camera = {"fx": "721.5", "fy": "721.5", "cx": "320", "cy": "92", "baseline": "0.54"}
    assert _post(client, scene, calib=None, data=camera).status_code == 200
    err = _error(_post(client, scene, calib=None, data={**camera, **fields}), 422, bad)
    assert err["code"] == "invalid_calibration"


def test_calib_with_bom_blank_lines_and_crlf_is_accepted(client, scene) -> None:
    text = "\ufeff" + "\r\n\r\n".join(scene["calib"].splitlines()) + "\r\n\r\n"
    files = detect_files(scene["left_png"], scene["right_png"])
    files["calib"] = ("calib.txt", text.encode("utf-8"), "text/plain")
    assert client.post("/detect", files=files).status_code == 200
    assert _post(client, scene, calib=None, data={"calib": text}).status_code == 200


def test_calib_size_and_line_caps(client, scene) -> None:
    """A multi-MB calib file is a 413 read only up to the cap (and parsed off the event loop)."""
    huge = scene["calib"] + ("# " + "x" * 70 + "\n") * 40_000  # ~3 MB
    files = detect_files(scene["left_png"], scene["right_png"])
    files["calib"] = ("calib.txt", huge.encode(), "text/plain")
    t0 = time.perf_counter()
    err = _error(client.post("/detect", files=files), 413, "calib")
    assert "limit" in err["message"] and time.perf_counter() - t0 < 10
    many = scene["calib"] + "X: 1\n" * 100
    assert "lines" in _error(_post(client, scene, calib=many), 422, "calib")["message"]
    with pytest.raises(ServiceError) as e:
        read_calib_bytes(b"P2: " + b"1 " * 100, max_bytes=10_000, max_lines=10)
    assert e.value.status == 422 and "values" in e.value.message
    assert client.get("/healthz").status_code == 200


# --- results --------------------------------------------------------------------------------------

def test_a_non_finite_keypoint_is_null_in_a_valid_response(contract_model, scene) -> None:
    class NanBoundary(Detector):
        def run_network(self, left_in, right_in):
            dets = super().run_network(left_in, right_in)
            u = np.array(dets.boundary_u, dtype=np.float32, copy=True)
            u[:, 1] = np.nan  # the right boundary keypoint is not needed by the estimator
            return dataclasses.replace(dets, boundary_u=u)

    with app_client(contract_model, detector_factory=lambda s: NanBoundary(s.model, intra_op_threads=1)) as c:
        resp = _post(c, scene)
        assert resp.status_code == 200, resp.text
        objects = resp.json()["objects"]
        assert objects and all(o["keypoints"]["boundary_u"][1] is None for o in objects)
        schema = c.get("/openapi.json").json()["components"]["schemas"]["Keypoints"]
        assert any(t.get("type") == "null" for t in schema["properties"]["boundary_u"]["items"]["anyOf"])


# --- operations -----------------------------------------------------------------------------------

def test_made_up_methods_share_one_metric_label(client) -> None:
    for i in range(30):
        client.request(f"X{i}", "/healthz")
    text = client.get("/metrics").text
    assert 'method="other"' in text and 'method="X1"' not in text
    assert method_label("GET") == "GET" and method_label("get") == "other"
    assert "/" not in text.split('file="')[1].split('"')[0]  # the model file's name, not its server path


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


def test_a_client_gone_before_its_slot_skips_the_work() -> None:
    calls = []

    async def go():
        lim = InferenceLimiter(max_concurrent=1, max_queue=2, retry_after_s=1)

        async def gone() -> bool:
            return True

        async with lim.admit():
            with pytest.raises(ServiceError) as e:
                await lim.run(calls.append, 1, client_gone=gone)
        return lim, e.value

    lim, err = asyncio.run(go())
    assert err.status == 499 and calls == [] and (lim.admitted, lim.running) == (0, 0)


def test_limiter_counts_come_back_down_after_cancelled_requests() -> None:
    """Requests cancelled while running or queued (client gone, server shutdown) give back their
    place and slot: the counts and the gauges return to zero, and the next request runs at once."""
    from service.telemetry import ServiceMetrics

    metrics = ServiceMetrics()

    async def go():
        lim = InferenceLimiter(max_concurrent=1, max_queue=3, retry_after_s=1, metrics=metrics)
        started = anyio.Event()

        def slow(x):
            time.sleep(0.2)
            return x

        async def one(i):
            async with lim.admit():
                if i == 0:
                    started.set()
                return await lim.run(slow, i)

        async with anyio.create_task_group() as tg:
            for i in range(4):
                tg.start_soon(one, i)
            await started.wait()
            await anyio.sleep(0.05)
            assert (lim.admitted, lim.running) == (4, 1)
            tg.cancel_scope.cancel()
        counts = (lim.admitted, lim.running)
        return counts, await lim.run(lambda: "next")

    counts, after = asyncio.run(go())
    assert counts == (0, 0) and after == "next"
    text = metrics.render()[0].decode()
    assert "stereo_rcnn_inferences_running 0.0" in text and "stereo_rcnn_inferences_queued 0.0" in text


def test_readyz_turns_503_when_the_queue_is_stalled() -> None:
    lim = InferenceLimiter(max_concurrent=1, max_queue=1, retry_after_s=1, stall_s=5)
    lim.try_admit()
    lim.try_admit()
    now = time.monotonic()
    assert not lim.stalled(now) and lim.stalled(now + 6)
    lim.release()
    assert not lim.stalled(now + 60)


def _read_http_response(sock: socket.socket) -> bytes:
    """Head and body of one HTTP/1.1 answer: the body may arrive in a later segment than the head."""
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(4096)
        if not chunk:
            return data
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    length = next((int(line.split(b":", 1)[1]) for line in head.split(b"\r\n")
                   if line.lower().startswith(b"content-length:")), 0)
    while len(body) < length:
        chunk = sock.recv(4096)
        if not chunk:
            break
        body += chunk
    return head + b"\r\n\r\n" + body


def test_stalled_uploads_get_408_and_free_their_places(contract_model, scene) -> None:
    """Uploads that announce 30 MB and stop: 408 after the grace period; a valid request then runs."""
    app = create_app(ServiceSettings(model=contract_model, max_concurrent=1, max_queue=1,
                                     min_upload_rate=100_000, upload_grace_s=4.0, stall_s=60))
    files = detect_files(scene["left_png"], scene["right_png"], scene["calib"])
    with live_server(app) as url:
        with httpx.Client(base_url=url, timeout=30) as c:
            wait_ready(c)
        port = int(url.rsplit(":", 1)[1])
        socks = []
        for _ in range(2):  # both admission places
            s = socket.create_connection(("127.0.0.1", port), timeout=10)
            s.sendall(b"POST /detect HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=b\r\n"
                      b"Content-Length: 30000000\r\n\r\n--b\r\n")
            socks.append(s)
        time.sleep(0.3)
        with httpx.Client(base_url=url, timeout=30) as c:
            assert c.post("/detect", files=files).status_code == 503  # places held while uploading
            t0 = time.monotonic()
            answers = [_read_http_response(s) for s in socks]
            waited = time.monotonic() - t0
            assert all(a.startswith(b"HTTP/1.1 408") for a in answers), answers
            assert b"request_timeout" in answers[0] and waited < 15
            assert c.post("/detect", files=files).status_code == 200
            assert app.state.limiter.admitted == 0
        for s in socks:
            s.close()


def test_oversubscription_is_reported() -> None:
    ok = ServiceSettings(workers=1, threads=2, max_concurrent=1)
    assert oversubscription(ok, cores=2) is None
    too_many = ServiceSettings(workers=2, threads=2, max_concurrent=2)
    assert "8 threads on 2 cores" in oversubscription(too_many, cores=2)


def test_form_part_counts_are_capped(client, scene) -> None:
    files = detect_files(scene["left_png"], scene["right_png"], scene["calib"])
    extra = [(f"x{i}", (None, "1")) for i in range(40)]
    resp = client.post("/detect", files=list(files.items()) + extra)
    err = _error(resp, 400)
    assert "fields" in err["message"].lower()


def test_access_log_line_cannot_be_split_by_the_url(contract_model, capfd) -> None:
    with app_client(contract_model) as c:
        c.get("/nothing%0Ainjected")
    err = capfd.readouterr().err
    line = next(l for l in err.splitlines() if "service.access" in l and "nothing" in l)
    assert "%0A" in line and not any(l.startswith("injected") for l in err.splitlines())


def test_strict_threads_refuses_to_start(capsys) -> None:
    from stereo_rcnn.cli import main

    rc = main(["serve", "--workers", "64", "--threads", "8", "--max-concurrent", "4", "--strict-threads"])
    assert rc == 2 and "cores" in capsys.readouterr().err


def test_a_trickling_upload_is_cut_at_the_total_deadline() -> None:
    """Fast enough for the rate rule, but the body is not complete within max_upload_s: 408."""
    from service.request.middleware import BodyLimitMiddleware

    async def inner(scope, receive, send):
        while (await receive()).get("more_body"):
            pass
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})

    async def trickle():
        await anyio.sleep(0.05)
        return {"type": "http.request", "body": b"x" * 10_000, "more_body": True}

    sent = []

    async def send(message):
        sent.append(message)

    mw = BodyLimitMiddleware(inner, max_bytes=10**9, min_rate=1000, grace_s=0.2, max_upload_s=0.5)
    t0 = time.monotonic()
    asyncio.run(mw({"type": "http", "method": "POST", "path": "/detect", "headers": []}, trickle, send))
    assert sent[0]["status"] == 408 and 0.4 < time.monotonic() - t0 < 3
    assert json.loads(sent[1]["body"])["error"]["code"] == "request_timeout"
