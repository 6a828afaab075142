"""Bounded concurrency of the /detect pipeline: a thread-pool slot limit and a bounded queue.

At most ``max_concurrent`` pipelines run at once (each in a worker thread, so the event loop keeps
answering /healthz and /metrics); at most ``max_queue`` more requests wait for a slot. A request
beyond that is refused with 503 and ``Retry-After`` instead of piling up memory and latency (its body
is read and discarded first, :class:`service.request.middleware.AdmissionMiddleware`, so that a
client that sends it whole gets the answer).

A request whose client went away while it waited skips the work once it gets its slot (499, which
nobody receives). :meth:`InferenceLimiter.stalled` tells /readyz when the queue has been full with
nothing finishing for ``stall_s`` seconds: /detect cannot be served then, whatever the process says.
"""

from __future__ import annotations

import time
from contextlib import asynccontextmanager
from typing import AsyncIterator, Awaitable, Callable, TypeVar

import anyio
import anyio.to_thread

from service.errors import ServiceError, saturated
from service.telemetry import ServiceMetrics

T = TypeVar("T")


class InferenceLimiter:
    """Admission control plus a capacity limiter for the worker threads (create inside the loop)."""

    def __init__(self, max_concurrent: int, max_queue: int, retry_after_s: int,
                 metrics: ServiceMetrics | None = None, stall_s: float = 30.0) -> None:
        self.max_concurrent = int(max_concurrent)
        self.max_queue = int(max_queue)
        self.retry_after_s = int(retry_after_s)
        self.metrics = metrics
        self.stall_s = float(stall_s)
        self._slots = anyio.CapacityLimiter(self.max_concurrent)
        self._admitted = 0  # running + waiting; only touched on the event loop thread
        self._running = 0
        self._last_progress = time.monotonic()  # last release, or the moment the queue filled up

    @property
    def capacity(self) -> int:
        return self.max_concurrent + self.max_queue

    def stalled(self, now: float | None = None) -> bool:
        """The queue is full and no admitted request has finished for ``stall_s`` seconds."""
        now = time.monotonic() if now is None else now
        return self._admitted >= self.capacity and now - self._last_progress > self.stall_s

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
        if self._admitted >= self.capacity:
            if self.metrics is not None:
                self.metrics.rejected.inc()
            raise saturated(self.retry_after_s)
        self._admitted += 1
        if self._admitted == self.capacity:
            self._last_progress = time.monotonic()
        self._publish()

    def release(self) -> None:
        self._admitted -= 1
        self._last_progress = time.monotonic()
        self._publish()

    @asynccontextmanager
    async def admit(self) -> AsyncIterator[None]:
        """:meth:`try_admit` ... :meth:`release` around a block."""
        self.try_admit()
        try:
            yield
        finally:
            self.release()

    async def run(self, fn: Callable[..., T], *args,
                  client_gone: Callable[[], Awaitable[bool]] | None = None) -> T:
        """Run ``fn(*args)`` in a worker thread once a slot is free (call inside :meth:`admit`).

        ``client_gone`` (``Request.is_disconnected``) is asked once the slot is taken: a request
        whose client left while it queued raises the 499 :class:`ServiceError` instead of running."""
        async with self._slots:
            if client_gone is not None and await client_gone():
                if self.metrics is not None:
                    self.metrics.abandoned.inc()
                raise ServiceError(499, "client_closed_request", "the client closed the connection "
                                                                 "before an inference slot was free")
            self._running += 1
            self._publish()
            try:
                # not abandoned on cancel: a running inference keeps its slot until it really ends
                return await anyio.to_thread.run_sync(fn, *args)
            finally:
                self._running -= 1
                self._publish()


async def client_gone(request) -> bool:
    """Whether the client of a request whose body is in has closed its connection.

    uvicorn stops reading a connection once a request's body is complete, so a client's close is
    only seen after reading resumes: the first ask resumes it, a few turns of the event loop let
    the close arrive, the second ask sees it (``Request.is_disconnected`` alone answers from
    before)."""
    if await request.is_disconnected():
        return True
    for _ in range(3):
        await anyio.sleep(0)
    return await request.is_disconnected()
