"""The service's error type and the handlers that turn every failure into the error JSON of docs/SERVICE.md.

Body: ``{"error": {"code": "...", "message": "...", "field": "..." | null}}``. Bad input gives
400 (undecodable image), 413 (body, byte or pixel limits), 415 (content type), 422 (validation,
calibration); a saturated server 503 with ``Retry-After``. Anything unexpected becomes a 500 with a
generic message: tracebacks go to the log, never to the client.
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from geometry.errors import CalibrationError, GeometryError, KittiFormatError

log = logging.getLogger("service")


class ServiceError(ValueError):
    """A client-visible error: HTTP status, machine-readable code, message and the form field.

    A ``ValueError``, so that the command-line tools that share the decoding path report it as bad
    input (exit 2) like every other input error of the project."""

    def __init__(self, status: int, code: str, message: str, field: str | None = None,
                 headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.field = field
        self.headers = headers or {}


def error_body(code: str, message: str, field: str | None = None) -> dict[str, Any]:
    return {"error": {"code": code, "message": message, "field": field}}


def error_response(status: int, code: str, message: str, field: str | None = None,
                   headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(error_body(code, message, field), status_code=status, headers=headers)


def invalid_image(field: str, message: str) -> ServiceError:
    return ServiceError(400, "invalid_image", f"{field}: {message}", field)


def too_large(field: str | None, message: str) -> ServiceError:
    return ServiceError(413, "payload_too_large", message, field)


def calibration_error(exc: Exception, field: str) -> ServiceError:
    """A :class:`CalibrationError` / :class:`KittiFormatError` as a 422 on ``field``."""
    return ServiceError(422, "invalid_calibration", str(exc), field)


def saturated(retry_after_s: int) -> ServiceError:
    return ServiceError(503, "saturated", "too many concurrent requests; retry later", None,
                        headers={"Retry-After": str(retry_after_s)})


_STATUS_CODES = {400: "bad_request", 404: "not_found", 405: "method_not_allowed",
                 413: "payload_too_large", 415: "unsupported_media_type", 422: "invalid_request",
                 503: "unavailable"}


def _field_of(loc: tuple | list) -> str | None:
    # ("body", "left") -> "left"; ("query", "score_threshold") -> "score_threshold"
    parts = [str(p) for p in loc if p not in ("body", "query", "path", "header", "cookie")]
    return ".".join(parts) or None


def install_error_handlers(app: FastAPI) -> None:
    """Register the handlers that give every error the error JSON body of docs/SERVICE.md."""

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError) -> JSONResponse:
        return error_response(exc.status, exc.code, exc.message, exc.field, exc.headers)

    async def _calib_error(request: Request, exc: Exception) -> JSONResponse:
        return error_response(422, "invalid_calibration", str(exc), "calib")

    app.add_exception_handler(CalibrationError, _calib_error)
    app.add_exception_handler(KittiFormatError, _calib_error)

    @app.exception_handler(GeometryError)
    async def _geometry_error(request: Request, exc: GeometryError) -> JSONResponse:
        return error_response(422, "invalid_input", str(exc), None)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = exc.errors()
        first = errors[0] if errors else {}
        field = _field_of(first.get("loc", ()))
        kind = first.get("type", "")
        code = "missing_field" if kind == "missing" else "invalid_field"
        msg = str(first.get("msg", "invalid request"))
        message = f"{field}: {msg}" if field else msg
        if len(errors) > 1:
            message += f" (and {len(errors) - 1} more)"
        return error_response(422, code, message, field)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = _STATUS_CODES.get(exc.status_code, f"http_{exc.status_code}")
        return error_response(exc.status_code, code, str(exc.detail), None,
                              getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return error_response(500, "internal_error", "internal server error", None)
