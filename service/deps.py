"""FastAPI dependencies: the app's settings, detector, metrics and limiter, all from ``app.state``.

All async: a plain ``def`` dependency would cost a thread-pool hop per request.

Handlers get them through ``Depends`` so that tests can swap any of them with
``app.dependency_overrides`` (for example a slow or failing detector).
"""

from __future__ import annotations

from fastapi import Request

from service.inference.detector import Detector
from service.inference.rectifier import RectificationCache
from service.errors import ServiceError
from service.request.limits import InferenceLimiter
from service.settings import ServiceSettings
from service.telemetry import ServiceMetrics


async def get_app_settings(request: Request) -> ServiceSettings:
    return request.app.state.settings


async def get_metrics(request: Request) -> ServiceMetrics:
    return request.app.state.metrics


async def get_limiter(request: Request) -> InferenceLimiter:
    return request.app.state.limiter


async def get_rectifier(request: Request) -> RectificationCache:
    return request.app.state.rectifier


async def get_detector(request: Request) -> Detector:
    """The loaded detector, or 503 while the model is still loading (or failed to load)."""
    detector = getattr(request.app.state, "detector", None)
    if detector is None:
        settings: ServiceSettings = request.app.state.settings
        raise ServiceError(503, "model_not_ready", "the model is not loaded yet", None,
                           headers={"Retry-After": str(settings.retry_after_s)})
    return detector


_MULTIPART = "multipart/form-data"


async def require_multipart(request: Request) -> None:
    """415 unless the request is multipart/form-data (the only encoding that carries the images)."""
    content_type = request.headers.get("content-type", "")
    if content_type.split(";", 1)[0].strip().lower() != _MULTIPART:
        raise ServiceError(415, "unsupported_media_type",
                           f"expected {_MULTIPART} with the fields left, right and calib "
                           f"(or fx, fy, cx, cy, baseline), got {content_type or 'no content type'!r}")
