"""Service settings: one pydantic-settings class read from ``STEREO_RCNN_*`` environment variables.

Nothing else in ``service/`` reads ``os.environ`` (except :mod:`service.request.decoder_env`, which exports
OpenCV's decoder limits before ``cv2`` is imported). ``stereo-rcnn serve`` builds a
:class:`ServiceSettings` from its command line; with ``--workers N`` it exports the same values as
environment variables (:meth:`ServiceSettings.to_env`) so that each uvicorn worker process rebuilds
them in :func:`service.app.create_app_from_env`.
"""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from service.inference.backends import BACKENDS, DEFAULT_BACKEND
from service.request.decoder_env import DEFAULT_MAX_PIXELS, DEFAULT_MAX_SIDE

ENV_PREFIX = "STEREO_RCNN_"


def default_model_path() -> Path:
    """The embedded default model shipped inside the package (``service/models/default.onnx``)."""
    return Path(__file__).resolve().parent / "models" / "default.onnx"


def demo_dir() -> Path:
    """The demo stereo pair shipped inside the package (``left.png``, ``right.png``, ``calib.txt``)."""
    return Path(__file__).resolve().parent / "demo"


class ServiceSettings(BaseSettings):
    """Every knob of the service; env var = ``STEREO_RCNN_`` + the upper-case field name."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="ignore", frozen=True)

    model: Path = Field(default_factory=default_model_path,
                        description="ONNX model path (default: the packaged lite model)")
    host: str = Field("127.0.0.1", description="bind address of `serve`")
    port: int = Field(8000, ge=0, le=65535, description="TCP port of `serve`")
    workers: int = Field(1, ge=1, le=64, description="uvicorn worker processes")
    backend: str = Field(DEFAULT_BACKEND, description=f"inference backend: {', '.join(BACKENDS)}")
    threads: int = Field(2, ge=1, le=256, description="inference threads per session (intra-op)")
    inter_op_threads: int = Field(1, ge=1, le=256, description="onnxruntime inter-op threads")
    max_concurrent: int = Field(1, ge=1, le=256, description="inferences running at once per process")
    max_queue: int = Field(8, ge=0, le=10_000,
                           description="requests waiting for an inference slot; beyond this 503")
    retry_after_s: int = Field(1, ge=0, description="Retry-After seconds sent with a 503")
    max_upload_bytes: int = Field(32 * 1024 * 1024, ge=1, description="request body limit (413)")
    max_header_bytes: int = Field(32 * 1024, ge=1024, description="request header block limit (431)")
    max_headers: int = Field(100, ge=8, description="request header fields limit (431)")
    max_url_bytes: int = Field(8 * 1024, ge=256, description="request target (path and query) limit (414)")
    header_timeout_s: float = Field(10.0, gt=0, description="seconds for the request line and headers to arrive (408)")
    max_pixels: int = Field(DEFAULT_MAX_PIXELS, ge=1, description="width*height limit of each image (413)")
    max_side: int = Field(DEFAULT_MAX_SIDE, ge=1, description="limit on the width and the height of each image (413)")
    score_threshold: float | None = Field(None, ge=0.0, le=1.0,
                                          description="default minimum detection score of `objects` (the query "
                                                      "overrides it)")
    min_score_3d: float | None = Field(None, ge=0.0, le=1.0,
                                       description="default minimum 3D confidence of `objects` (the query overrides "
                                                   "it); None: the model's recommendation")
    align: bool = Field(True, description="default of the align query parameter")
    test_time_flip: bool = Field(False, description="also run the network on the mirrored, swapped pair and "
                                 "average the boxes (docs/GEOMETRY.md 1d): a second network pass per request")
    max_jpeg_scans: int = Field(64, ge=1, description="scans per JPEG (progressive decode work; 413)")
    max_scan_pixels: int = Field(400_000_000, ge=1,
                                 description="JPEG scans x pixels per image: the decode work bound (413)")
    max_request_bytes: int = Field(1 << 30, ge=1,
                                   description="memory budget of one /detect: decoded images at their bit "
                                               "depth, network inputs and activations (413)")
    network_bytes_per_pixel: int = Field(512, ge=0,
                                         description="activation bytes per network-input pixel counted in "
                                                     "max_request_bytes (measured for the lite model)")
    ort_arena: bool = Field(False, description="onnxruntime CPU memory arena (keeps its peak for the process)")
    openvino_static_shapes: int = Field(2, ge=0, le=16, description="input shapes that get an OpenVINO compile "
                                        "of their own (about 100 MB each for lite; 0: dynamic only)")
    max_calib_bytes: int = Field(16 * 1024, ge=1, description="calibration text limit (413)")
    max_calib_lines: int = Field(64, ge=1, description="non-blank lines of a KITTI calibration text (422)")
    rectification_cache: int = Field(4, ge=1, le=64, description="raw-rig rectifications (maps) kept in memory, "
                                     "one per calibration and image size")
    min_upload_rate: int = Field(65_536, ge=0,
                                 description="bytes/s an upload must average after upload_grace_s, else 408")
    upload_grace_s: float = Field(10.0, gt=0, description="seconds before min_upload_rate applies")
    max_upload_s: float = Field(120.0, ge=0, description="seconds a whole request body may take (408; 0: off)")
    stall_s: float = Field(30.0, gt=0, description="/readyz turns 503 when the queue is full and no "
                                                   "request finished for this long")
    opencv_threads: int = Field(1, ge=1, le=256, description="OpenCV worker threads (cv2.setNumThreads)")
    strict_threads: bool = Field(False, description="refuse to start when workers x threads x concurrency "
                                                    "exceeds the cores (else a warning)")
    log_level: str = Field("info", description="log level of uvicorn and the service")
    log_format: Literal["text", "json"] = Field("text", description="service log lines: text or JSON")

    @field_validator("backend")
    @classmethod
    def _known_backend(cls, value: str) -> str:
        if value not in BACKENDS:
            raise ValueError(f"unknown backend {value!r}; choose one of {', '.join(BACKENDS)}")
        return value

    def to_env(self) -> dict[str, str]:
        """The settings as ``STEREO_RCNN_*`` variables that rebuild an equal object."""
        out = {}
        for name, value in self.model_dump().items():
            if value is None:
                continue
            out[ENV_PREFIX + name.upper()] = str(value).lower() if isinstance(value, bool) else str(value)
        return out


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity, else the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def oversubscription(settings: ServiceSettings, cores: int | None = None) -> str | None:
    """Why the thread settings oversubscribe the cores, or None.

    Each worker process runs up to ``max_concurrent`` pipelines at once, each using ``threads``
    onnxruntime threads (the decode and OpenCV threads run between network calls, not beside them)."""
    cores = usable_cores() if cores is None else cores
    busy = settings.workers * settings.max_concurrent * max(settings.threads, settings.opencv_threads)
    if busy <= cores:
        return None
    return (f"workers x max_concurrent x threads = {settings.workers} x {settings.max_concurrent} x "
            f"{max(settings.threads, settings.opencv_threads)} = {busy} threads on {cores} cores: they "
            "will contend (lower --threads, --max-concurrent or --workers)")


@lru_cache(maxsize=1)
def get_settings() -> ServiceSettings:
    """The settings of this process from its environment (cached; tests call ``cache_clear``)."""
    return ServiceSettings()
