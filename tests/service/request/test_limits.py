"""The limits on a request: the body (413 over the size limit, 408 for a stalled or trickling upload)
and the bounded concurrency (503 + Retry-After, never another 5xx; the counts come back to zero)."""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import anyio
import httpx
import pytest
from tests.support.error_responses import assert_error
from tests.support.service import app_client, detect_files, live_server, wait_ready

from service.app import create_app, load_detector
from service.errors import ServiceError
from service.request.limits import InferenceLimiter
from service.request.middleware import LINGER_FACTOR, BodyLimitMiddleware
from service.settings import ServiceSettings


def _multipart(scene) -> tuple[bytes, str]:
    req = httpx.Request("POST", "http://127.0.0.1/detect",
                        files=detect_files(scene["left_png"], scene["right_png"], scene["calib"]))
    return req.read(), req.headers["content-type"]


# --- the body: 413 over the size limit, 408 when it comes too slowly --------------------------

def test_content_length_over_the_limit_is_refused_before_reading() -> None:
    """Content-Length is checked up front: the inner app never runs. A body up to twice the limit is
    read and dropped before the 413 (a client sending it whole then reads the answer, not a reset);
    a larger one is not read at all."""
    calls = {"app": 0, "receive": 0}

    async def inner(scope, receive, send):
        calls["app"] += 1

    async def receive():
        calls["receive"] += 1
        return {"type": "http.request", "body": b"x" * 10, "more_body": False}

    sent = []

    async def send(message):
        sent.append(message)

    mw = BodyLimitMiddleware(inner, max_bytes=100)
    scope = {"type": "http", "method": "POST", "path": "/detect", "headers": [(b"content-length", b"201")]}
    asyncio.run(mw(scope, receive, send))
    assert calls == {"app": 0, "receive": 0}
    assert sent[0]["status"] == 413
    assert json.loads(sent[1]["body"])["error"]["code"] == "payload_too_large"
    sent.clear()
    scope["headers"] = [(b"content-length", b"101")]  # within twice the limit: drained first
    asyncio.run(mw(scope, receive, send))
    assert calls == {"app": 0, "receive": 1} and sent[0]["status"] == 413
    # at the limit exactly: passed through
    sent.clear()
    scope["headers"] = [(b"content-length", b"100")]
    asyncio.run(mw(scope, receive, send))
    assert calls["app"] == 1 and not sent


def test_streamed_body_over_the_limit_is_cut_off(contract_model, scene) -> None:
    """A chunked upload without Content-Length: counting stops it past the limit, then 413 (read on
    and dropped up to twice the limit first, so that a client sending it whole reads the answer)."""
    limit = 20_000
    app = create_app(ServiceSettings(model=contract_model, max_upload_bytes=limit))
    body, content_type = _multipart(scene)
    chunk = 1000
    consumed = []

    async def stream():
        for i in range(0, len(body), chunk):
            consumed.append(i)
            yield body[i:i + chunk]

    async def go():
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://127.0.0.1") as client:
                request = client.build_request("POST", "/detect", content=stream(),
                                               headers={"content-type": content_type})
                assert "content-length" not in request.headers  # chunked: only counting can stop it
                resp = await client.send(request)
                ok = await client.get("/healthz")
                return resp, ok

    resp, ok = asyncio.run(go())
    assert resp.status_code == 413, resp.text
    assert resp.json()["error"]["code"] == "payload_too_large"
    assert len(body) > 5 * limit
    assert len(consumed) * chunk <= LINGER_FACTOR * limit + 3 * chunk  # bounded: never the whole body
    assert ok.status_code == 200


def test_body_limit_over_a_real_socket(contract_model, scene) -> None:
    """A 2.9 MB upload against a 50 kB limit: a clean 413 each time, and the server keeps serving."""
    import numpy as np
    from tests.support.service import encode_png

    big = encode_png(np.random.default_rng(0).integers(0, 255, (600, 800, 3), dtype=np.uint8))
    app = create_app(ServiceSettings(model=contract_model, max_upload_bytes=50_000))
    with live_server(app) as url, httpx.Client(base_url=url, timeout=30) as c:
        wait_ready(c)
        for _ in range(3):
            resp = c.post("/detect", files=detect_files(big, big, scene["calib"]))
            assert_error(resp, 413, "payload_too_large", None)
        assert c.get("/healthz").status_code == 200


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


def test_a_trickling_upload_is_cut_at_the_total_deadline() -> None:
    """Fast enough for the rate rule, but the body is not complete within max_upload_s: 408."""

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


# --- concurrency: one slot, a bounded queue, 503 + Retry-After beyond it ----------------------

def test_limiter_admits_capacity_then_refuses() -> None:
    async def go():
        lim = InferenceLimiter(max_concurrent=1, max_queue=1, retry_after_s=7)
        async with lim.admit():
            async with lim.admit():
                assert lim.admitted == 2
                with pytest.raises(ServiceError) as e:
                    async with lim.admit():
                        pass
                assert e.value.status == 503 and e.value.headers == {"Retry-After": "7"}
        assert lim.admitted == 0
        # the slot limit: two runs of a blocking function never overlap
        import threading
        import time
        active, peak, lock = [0], [0], threading.Lock()

        def work():
            with lock:
                active[0] += 1
                peak[0] = max(peak[0], active[0])
            time.sleep(0.02)
            with lock:
                active[0] -= 1
            return 1

        async def one():
            async with lim.admit():
                return await lim.run(work)

        assert await asyncio.gather(one(), one()) == [1, 1]
        assert peak[0] == 1

    asyncio.run(go())


