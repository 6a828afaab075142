"""Prometheus metrics of one app, on its own ``CollectorRegistry`` (never the process-global one).

A per-app registry lets tests build many apps in one process and keeps each app's numbers its own.
With ``--workers N`` each worker process has its own registry: /metrics then reports the worker
that answered (scrape per process, or run one worker per container).
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info
from prometheus_client.exposition import CONTENT_TYPE_LATEST, generate_latest

# Stage latencies span ~1 ms (decode of a small image) to seconds (a big model on a busy CPU).
_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
STAGES = ("receive", "decode", "preprocess", "network", "estimate", "align", "total")


class ServiceMetrics:
    """The service's collectors. ``stage_seconds`` is labelled by /detect stage."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter("stereo_rcnn_requests", "HTTP requests by route and status",
                                ("method", "route", "status"), registry=r)
        self.request_seconds = Histogram("stereo_rcnn_request_duration_seconds",
                                         "HTTP request latency by route", ("route",),
                                         buckets=_BUCKETS_S, registry=r)
        self.stage_seconds = Histogram("stereo_rcnn_stage_duration_seconds",
                                       "/detect latency per pipeline stage", ("stage",),
                                       buckets=_BUCKETS_S, registry=r)
        self.in_flight = Gauge("stereo_rcnn_requests_in_flight", "HTTP requests being processed",
                               registry=r)
        self.inferences_running = Gauge("stereo_rcnn_inferences_running",
                                        "/detect pipelines running in the thread pool", registry=r)
        self.inferences_queued = Gauge("stereo_rcnn_inferences_queued",
                                       "/detect requests admitted and waiting for a slot", registry=r)
        self.rejected = Counter("stereo_rcnn_saturated_rejections",
                                "/detect requests refused with 503 because the queue was full", registry=r)
        self.abandoned = Counter("stereo_rcnn_abandoned_requests",
                                 "/detect requests skipped because the client left while queued", registry=r)
        self.objects = Counter("stereo_rcnn_objects_detected", "3D boxes solved by /detect (objects, uncertain and duplicates)", registry=r)
        self.model_loaded = Gauge("stereo_rcnn_model_loaded", "1 once the model session is ready",
                                  registry=r)
        self.model_info = Info("stereo_rcnn_model", "the served model", registry=r)
        for stage in STAGES:  # export every stage series from the start, at zero
            self.stage_seconds.labels(stage=stage)

    def observe_timing(self, timing_ms: dict[str, float]) -> None:
        for stage, ms in timing_ms.items():
            if stage in STAGES:
                self.stage_seconds.labels(stage=stage).observe(ms / 1e3)

    def render(self) -> tuple[bytes, str]:
        """(body, content type) of the Prometheus text exposition."""
        return generate_latest(self.registry), CONTENT_TYPE_LATEST
