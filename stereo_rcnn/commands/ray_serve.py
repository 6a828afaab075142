"""``stereo-rcnn ray-serve``: the REST API on a Ray cluster (``pip install 'stereo-rcnn[ray]'``).

Without ``--address`` it starts a local Ray cluster (all of this machine's cores) and stops it again
on exit; with ``--address`` it joins a running cluster and on exit deletes only its own application.
Every option of ``stereo-rcnn serve`` applies to each replica, except ``--workers`` (replicas take
its place). ``--threads`` defaults to 1 here: Ray reserves one CPU per intra-op thread of each
replica, and one single-threaded session per core is the fastest use of a node's cores.

SIGTERM and Ctrl-C shut the application (and a cluster it started) down before exiting.
"""

from __future__ import annotations

import argparse
import signal
import threading
from types import FrameType

from stereo_rcnn.commands.serve import add_arguments as add_serve_arguments
from stereo_rcnn.commands.serve import settings_from_args
from service.ray_serve import APP_NAME, RayServeOptions, build_application, check_cluster_cpus, connect
from service.settings import ServiceSettings

DEFAULT_THREADS = 1
# the serving path moves only requests through Ray's object store: a small one, not 30% of the RAM
LOCAL_OBJECT_STORE_BYTES = 256 * 1024 * 1024


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_serve_arguments(p)
    g = p.add_argument_group("Ray")
    g.add_argument("--replicas", type=int, default=2, help="detector replicas (autoscaling: the initial number)")
    g.add_argument("--min-replicas", type=int, help="autoscaling lower bound (with --max-replicas)")
    g.add_argument("--max-replicas", type=int, help="autoscaling upper bound (with --min-replicas)")
    g.add_argument("--target-ongoing-requests", type=float, default=2.0,
                   help="autoscaling target of requests in each replica (default 2)")
    g.add_argument("--max-queued-requests", type=int, default=8,
                   help="requests waiting in Ray's proxy for a replica before 503 (default 8)")
    g.add_argument("--address", help="join this Ray cluster (host:port or ray://host:10001) "
                                      "instead of starting a local one")


def options_from_args(args: argparse.Namespace) -> tuple[ServiceSettings, RayServeOptions]:
    if args.workers is not None and args.workers != 1:
        raise ValueError("--workers does not apply to ray-serve; use --replicas")
    settings = settings_from_args(args)
    if "threads" not in settings.model_fields_set:  # neither --threads nor STEREO_RCNN_THREADS
        settings = settings.model_copy(update={"threads": DEFAULT_THREADS})
    if settings.port == 0:
        raise ValueError("--port 0 is not supported by Ray's HTTP proxy; name a port")
    options = RayServeOptions(replicas=args.replicas, min_replicas=args.min_replicas,
                              max_replicas=args.max_replicas,
                              target_ongoing_requests=args.target_ongoing_requests,
                              max_queued_requests=args.max_queued_requests, address=args.address)
    return settings, options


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


def run(args: argparse.Namespace) -> int:
    settings, options = options_from_args(args)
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
            print(f"ray-serve: {options.replicas} replica(s) of {settings.model.name} on {where}, "
                  f"http://{settings.host}:{settings.port}", flush=True)
            while not stop.event.wait(0.5):
                pass
            print("ray-serve: shutting down", flush=True)
            return 0
    finally:
        _shutdown(local)


def _shutdown(local: bool) -> None:
    import ray
    from ray import serve

    try:
        if local:
            serve.shutdown()  # the proxy, the controller and the replicas
        else:
            serve.delete(APP_NAME)  # only what this command deployed; the cluster is someone else's
    finally:
        ray.shutdown()  # for a local cluster: stops the GCS, raylet and worker processes it started
