"""The request line and headers, capped where uvicorn reads them (service.request.http_protocol): a
JSON 414 / 431 / 408 / 400 and a closed connection, the server healthy after."""

from __future__ import annotations

import json
import socket
import time

import httpx
import pytest
import uvicorn

from service.app import create_app
from service.request.http_protocol import GuardedHttpToolsProtocol, configure_protocol
from service.settings import ServiceSettings
from tests.support.service import free_port


@pytest.fixture(scope="module")
def server(contract_model):
    import threading

    settings = ServiceSettings(model=contract_model, header_timeout_s=1.0)
    configure_protocol(settings)
    port = free_port()
    srv = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning",
                                        http=GuardedHttpToolsProtocol))
    thread = threading.Thread(target=srv.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not srv.started:
        assert time.monotonic() < deadline and thread.is_alive(), "uvicorn did not start"
        time.sleep(0.02)
    yield ("127.0.0.1", port)
    srv.should_exit = True
    thread.join(timeout=30)
    configure_protocol(ServiceSettings(model=contract_model))


def _exchange(address, payload: bytes, pause_s: float = 0.0, timeout_s: float = 5.0) -> tuple[int, dict, float]:
    """Send ``payload`` (in two halves ``pause_s`` apart), read until the server closes: (status, JSON body, s)."""
    t0 = time.monotonic()
    with socket.create_connection(address, timeout=timeout_s) as sock:
        try:
            half = len(payload) // 2
            sock.sendall(payload[:half])
            if pause_s:
                time.sleep(pause_s)
            sock.sendall(payload[half:])
        except (BrokenPipeError, ConnectionResetError):
            pass  # refused mid-send: the answer is already waiting to be read
        data = b""
        while True:
            try:
                chunk = sock.recv(65536)
            except ConnectionResetError:
                break
            if not chunk:
                break
            data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    status = int(head.split(b" ", 2)[1])
    assert b"content-type: application/json" in head.lower()
    return status, json.loads(body), time.monotonic() - t0


def test_a_huge_header_block_is_431(server) -> None:
    headers = b"".join(b"X-Pad-%d: %s\r\n" % (i, b"a" * 4000) for i in range(300))  # 1.2 MB
    status, body, _ = _exchange(server, b"GET /healthz HTTP/1.1\r\nHost: x\r\n" + headers + b"\r\n")
    assert status == 431 and body["error"]["code"] == "headers_too_large"


def test_too_many_headers_is_431(server) -> None:
    headers = b"".join(b"X-%d: 1\r\n" % i for i in range(150))
    status, body, _ = _exchange(server, b"GET /healthz HTTP/1.1\r\nHost: x\r\n" + headers + b"\r\n")
    assert status == 431 and body["error"]["code"] == "too_many_headers"


def test_a_huge_query_string_is_414(server) -> None:
    status, body, _ = _exchange(server, b"GET /healthz?q=" + b"a" * 20000 + b" HTTP/1.1\r\nHost: x\r\n\r\n")
    assert status == 414 and body["error"]["code"] == "uri_too_long"


def test_trickled_headers_are_408_in_bounded_time(server) -> None:
    status, body, seconds = _exchange(server, b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: 1", pause_s=0.1)
    assert status == 408 and body["error"]["code"] == "request_timeout"
    assert seconds < 5.0


def test_conflicting_lengths_are_a_json_400(server) -> None:
    payload = (b"POST /detect HTTP/1.1\r\nHost: x\r\nContent-Length: 5\r\nTransfer-Encoding: chunked\r\n\r\n"
               b"0\r\n\r\n")
    status, body, _ = _exchange(server, payload)
    assert status == 400 and body["error"]["code"] == "bad_request"


@pytest.mark.parametrize("framing", ["chunked", "content-length"])
def test_a_body_over_the_limit_sent_whole_gets_its_413(server, framing) -> None:
    """A client that sends an over-limit body to its end before reading (http.client, no Expect:
    100-continue) reads the 413: the server reads on and drops up to twice the limit before
    answering, instead of closing mid-body (the client would get a broken pipe, not the answer)."""
    import http.client

    size = 40 * 1024 * 1024  # over the 32 MiB default
    chunk = b"z" * (1 << 20)
    conn = http.client.HTTPConnection(*server, timeout=30)
    headers = {"Content-Type": "multipart/form-data; boundary=b"}
    t0 = time.monotonic()
    if framing == "chunked":
        conn.request("POST", "/detect", body=(chunk for _ in range(size >> 20)), headers=headers, encode_chunked=True)
    else:
        conn.request("POST", "/detect", body=chunk * (size >> 20), headers=headers)
    resp = conn.getresponse()
    body = json.loads(resp.read())
    conn.close()
    assert resp.status == 413 and body["error"]["code"] == "payload_too_large"
    assert time.monotonic() - t0 < 20


def test_the_server_answers_after_all_that(server) -> None:
    host, port = server
    assert httpx.get(f"http://{host}:{port}/healthz", timeout=5).status_code == 200
    # headers within the limits pass
    ok = httpx.get(f"http://{host}:{port}/healthz", headers={f"x-{i}": "v" * 100 for i in range(50)}, timeout=5)
    assert ok.status_code == 200


CLIENTS = 16


def test_shed_requests_get_a_whole_answer(contract_model, scene) -> None:
    """Many clients at once, without Expect: 100-continue (urllib): every one that sends a whole request
    reads a whole response, 200 or 503 with Retry-After, never a reset or a broken pipe."""
    import threading
    import urllib.error
    import urllib.request

    from tests.support.service import detect_files, live_server

    import numpy as np

    from tests.support.service import encode_png

    settings = ServiceSettings(model=contract_model, max_concurrent=1, max_queue=0)
    # noise compresses badly: two 12.6 MB PNGs, a body larger than the socket buffers take at once
    noise = np.random.default_rng(0).integers(0, 256, (1125, 3726, 3), dtype=np.uint8)
    files = detect_files(encode_png(noise), encode_png(noise[:, ::-1].copy()), scene["calib"])
    request = httpx.Request("POST", "http://x/detect", files=files)
    padded, content_type = request.read(), request.headers["content-type"]
    outcomes: list = []

    def client(url: str) -> None:
        for _ in range(3):
            req = urllib.request.Request(url + "/detect", data=padded, headers={"Content-Type": content_type})
            try:
                with urllib.request.urlopen(req, timeout=30) as resp:
                    outcomes.append(resp.status)
            except urllib.error.HTTPError as exc:
                outcomes.append((exc.code, exc.headers.get("Retry-After")))
            except OSError as exc:  # a reset, a broken pipe: what must not happen
                outcomes.append(repr(exc))

    with live_server(create_app(settings)) as url:
        threads = [threading.Thread(target=client, args=(url,)) for _ in range(CLIENTS)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
    assert len(outcomes) == 3 * CLIENTS
    broken = [o for o in outcomes if isinstance(o, str)]
    assert not broken, broken
    assert all(o == 200 or (o[0] == 503 and o[1]) for o in outcomes)


def test_requests_abandoned_in_the_queue_are_skipped(contract_model, scene) -> None:
    """One slow request holds the only slot; six more send a whole request and close at once. None of
    the six runs, /metrics counts them, and the server answers after."""
    import threading

    from service.app import load_detector
    from tests.support.service import detect_files, live_server, wait_ready

    runs = []

    def slow_detector(settings):
        detector = load_detector(settings)
        detect = detector.detect

        def counted(*args, **kwargs):
            runs.append(1)
            time.sleep(1.5)
            return detect(*args, **kwargs)

        detector.detect = counted
        return detector

    settings = ServiceSettings(model=contract_model, max_concurrent=1, max_queue=8)
    request = httpx.Request("POST", "http://x/detect",
                            files=detect_files(scene["left_png"], scene["right_png"], scene["calib"]))
    body, content_type = request.read(), request.headers["content-type"]
    with live_server(create_app(settings, detector_factory=slow_detector)) as url:
        host, port = url.rsplit("//", 1)[1].split(":")
        with httpx.Client(base_url=url, timeout=30) as client:
            wait_ready(client)
            first = threading.Thread(target=lambda: client.post("/detect", content=body,
                                                                headers={"content-type": content_type}))
            first.start()
            time.sleep(0.3)  # the first one holds the slot
            head = (f"POST /detect HTTP/1.1\r\nHost: x\r\nContent-Type: {content_type}\r\n"
                    f"Content-Length: {len(body)}\r\n\r\n").encode()
            for _ in range(6):
                with socket.create_connection((host, int(port))) as sock:
                    sock.sendall(head + body)
            first.join(timeout=30)
            time.sleep(0.5)
            metrics = client.get("/metrics").text
            assert client.get("/healthz").status_code == 200
    assert len(runs) == 1, f"{len(runs)} pipelines ran"
    assert "stereo_rcnn_abandoned_requests_total 6.0" in metrics
