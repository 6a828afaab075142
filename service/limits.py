"""Bounded concurrency of the /detect pipeline: a thread-pool slot limit and a bounded queue.

At most ``max_concurrent`` pipelines run at once (each in a worker thread, so the event loop keeps
answering /healthz and /metrics); at most ``max_queue`` more requests wait for a slot. A request
beyond that is refused at once with 503 and ``Retry-After`` instead of piling up memory and latency.
"""

from __future__ import annotations

from contextlib import asynccontextmanager
from typing import AsyncIterator, Callable, TypeVar

import anyio
import anyio.to_thread

from service.errors import saturated
from service.telemetry import ServiceMetrics

T = TypeVar("T")


class InferenceLimiter:
    """Admission control plus a capacity limiter for the worker threads (create inside the loop)."""

    def __init__(self, max_concurrent: int, max_queue: int, retry_after_s: int,
                 metrics: ServiceMetrics | None = None) -> None:
        self.max_concurrent = int(max_concurrent)
        self.max_queue = int(max_queue)
        self.retry_after_s = int(retry_after_s)
        self.metrics = metrics
        self._slots = anyio.CapacityLimiter(self.max_concurrent)
        self._admitted = 0  # running + waiting; only touched on the event loop thread
        self._running = 0

    @property
    def admitted(self) -> int:
        return self._admitted

    @property
    def running(self) -> int:
        return self._running

    def _publish(self) -> None:
        if self.metrics is not None:
            self.metrics.inferences_running.set(self._running)
            self.metrics.inferences_queued.set(self._admitted - self._running)

    def try_admit(self) -> None:
        """Take a place (running or queued) or raise the 503 :class:`ServiceError`; pair with :meth:`release`."""
        if self._admitted >= self.max_concurrent + self.max_queue:
            if self.metrics is not None:
                self.metrics.rejected.inc()
            raise saturated(self.retry_after_s)
        self._admitted += 1
        self._publish()

    def release(self) -> None:
        self._admitted -= 1
        self._publish()

    @asynccontextmanager
    async def admit(self) -> AsyncIterator[None]:
        """:meth:`try_admit` ... :meth:`release` around a block."""
        self.try_admit()
        try:
            yield
        finally:
            self.release()

    async def run(self, fn: Callable[..., T], *args) -> T:
        """Run ``fn(*args)`` in a worker thread once a slot is free (call inside :meth:`admit`)."""
        async with self._slots:
            self._running += 1
            self._publish()
            try:
                # not abandoned on cancel: a running inference keeps its slot until it really ends
                return await anyio.to_thread.run_sync(fn, *args)
            finally:
                self._running -= 1
                self._publish()
