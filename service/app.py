"""The FastAPI application factory.

``create_app(settings)`` wires the routers, the error handlers and the middleware, and gives the app
a lifespan that loads one onnxruntime session (a :class:`service.inference.detector.Detector`) onto
``app.state.detector`` in a worker thread: /healthz answers at once, /readyz says 503 until the
session is loaded. ``create_app_from_env`` is the zero-argument factory that uvicorn's worker
processes call (``uvicorn service.app:create_app_from_env --factory``).
"""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager
from pathlib import Path
from typing import AsyncIterator, Callable

import anyio.to_thread
import cv2
from fastapi import FastAPI

from geometry.version import __version__
from service.request import decoder_env
from service.inference.detector import Detector
from service.inference.rectifier import RectificationCache
from service.errors import install_error_handlers
from service.request.limits import InferenceLimiter
from service.logconfig import configure_logging
from service.request.middleware import (AdmissionMiddleware, BodyLimitMiddleware, CatchAllMiddleware, MetricsMiddleware,
                                RequestIdMiddleware)
from service.routers import detect, docs, health, metrics, ui
from service.settings import ServiceSettings, get_settings
from service.telemetry import ServiceMetrics

log = logging.getLogger("service")

DetectorFactory = Callable[[ServiceSettings], Detector]


def load_detector(settings: ServiceSettings) -> Detector:
    """The default factory: ``settings.model`` on ``settings.backend`` with the configured thread pools."""
    return Detector(settings.model, intra_op_threads=settings.threads, inter_op_threads=settings.inter_op_threads,
                    backend=settings.backend, max_concurrent=settings.max_concurrent, arena=settings.ort_arena,
                    static_shapes=settings.openvino_static_shapes, test_time_flip=settings.test_time_flip)


def create_app(settings: ServiceSettings | None = None, *,
               detector_factory: DetectorFactory | None = None) -> FastAPI:
    """Build the app. ``detector_factory`` (tests) replaces :func:`load_detector`."""
    settings = settings if settings is not None else get_settings()
    factory = detector_factory or load_detector
    service_metrics = ServiceMetrics()
    configure_logging(settings.log_level, settings.log_format)
    cv2.setNumThreads(settings.opencv_threads)
    if decoder_env.applied_limits() is None:
        log.warning("cv2 was imported before the service package: the decoders' own size limits "
                    "(OPENCV_IO_MAX_IMAGE_*) are OpenCV's defaults; set them in the environment")

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        async with anyio.create_task_group() as tg:
            tg.start_soon(_load, app)
            yield
            tg.cancel_scope.cancel()  # a load still running is waited for, not abandoned
        app.state.detector = None

    async def _load(app: FastAPI) -> None:
        try:
            detector = await anyio.to_thread.run_sync(factory, settings)
        except Exception as exc:  # keep serving /healthz and report the failure on /readyz
            # the details (paths, library messages) go to the log only, not to /readyz
            app.state.load_error = "the model could not be loaded; see the server log"
            log.error("model load failed: %s", str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
            return
        app.state.detector = detector
        info = detector.info
        service_metrics.model_info.info({"name": info.name, "version": info.version, "preset": info.preset,
                                         "sha256": info.sha256, "file": Path(info.path).name})
        service_metrics.model_loaded.set(1)
        log.info("model %s %s (%s) loaded from %s", info.name, info.version, info.preset, info.path)

    app = FastAPI(
        title="stereo-rcnn", version=__version__,
        description="3D car detection from a stereo pair, rectified or raw with its OpenCV stereo calibration (Stereo R-CNN, onnxruntime on CPU). "
                    "Errors are {\"error\": {\"code\", \"message\", \"field\"}}.",
        lifespan=lifespan, docs_url=None, redoc_url=None)  # offline pages instead: service/routers/docs.py
    app.state.settings = settings
    app.state.metrics = service_metrics
    app.state.detector = None
    app.state.load_error = None
    app.state.rectifier = RectificationCache(settings.rectification_cache)
    app.state.limiter = InferenceLimiter(settings.max_concurrent, settings.max_queue, settings.retry_after_s,
                                         service_metrics, stall_s=settings.stall_s)
    install_error_handlers(app)
    app.include_router(health.router)
    app.include_router(metrics.router)
    app.include_router(detect.router)
    app.include_router(docs.router)
    app.include_router(ui.router)
    # added last = outermost: metrics also see the 413s that the body limit sends itself and the
    # 500s of the catch-all
    app.add_middleware(CatchAllMiddleware)
    app.add_middleware(AdmissionMiddleware, get_limiter=lambda: app.state.limiter, paths=detect.DETECT_PATHS)
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_upload_bytes,
                       min_rate=settings.min_upload_rate, grace_s=settings.upload_grace_s,
                       max_upload_s=settings.max_upload_s)
    app.add_middleware(MetricsMiddleware, metrics=service_metrics)
    app.add_middleware(RequestIdMiddleware)
    return app


def create_app_from_env() -> FastAPI:
    """Factory for uvicorn worker processes: settings from the ``STEREO_RCNN_*`` environment (the
    request-line and header limits of this process's HTTP protocol too)."""
    from service.request.http_protocol import configure_protocol

    settings = get_settings()
    configure_protocol(settings)
    return create_app(settings)
