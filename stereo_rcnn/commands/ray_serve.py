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

from stereo_rcnn.commands.serve import add_arguments as add_serve_arguments
from stereo_rcnn.commands.serve import settings_from_args
from service.ray_serve import RayServeOptions, serve_on_ray
from service.settings import ServiceSettings

DEFAULT_THREADS = 1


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


def run(args: argparse.Namespace) -> int:
    settings, options = options_from_args(args)
    serve_on_ray(settings, options, announce=lambda line: print(line, flush=True))
    return 0
