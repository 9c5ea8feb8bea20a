"""The service's one admission controller: inference requests wait on the event loop, holding no worker thread.

FastAPI runs the plain-``def`` inference routes in its threadpool. If they queued there, a busy server would spread its inference calls over as many threads as requests wait, and every thread that has run
the model keeps its own allocator arena and thread-local torch buffers (5-11 MB each with the shipped weights): RSS
would creep up with the number of clients. The gate is an async dependency of ``/v1/estimate`` and ``/v1/render``
(after the body is read, before the route): at most ``max_concurrency`` requests pass at once, ``queue_size`` more
wait on the event loop for at most ``queue_timeout_s``, the rest get :class:`Overloaded` (a 503 with Retry-After).
The threadpool then sees only the requests that run, and reuses the same few threads for them. The time a request
waited is recorded as ``request.state.queue_ms`` (the answers' ``timing_ms.queue``).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import Request

from service.settings import Settings

__all__ = ["Overloaded", "InferenceGate", "inference_gate"]


class Overloaded(Exception):
    """All inference slots and queue places are taken, or no slot came free in time (HTTP 503 + Retry-After)."""

    def __init__(self, message: str, retry_after_s: int):
        super().__init__(message)
        self.retry_after_s = retry_after_s


class InferenceGate:
    """At most ``max_concurrency`` holders, ``queue_size`` waiters; the rest are refused at once. Event loop only."""

    def __init__(self, max_concurrency: int, queue_size: int, timeout_s: float, retry_after_s: int):
        if max_concurrency < 1 or queue_size < 0:
            raise ValueError(f"max_concurrency must be >= 1 and queue_size >= 0, got {max_concurrency}, {queue_size}")
        self.capacity = max_concurrency + queue_size
        self.timeout_s = timeout_s
        self.retry_after_s = retry_after_s
        self._sem = asyncio.Semaphore(max_concurrency)
        self._admitted = 0
        self._running = 0

    @classmethod
    def from_settings(cls, s: Settings) -> InferenceGate:
        return cls(s.max_concurrency, s.queue_size, s.queue_timeout_s, s.retry_after_s)

    @property
    def running(self) -> int:
        return self._running

    @property
    def waiting(self) -> int:
        return self._admitted - self._running

    @asynccontextmanager
    async def slot(self) -> AsyncIterator[None]:
        """Wait for a place (raises Overloaded when the queue is full or after ``timeout_s``)."""
        if self._admitted >= self.capacity:
            raise Overloaded(f"server busy: {self._running} requests running and {self.waiting} queued "
                             f"(limit {self.capacity}); retry later", self.retry_after_s)
        self._admitted += 1
        try:
            try:
                async with asyncio.timeout(self.timeout_s):
                    await self._sem.acquire()
            except TimeoutError:
                raise Overloaded(f"server busy: no inference slot within {self.timeout_s:g} s; retry later",
                                 self.retry_after_s) from None
            self._running += 1
            try:
                yield
            finally:
                self._running -= 1
                self._sem.release()
        finally:
            self._admitted -= 1


async def inference_gate(request: Request) -> AsyncIterator[None]:
    """FastAPI dependency (``Depends(inference_gate, scope="function")``): hold a place of the app's gate."""
    t0 = time.perf_counter()
    async with request.app.state.gate.slot():
        request.state.queue_ms = (time.perf_counter() - t0) * 1e3
        yield
