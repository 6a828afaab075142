"""Pure ASGI middleware: request ids and access log, the body limit (413) and read deadline (408),
admission, per-request metrics and the catch-all 500.

Pure ASGI (not ``BaseHTTPMiddleware``) so that the body is counted while it streams in, before
Starlette's multipart parser spools it, and so that nothing buffers a whole request.
"""

from __future__ import annotations

import json
import logging
import re
import time
import uuid
from typing import Any, Awaitable, Callable

import anyio

from service.errors import ServiceError
from service.logconfig import request_id_var
from service.telemetry import ServiceMetrics

Scope = dict[str, Any]
Message = dict[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


log = logging.getLogger("service")


class _BodyRefused(Exception):
    """Raised from ``receive`` to stop the inner app; the middleware then sends ``status``."""

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(message)
        self.status, self.code, self.message = status, code, message


async def _send_json_error(send: Send, status: int, code: str, message: str, *, close: bool) -> None:
    body = json.dumps({"error": {"code": code, "message": message, "field": None}}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    if close:  # the rest of the body is never read: the connection cannot carry another request
        headers.append((b"connection", b"close"))
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


class BodyLimitMiddleware:
    """Refuse request bodies over ``max_bytes`` (413) and uploads slower than ``min_rate`` (408).

    A ``Content-Length`` over the limit is refused before reading anything. Otherwise (chunked
    uploads, or a client that lies) the received bytes are counted; past the limit the inner app's
    reads fail, whatever it was about to answer is discarded, and the 413 is sent instead.

    Read deadline: after ``grace_s`` seconds the body must have come in at ``min_rate`` bytes/s on
    average (``received >= min_rate * (elapsed - grace_s)``), else the pending read is cancelled and
    the client gets 408. A stalled upload thus frees its admission place instead of holding it
    forever; whatever the rate, the whole body must be in within ``max_upload_s`` (a client sending
    just above the rate cannot hold a place for minutes). ``min_rate = 0`` and ``max_upload_s = 0``
    turn the deadlines off. Reads after the body ended (disconnect
    polling) are not timed.
    """

    def __init__(self, app: ASGIApp, max_bytes: int, min_rate: float = 0.0, grace_s: float = 10.0,
                 max_upload_s: float = 0.0) -> None:
        self.app = app
        self.max_bytes = int(max_bytes)
        self.min_rate = float(min_rate)
        self.grace_s = float(grace_s)
        self.max_upload_s = float(max_upload_s)

    def _due(self, t0: float, received: int) -> float | None:
        """When the pending read must have ended (monotonic), or None without a deadline."""
        dues = []
        if self.min_rate > 0:
            dues.append(t0 + self.grace_s + received / self.min_rate)
        if self.max_upload_s > 0:
            dues.append(t0 + self.max_upload_s)
        return min(dues) if dues else None

    def _too_large(self) -> _BodyRefused:
        return _BodyRefused(413, "payload_too_large", f"request body exceeds the limit of {self.max_bytes} bytes")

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
                    refused = self._too_large()
                    if 0 <= declared <= LINGER_FACTOR * self.max_bytes and not _expects_continue(scope):
                        await _discard_body(receive, LINGER_FACTOR * self.max_bytes, LINGER_S)
                    await _send_json_error(send, refused.status, refused.code, refused.message, close=True)
                    return
        received = 0
        body_done = False
        refused: _BodyRefused | None = None
        response_started = False
        t0 = time.monotonic()

        async def limited_receive() -> Message:
            nonlocal received, refused, body_done
            if refused is not None:
                raise refused
            due = None if body_done else self._due(t0, received)
            if due is None:
                message = await receive()
            else:
                # the read must end by the time the rate rule says the next byte is due
                with anyio.move_on_after(max(due - time.monotonic(), 0.0)) as timer:
                    message = await receive()
                if timer.cancelled_caught:
                    refused = _BodyRefused(408, "request_timeout",
                                           f"upload slower than {int(self.min_rate)} bytes/s after "
                                           f"{self.grace_s:g} s, or longer than {self.max_upload_s:g} s "
                                           f"({received} bytes received)")
                    log.warning("408: %s", refused.message)
                    raise refused
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                body_done = not message.get("more_body", False)
                if received > self.max_bytes:
                    refused = self._too_large()
                    raise refused
            return message

        async def guarded_send(message: Message) -> None:
            nonlocal response_started
            if refused is not None and not response_started:
                return  # the inner app's reaction to the failed read; the 413/408 replaces it
            if message["type"] == "http.response.start":
                response_started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, guarded_send)
        except Exception:
            if refused is None or response_started:
                raise
        if refused is not None and not response_started:
            if refused.status == 413 and not body_done and not _expects_continue(scope):
                # as nginx's lingering close: a client still sending would see a reset, not the answer
                await _discard_body(receive, LINGER_FACTOR * self.max_bytes - received, LINGER_S)
            await _send_json_error(send, refused.status, refused.code, refused.message, close=True)


ROUTE_HINT_KEY = "stereo_rcnn.route"
# perf_counter() when the request reached the app (MetricsMiddleware); /detect reports the time from
# there to its handler's start (the body's upload and the multipart parsing) as timing_ms.receive
ARRIVAL_KEY = "stereo_rcnn.arrival"


def _expects_continue(scope: Scope) -> bool:
    return any(k == b"expect" and v.lower() == b"100-continue" for k, v in scope.get("headers", ()))


# an over-limit body is read on and dropped, up to this many times the limit and this long, before
# its 413 is sent, so that a client that sends it whole reads the answer instead of a reset
LINGER_FACTOR = 2
LINGER_S = 10.0


async def _discard_body(receive: Receive, max_bytes: float = float("inf"), max_s: float = float("inf")) -> None:
    """Receive the rest of a request body and drop it: stops at its end, at a disconnect, after
    ``max_bytes`` or after ``max_s`` seconds (then the connection is closed on the sender)."""
    dropped = 0
    with anyio.move_on_after(max_s):
        while dropped <= max_bytes:
            message = await receive()
            if message["type"] != "http.request" or not message.get("more_body", False):
                return
            dropped += len(message.get("body", b""))


class AdmissionMiddleware:
    """Admit a POST to an inference route into the bounded queue *before* its body is read.

    A request the queue has no place for gets its 503 (``Retry-After``) as soon as its body is in:
    the body is read and dropped, never parsed or spooled, which keeps the CPU for the admitted
    requests under overload and lets a client that sends a whole request read a whole response. An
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
            if not _expects_continue(scope):
                # read and drop the body first: a client without "Expect: 100-continue" is still sending
                # it, and a connection closed under it resets before the client reads the answer (what
                # nginx's lingering close avoids); BodyLimitMiddleware's size cap and read deadline bound it
                await _discard_body(receive)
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


# Method labels outside this set become "other": any token is a valid HTTP method, and each new
# label value would be a new Prometheus series.
KNOWN_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "DELETE", "PATCH", "OPTIONS", "TRACE", "CONNECT"})


def method_label(method: str) -> str:
    return method if method in KNOWN_METHODS else "other"


_access_log = logging.getLogger("service.access")


def _access_line(scope: Scope, status: int, elapsed_s: float) -> None:
    client = (scope.get("client") or ("-", 0))[0]
    # the raw (still percent-encoded) target: a %0A in the URL cannot split the log line
    raw = scope.get("raw_path") or scope.get("path", "-").encode("utf-8", "replace")
    method, path = scope.get("method", "-")[:16], raw.decode("latin-1")[:200]
    ms = round(elapsed_s * 1e3, 1)
    _access_log.info("%s %s %s %d %.1fms", client, method, path, status, ms,
                     extra={"http": {"client": client, "method": method, "path": path, "status": status, "ms": ms}})


class MetricsMiddleware:
    """Count requests by (method, route template, status), time them, track requests in flight, and
    write the access line (with the request id of :class:`RequestIdMiddleware`, which runs outside)."""

    def __init__(self, app: ASGIApp, metrics: ServiceMetrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status = 500
        t0 = time.perf_counter()
        scope[ARRIVAL_KEY] = t0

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
            elapsed = time.perf_counter() - t0
            self.metrics.requests.labels(method=method_label(scope.get("method", "")), route=route_label,
                                         status=str(status)).inc()
            self.metrics.request_seconds.labels(route=route_label).observe(elapsed)
            _access_line(scope, status, elapsed)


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


REQUEST_ID_HEADER = b"x-request-id"
_REQUEST_ID_OK = re.compile(r"[A-Za-z0-9._:@/+=-]{1,128}")


class RequestIdMiddleware:
    """``X-Request-ID``: taken from the request when it is a sane token (1-128 of ``A-Za-z0-9._:@/+=-``),
    else a new uuid4 hex; echoed on the response and bound to the log records of the request
    (:data:`service.logconfig.request_id_var`, which the access line of :class:`MetricsMiddleware`
    and every ``service`` log record carry)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        rid = None
        for name, value in scope.get("headers", ()):
            if name == REQUEST_ID_HEADER:
                text = value.decode("latin-1")
                rid = text if _REQUEST_ID_OK.fullmatch(text) else None
                break
        rid = rid or uuid.uuid4().hex
        tag = (REQUEST_ID_HEADER, rid.encode())

        async def tagged_send(message: Message) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", ()), tag]}
            await send(message)

        token = request_id_var.set(rid)
        try:
            await self.app(scope, receive, tagged_send)
        finally:
            request_id_var.reset(token)
