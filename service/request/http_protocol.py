"""uvicorn's httptools protocol with limits on what a request may send before its body.

Where the bytes are read, before any of them reaches the app:

- the request line's target at most ``max_url_bytes`` (414);
- the header block (names, values and their separators) at most ``max_header_bytes`` and at most
  ``max_headers`` fields (431), as nginx (``large_client_header_buffers``) and h11 cap them;
- the request line and headers complete within ``header_timeout_s`` of the request's first byte
  (408): a client that trickles its headers holds a connection, not the server;
- a request the parser refuses (conflicting ``Content-Length``/``Transfer-Encoding``, a malformed
  line) gets 400.

Every refusal is a JSON error body like the app's (``{"error": {"code", "message", "field"}}``),
sent with ``Connection: close``, after which the connection is closed.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

_REASONS = {400: b"Bad Request", 408: b"Request Timeout", 414: b"URI Too Long",
            431: b"Request Header Fields Too Large"}


@dataclass(frozen=True)
class HeaderLimits:
    max_url_bytes: int = 8 * 1024
    max_header_bytes: int = 32 * 1024
    max_headers: int = 100
    header_timeout_s: float = 10.0


class _Refused(Exception):
    """Raised inside a parser callback; the parser turns it into an error that ends the request."""


class GuardedHttpToolsProtocol(HttpToolsProtocol):
    """:class:`HttpToolsProtocol` with :class:`HeaderLimits` (``limits``; :func:`guarded_protocol`
    makes a class with other limits)."""

    limits = HeaderLimits()

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._refusal: tuple[int, str, str] | None = None
        self._header_bytes = 0
        self._header_count = 0
        self._headers_done = True
        self._header_timer = None

    # --- parser callbacks ------------------------------------------------------------------------
    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._header_bytes = 0
        self._header_count = 0
        self._headers_done = False
        self._cancel_header_timer()
        self._header_timer = self.loop.call_later(self.limits.header_timeout_s, self._headers_too_slow)

    def on_url(self, url: bytes) -> None:
        super().on_url(url)
        if len(self.url) > self.limits.max_url_bytes:
            self._refuse(414, "uri_too_long", f"the request target exceeds {self.limits.max_url_bytes} bytes")

    def on_header(self, name: bytes, value: bytes) -> None:
        self._header_bytes += len(name) + len(value) + 4  # ": " and CRLF
        self._header_count += 1
        if self._header_bytes > self.limits.max_header_bytes:
            self._refuse(431, "headers_too_large", f"the request headers exceed {self.limits.max_header_bytes} bytes")
        if self._header_count > self.limits.max_headers:
            self._refuse(431, "too_many_headers", f"the request has more than {self.limits.max_headers} header fields")
        super().on_header(name, value)

    def on_headers_complete(self) -> None:
        self._headers_done = True
        self._cancel_header_timer()
        super().on_headers_complete()

    # --- refusals ----------------------------------------------------------------------------------
    def _refuse(self, status: int, code: str, message: str) -> None:
        self._refusal = (status, code, message)
        raise _Refused(message)

    def _headers_too_slow(self) -> None:
        self._header_timer = None
        if not self._headers_done and self.transport is not None and not self.transport.is_closing():
            self._send_error(408, "request_timeout",
                             f"the request line and headers did not arrive within {self.limits.header_timeout_s:g} s")

    def _cancel_header_timer(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def send_400_response(self, msg: str) -> None:
        """What uvicorn sends for a request the parser refused: the refusal's status, as JSON."""
        status, code, message = self._refusal or (400, "bad_request", "invalid HTTP request (malformed or "
                                                                        "conflicting request line or headers)")
        self._refusal = None
        self._send_error(status, code, message)

    def _send_error(self, status: int, code: str, message: str) -> None:
        self._cancel_header_timer()
        body = json.dumps({"error": {"code": code, "message": message, "field": None}}).encode()
        head = [b"HTTP/1.1 %d %s\r\n" % (status, _REASONS.get(status, b"Error"))]
        head += [name + b": " + value + b"\r\n" for name, value in self.server_state.default_headers]
        head += [b"content-type: application/json\r\n", b"content-length: %d\r\n" % len(body),
                 b"connection: close\r\n", b"\r\n"]
        self.transport.write(b"".join(head) + body)
        self.transport.close()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_header_timer()
        super().connection_lost(exc)


def configure_protocol(settings) -> None:
    """Set the limits of the protocol this process serves with from a ``ServiceSettings`` (uvicorn's
    ``http=`` takes the class; a worker process sets them when it builds its app)."""
    GuardedHttpToolsProtocol.limits = HeaderLimits(settings.max_url_bytes, settings.max_header_bytes,
                                                   settings.max_headers, settings.header_timeout_s)
