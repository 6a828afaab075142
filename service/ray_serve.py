"""The REST API as a Ray Serve application: N replicas of the detector behind Ray's HTTP proxy.

Each replica builds the very app of ``stereo-rcnn serve`` (:func:`service.app.create_app`: the same
routes, schemas, errors, limits and metrics) with its own onnxruntime session, loaded in the replica's
constructor so that Ray routes to a replica only once its model is in memory. Ray is imported only
inside functions: the rest of ``service`` (and its import test) works without the ``ray`` extra.

Backpressure has two layers, both 503 with ``Retry-After``:

- the app's own :class:`service.request.limits.InferenceLimiter` in each replica (``max_concurrent`` running,
  ``max_queue`` waiting; the JSON error body of the single-process server);
- Ray's router, which lets at most ``max_ongoing_requests`` requests into one replica (the app's
  capacity plus room for probes and scrapes, so the app's limiter is the one that normally answers)
  and at most ``max_queued_requests`` wait for a replica in the proxy; beyond that Ray answers 503
  itself (``BackpressureConfig``), so no queue grows without bound anywhere.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

from service.settings import ServiceSettings

APP_NAME = "stereo-rcnn"
DEPLOYMENT_NAME = "StereoRcnnDetector"
# /healthz, /readyz, /metrics and /v1/model requests that may be inside a replica beside its full
# /detect capacity: they must not be the ones Ray refuses while the app still has room
PROBE_HEADROOM = 4


@dataclass(frozen=True)
class RayServeOptions:
    """How the deployment is spread; the app's own knobs stay in :class:`ServiceSettings`."""

    replicas: int = 2
    min_replicas: int | None = None  # both min and max given: autoscaling between them
    max_replicas: int | None = None
    target_ongoing_requests: float = 2.0
    max_queued_requests: int = 8  # waiting in Ray's proxy for a free replica, beyond: 503
    address: str | None = None  # None: start a local cluster; otherwise join this one

    def __post_init__(self) -> None:
        if self.replicas < 1:
            raise ValueError(f"--replicas must be >= 1, got {self.replicas}")
        if (self.min_replicas is None) != (self.max_replicas is None):
            raise ValueError("--min-replicas and --max-replicas go together")
        if self.autoscaling:
            if not 0 <= self.min_replicas <= self.replicas <= self.max_replicas or self.max_replicas < 1:
                raise ValueError(f"need 0 <= --min-replicas <= --replicas <= --max-replicas (>= 1), got "
                                 f"{self.min_replicas}, {self.replicas}, {self.max_replicas}")
            if self.target_ongoing_requests <= 0:
                raise ValueError("--target-ongoing-requests must be > 0")
        if self.max_queued_requests < 0:
            raise ValueError(f"--max-queued-requests must be >= 0, got {self.max_queued_requests}")

    @property
    def autoscaling(self) -> bool:
        return self.min_replicas is not None


def decoder_env_vars(settings: ServiceSettings) -> dict[str, str]:
    """OpenCV's decoder limits (:mod:`service.request.decoder_env`) for the replica processes, which may run
    on other nodes: OpenCV reads them from the environment once, at import."""
    side = str(settings.max_side)
    return {"OPENCV_IO_MAX_IMAGE_PIXELS": str(settings.max_pixels), "OPENCV_IO_MAX_IMAGE_WIDTH": side,
            "OPENCV_IO_MAX_IMAGE_HEIGHT": side}


def deployment_options(settings: ServiceSettings, options: RayServeOptions) -> dict[str, Any]:
    """Keyword arguments of ``serve.deployment``: one CPU per onnxruntime intra-op thread per replica."""
    kwargs: dict[str, Any] = {
        "name": DEPLOYMENT_NAME,
        "ray_actor_options": {"num_cpus": settings.threads,
                              "runtime_env": {"env_vars": decoder_env_vars(settings)}},
        "max_ongoing_requests": settings.max_concurrent + settings.max_queue + PROBE_HEADROOM,
        "max_queued_requests": options.max_queued_requests,
        "backpressure_config": {"status_code": 503, "retry_after_s": settings.retry_after_s},
        # a replica that stops answering Ray's health check is replaced
        "health_check_period_s": 5,
        "health_check_timeout_s": 10,
        "graceful_shutdown_timeout_s": 20,
    }
    if options.autoscaling:
        kwargs["autoscaling_config"] = {
            "min_replicas": options.min_replicas,
            "initial_replicas": options.replicas,
            "max_replicas": options.max_replicas,
            "target_ongoing_requests": options.target_ongoing_requests,
        }
    else:
        kwargs["num_replicas"] = options.replicas
    return kwargs


def build_application(settings: ServiceSettings, options: RayServeOptions):
    """The bound Ray Serve application (``serve.run`` takes it); needs the ``ray`` extra."""
    from ray import serve

    def build_replica_app():
        # runs in the replica's constructor: the session is loaded before Ray sends it any request
        from service.app import create_app, load_detector

        detector = load_detector(settings)
        return create_app(settings, detector_factory=lambda _settings: detector)

    @serve.ingress(build_replica_app)
    class StereoRcnnDetector:
        """One replica: the FastAPI app of ``stereo-rcnn serve`` with its own onnxruntime session."""

    return serve.deployment(StereoRcnnDetector, **deployment_options(settings, options)).bind()


def required_cpus(settings: ServiceSettings, options: RayServeOptions) -> int:
    """CPUs the cluster must have for the replicas it starts with (autoscaling: the minimum, >= 1)."""
    start = max(1, options.min_replicas) if options.autoscaling else options.replicas
    return start * settings.threads


def check_cluster_cpus(available: float, settings: ServiceSettings, options: RayServeOptions) -> None:
    """Refuse a deployment that Ray could never place (it would wait forever for CPUs)."""
    need = required_cpus(settings, options)
    if math.floor(available + 1e-9) < need:
        raise ValueError(f"{need} CPUs needed ({need // settings.threads} replicas x --threads "
                         f"{settings.threads}), the Ray cluster has {available:g}; lower --replicas or --threads")


def connect(address: str | None, object_store_bytes: int, attempts: int = 3) -> None:
    """``ray.init``: a new local cluster (this machine's cores, no dashboard, a small object store)
    when ``address`` is None, else a connection to that running cluster.

    Ray gives a starting local node a fixed 30 s to register, which a heavily loaded machine can
    miss: a local start is tried ``attempts`` times. Failure is one line (ValueError), not a traceback."""
    import ray

    for attempt in range(1, attempts + 1):
        try:
            if address is None:
                ray.init(address="local", include_dashboard=False, object_store_memory=object_store_bytes,
                         logging_level=logging.WARNING)
            else:
                ray.init(address=address, logging_level=logging.WARNING)
            return
        except Exception as exc:  # Ray raises bare Exception / ConnectionError / RuntimeError here
            ray.shutdown()
            message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            if address is not None or attempt == attempts:
                where = "a local Ray cluster" if address is None else f"the Ray cluster at {address}"
                raise ValueError(f"could not start or reach {where}: {message}") from None
