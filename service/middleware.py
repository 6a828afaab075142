"""Pure ASGI middleware: the request body limit (413) and per-request metrics.

Pure ASGI (not ``BaseHTTPMiddleware``) so that the body is counted while it streams in, before
Starlette's multipart parser spools it, and so that nothing buffers a whole request.
"""

from __future__ import annotations

import json
import logging
import time
from typing import Any, Awaitable, Callable

from service.errors import ServiceError
from service.telemetry import ServiceMetrics

Scope = dict[str, Any]
Message = dict[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


log = logging.getLogger("service")


class _BodyTooLarge(Exception):
    pass


def _json_413(limit: int) -> tuple[bytes, list[tuple[bytes, bytes]]]:
    body = json.dumps({"error": {"code": "payload_too_large",
                                 "message": f"request body exceeds the limit of {limit} bytes",
                                 "field": None}}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
               (b"connection", b"close")]
    return body, headers


class BodyLimitMiddleware:
    """Refuse request bodies over ``max_bytes`` with a JSON 413.

    A ``Content-Length`` over the limit is refused before reading anything. Otherwise (chunked
    uploads, or a client that lies) the received bytes are counted; past the limit the inner app's
    reads fail, whatever it was about to answer is discarded, and the 413 is sent instead.
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = int(max_bytes)

    async def _send_413(self, send: Send) -> None:
        body, headers = _json_413(self.max_bytes)
        await send({"type": "http.response.start", "status": 413, "headers": headers})
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = -1
                if declared < 0 or declared > self.max_bytes:
                    await self._send_413(send)
                    return
        received = 0
        exceeded = False
        response_started = False

        async def limited_receive() -> Message:
            nonlocal received, exceeded
            if exceeded:
                raise _BodyTooLarge()
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    exceeded = True
                    raise _BodyTooLarge()
            return message

        async def guarded_send(message: Message) -> None:
            nonlocal response_started
            if exceeded and not response_started:
                return  # the inner app's reaction to the failed read; the 413 replaces it
            if message["type"] == "http.response.start":
                response_started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, guarded_send)
        except Exception:
            if not exceeded or response_started:
                raise
        if exceeded and not response_started:
            await self._send_413(send)


ROUTE_HINT_KEY = "stereo_rcnn.route"


class AdmissionMiddleware:
    """Admit a POST to an inference route into the bounded queue *before* its body is read.

    A request the queue has no place for gets its 503 (``Retry-After``) at once: its multipart body
    is never parsed or spooled, which keeps the CPU for the admitted requests under overload. An
    admitted request keeps its place until its response is sent; the handler then waits for one
    of the ``max_concurrent`` slots (``InferenceLimiter.run``).
    """

    def __init__(self, app: ASGIApp, get_limiter: Callable[[], Any], paths: tuple[str, ...] = ("/detect",)) -> None:
        self.app = app
        self.get_limiter = get_limiter
        self.paths = frozenset(paths)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("method") != "POST" or scope.get("path") not in self.paths:
            await self.app(scope, receive, send)
            return
        scope[ROUTE_HINT_KEY] = scope["path"]
        limiter = self.get_limiter()
        try:
            limiter.try_admit()
        except ServiceError as exc:
            body = json.dumps({"error": {"code": exc.code, "message": exc.message, "field": exc.field}}).encode()
            headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
            headers += [(k.lower().encode(), v.encode()) for k, v in exc.headers.items()]
            await send({"type": "http.response.start", "status": exc.status, "headers": headers})
            await send({"type": "http.response.body", "body": body})
            return
        try:
            await self.app(scope, receive, send)
        finally:
            limiter.release()


class MetricsMiddleware:
    """Count requests by (method, route template, status), time them, track requests in flight."""

    def __init__(self, app: ASGIApp, metrics: ServiceMetrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status = 500
        t0 = time.perf_counter()

        async def recording_send(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        self.metrics.in_flight.inc()
        try:
            await self.app(scope, receive, recording_send)
        finally:
            self.metrics.in_flight.dec()
            route = scope.get("route")
            # the route template, not the raw path: unknown paths must not create new series
            route_label = getattr(route, "path", None) or scope.get(ROUTE_HINT_KEY) or "unmatched"
            self.metrics.requests.labels(method=scope.get("method", ""), route=route_label,
                                         status=str(status)).inc()
            self.metrics.request_seconds.labels(route=route_label).observe(time.perf_counter() - t0)


class CatchAllMiddleware:
    """Turn any exception that escaped the handlers into the JSON 500, and swallow it.

    Starlette's own catch-all (``ServerErrorMiddleware``) answers and then re-raises, and uvicorn
    then closes the connection under a keep-alive client, whose next request fails with a reset.
    Here the traceback goes to the log only; the client gets a generic message.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, tracking_send)
        except Exception:
            log.exception("unhandled error on %s %s", scope.get("method"), scope.get("path"))
            if started:
                raise  # half a response is out: only closing the connection can signal the failure
            body = json.dumps({"error": {"code": "internal_error", "message": "internal server error",
                                         "field": None}}).encode()
            await send({"type": "http.response.start", "status": 500,
                        "headers": [(b"content-type", b"application/json"),
                                    (b"content-length", str(len(body)).encode())]})
            await send({"type": "http.response.body", "body": body})
