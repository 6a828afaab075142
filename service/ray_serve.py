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
import os
import signal
import threading
import time
from dataclasses import dataclass
from types import FrameType
from typing import Any, Callable

from service.request import decoder_env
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


def deployment_options(settings: ServiceSettings, options: RayServeOptions) -> dict[str, Any]:
    """Keyword arguments of ``serve.deployment``: one CPU per onnxruntime intra-op thread per replica."""
    # replicas may run on other nodes, and OpenCV reads its decoder limits from the environment at import
    env_vars = decoder_env.decoder_env_vars(settings.max_pixels, settings.max_side)
    kwargs: dict[str, Any] = {
        "name": DEPLOYMENT_NAME,
        "ray_actor_options": {"num_cpus": settings.threads, "runtime_env": {"env_vars": env_vars}},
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


# the serving path moves only requests through Ray's object store: a small one, not 30% of the RAM
LOCAL_OBJECT_STORE_BYTES = 256 * 1024 * 1024


class _StopSignal:
    """SIGTERM and SIGINT set an event that the main thread waits on (then it shuts down cleanly)."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self._previous = {}

    def __enter__(self) -> "_StopSignal":
        for sig in (signal.SIGTERM, signal.SIGINT):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, _frame: FrameType | None) -> None:
        self.event.set()

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def serve_on_ray(settings: ServiceSettings, options: RayServeOptions, announce: Callable[[str], None] = print) -> None:
    """Deploy the application and serve until SIGTERM or Ctrl-C, then shut it (and a local cluster
    started here: ``options.address`` None) down. ``announce`` gets the one-line "serving" and
    "shutting down" messages."""
    if not settings.model.is_file():
        raise FileNotFoundError(f"model file not found: {settings.model} (use --model or STEREO_RCNN_MODEL)")
    from service.app import load_detector

    # a file the backend cannot load fails here, in one line, not as replicas dying one after another
    load_detector(settings.model_copy(update={"threads": 1}))
    import ray
    from ray import serve

    local = options.address is None
    connect(options.address, LOCAL_OBJECT_STORE_BYTES)
    try:
        # after ray.init, which installs its own SIGTERM handler (sys.exit)
        with _StopSignal() as stop:
            check_cluster_cpus(ray.cluster_resources().get("CPU", 0.0), settings, options)
            serve.start(http_options={"host": settings.host, "port": settings.port})
            try:
                serve.run(build_application(settings, options), name=APP_NAME, route_prefix="/")
            except Exception as exc:  # a replica that cannot load its model: the deployment fails
                first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                raise ValueError(f"the deployment did not start: {first}") from None
            where = "a local Ray cluster" if local else f"the Ray cluster at {options.address}"
            announce(f"ray-serve: {options.replicas} replica(s) of {settings.model.name} on {where}, "
                     f"http://{settings.host}:{settings.port}")
            while not stop.event.wait(0.5):
                pass
            announce("ray-serve: shutting down")
    finally:
        _shutdown(local)


# SIGTERM to gone: the drain of Serve gets this long, then the cluster's processes are stopped, and
# what is still alive at SHUTDOWN_S is killed (Kubernetes and systemd wait about 10 s before SIGKILL)
SERVE_DRAIN_S = 4.0
SHUTDOWN_S = 8.0


def _shutdown(local: bool) -> None:
    """Stop what this command started, within :data:`SHUTDOWN_S`: a local cluster's Serve
    application, proxy, controller, raylet and workers; for a joined cluster, only its application."""
    import ray
    from ray import serve

    from service.process_tree import descendants, stop

    deadline = time.monotonic() + SHUTDOWN_S
    started = list(descendants(os.getpid())) if local else []
    # Serve's drain waits for the replicas' graceful timeout: bounded here, the cluster goes anyway
    _run_for(serve.shutdown if local else lambda: serve.delete(APP_NAME), SERVE_DRAIN_S)
    _run_for(ray.shutdown, deadline - time.monotonic())  # a local cluster: its GCS, raylet and workers
    stop(started, deadline)


def _run_for(step: Callable[[], None], seconds: float) -> None:
    """Run ``step`` in a daemon thread and wait at most ``seconds`` for it (its errors are logged)."""
    def guarded() -> None:
        try:
            step()
        except Exception as exc:  # shutting down: report and go on with the next step
            logging.getLogger(__name__).warning("ray-serve shutdown step failed: %s", exc)

    worker = threading.Thread(target=guarded, daemon=True)
    worker.start()
    worker.join(max(0.0, seconds))