class _SlowDetector:
    """Wraps the real detector with a delay and records how many run at once."""

    def __init__(self, real, delay_s: float) -> None:
        self.real, self.info, self.delay_s = real, real.info, delay_s
        self.lock = threading.Lock()
        self.running = 0
        self.max_running = 0

    def __getattr__(self, name):
        return getattr(self.real, name)

    def detect(self, *args, **kwargs):
        with self.lock:
            self.running += 1
            self.max_running = max(self.max_running, self.running)
        try:
            time.sleep(self.delay_s)
            return self.real.detect(*args, **kwargs)
        finally:
            with self.lock:
                self.running -= 1


def test_bounded_concurrency_under_load(contract_model, scene) -> None:
    """32 requests from 8 threads against 1 slot + 2 queue places: only 200 and 503, same results."""
    settings = ServiceSettings(model=contract_model, max_concurrent=1, max_queue=2, retry_after_s=3)
    holder = {}

    def factory(s: ServiceSettings):
        holder["slow"] = _SlowDetector(load_detector(s), delay_s=0.05)
        return holder["slow"]

    app = create_app(settings, detector_factory=factory)
    files = detect_files(scene["left_png"], scene["right_png"], scene["calib"])
    with live_server(app) as url:
        with httpx.Client(base_url=url, timeout=60) as probe:
            wait_ready(probe)
        start = threading.Barrier(8)

        def worker(_: int) -> list[httpx.Response]:
            out = []
            with httpx.Client(base_url=url, timeout=60) as c:
                start.wait()
                for _ in range(4):
                    out.append(c.post("/detect", files=files))
            return out

        with ThreadPoolExecutor(8) as pool:
            responses = [r for rs in pool.map(worker, range(8)) for r in rs]
        with httpx.Client(base_url=url, timeout=60) as c:
            assert c.get("/healthz").status_code == 200
            after = c.post("/detect", files=files)
            metrics = c.get("/metrics").text
    assert len(responses) == 32
    statuses = [r.status_code for r in responses]
    assert set(statuses) <= {200, 503}, statuses
    ok = [r for r in responses if r.status_code == 200]
    busy = [r for r in responses if r.status_code == 503]
    assert ok and busy, statuses
    for r in busy:
        assert r.headers["retry-after"] == "3"
        assert r.json()["error"]["code"] == "saturated"
    first = ok[0].json()["objects"]
    assert len(first) == 2
    assert all(r.json()["objects"] == first for r in ok)
    assert holder["slow"].max_running == 1  # the slot limit held
    assert after.status_code == 200 and after.json()["objects"] == first
    rejected = [line for line in metrics.splitlines() if line.startswith("stereo_rcnn_saturated_rejections_total")]
    assert float(rejected[0].split()[-1]) == len(busy)


def test_queue_admits_up_to_its_size(contract_model, scene) -> None:
    """With 1 slot and a queue of 3, four simultaneous requests all succeed (no premature 503)."""
    settings = ServiceSettings(model=contract_model, max_concurrent=1, max_queue=3)
    app = create_app(settings, detector_factory=lambda s: _SlowDetector(load_detector(s), delay_s=0.1))
    files = detect_files(scene["left_png"], scene["right_png"], scene["calib"])
    with live_server(app) as url:
        with httpx.Client(base_url=url, timeout=60) as probe:
            wait_ready(probe)
        start = threading.Barrier(4)

        def one(_: int) -> int:
            with httpx.Client(base_url=url, timeout=60) as c:
                start.wait()
                return c.post("/detect", files=files).status_code

        with ThreadPoolExecutor(4) as pool:
            assert list(pool.map(one, range(4))) == [200] * 4


def test_saturated_request_is_refused_without_parsing_its_body(contract_model, scene) -> None:
    """With the queue full, a /detect gets 503 once its body is in: read and dropped (so that a client
    still sending it reads the answer), never parsed."""
    app = create_app(ServiceSettings(model=contract_model, max_concurrent=1, max_queue=0, retry_after_s=2))
    body, content_type = _multipart(scene)
    consumed = []

    async def stream():
        for i in range(0, len(body), 1000):
            consumed.append(i)
            yield body[i:i + 1000]

    async def go():
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://127.0.0.1") as client:
                app.state.limiter.try_admit()  # the one place is taken
                busy = await client.post("/detect", content=stream(), headers={"content-type": content_type})
                app.state.limiter.release()
                metrics = (await client.get("/metrics")).text
                return busy, metrics

    busy, metrics = asyncio.run(go())
    assert busy.status_code == 503 and busy.headers["retry-after"] == "2"
    assert busy.json()["error"]["code"] == "saturated"
    assert consumed == list(range(0, len(body), 1000))  # the whole body was received, then dropped
    assert 'stereo_rcnn_requests_total{method="POST",route="/detect",status="503"} 1.0' in metrics


def test_limiter_state_returns_to_zero(contract_model, scene) -> None:
    with app_client(contract_model) as c:
        files = detect_files(scene["left_png"], scene["right_png"], scene["calib"])
        c.post("/detect", files=files)
        c.post("/detect", files=detect_files(b"", b"", scene["calib"]))
        limiter = c.app.state.limiter
        assert limiter.admitted == 0 and limiter.running == 0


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
