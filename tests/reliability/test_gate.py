"""service/gate.py: inference requests queue on the event loop, so few worker threads ever run the model."""

from __future__ import annotations

import asyncio
import threading
from contextlib import contextmanager

import httpx
import pytest

from service.gate import InferenceGate, Overloaded
from service.inference import Engine
from tests.client.helpers import live_server, random_settings
from tests.reliability.conftest import RENDER_BODY


async def hold(gate: InferenceGate, entered: asyncio.Event, release: asyncio.Event) -> None:
    async with gate.slot():
        entered.set()
        await release.wait()


async def until(pred, timeout_s: float = 5.0) -> None:
    """Yield to the loop until pred() holds."""
    for _ in range(int(timeout_s / 0.005)):
        if pred():
            return
        await asyncio.sleep(0.005)
    raise AssertionError("condition not reached")


def test_capacity_and_refusal():
    async def scenario():
        gate = InferenceGate(max_concurrency=1, queue_size=1, timeout_s=5.0, retry_after_s=3)
        entered, release = asyncio.Event(), asyncio.Event()
        holder = asyncio.create_task(hold(gate, entered, release))
        await entered.wait()
        waiter = asyncio.create_task(hold(gate, asyncio.Event(), release))
        await until(lambda: gate.waiting == 1)
        assert (gate.running, gate.waiting) == (1, 1)
        with pytest.raises(Overloaded, match="limit 2") as e:
            async with gate.slot():
                pass
        assert e.value.retry_after_s == 3
        release.set()
        await asyncio.gather(holder, waiter)
        assert (gate.running, gate.waiting) == (0, 0)

    asyncio.run(scenario())


def test_timeout_and_cancellation_release_their_place():
    async def scenario():
        gate = InferenceGate(max_concurrency=1, queue_size=2, timeout_s=0.05, retry_after_s=1)
        entered, release = asyncio.Event(), asyncio.Event()
        holder = asyncio.create_task(hold(gate, entered, release))
        await entered.wait()
        with pytest.raises(Overloaded, match="within 0.05 s"):
            async with gate.slot():
                pass
        gone = asyncio.create_task(hold(gate, asyncio.Event(), release))  # a client that disconnects while queued
        await until(lambda: gate.waiting == 1)
        gone.cancel()
        await asyncio.gather(gone, return_exceptions=True)
        assert (gate.running, gate.waiting) == (1, 0)
        release.set()
        await holder
        async with gate.slot():  # the place of the cancelled waiter was not leaked
            assert gate.running == 1

    asyncio.run(scenario())


def test_bad_arguments():
    with pytest.raises(ValueError):
        InferenceGate(0, 1, 1.0, 1)


def test_concurrent_requests_reuse_few_threads(monkeypatch):
    """24 renders, 12 at a time, run the model on at most 3 worker threads (without the gate: about 12)."""
    seen: set[int] = set()
    original = Engine.inference

    @contextmanager
    def recorded(self):
        seen.add(threading.get_ident())
        with original(self):
            yield

    monkeypatch.setattr(Engine, "inference", recorded)

    async def bursts(url: str) -> None:
        async with httpx.AsyncClient(base_url=url, timeout=60) as http:
            for _ in range(2):
                rs = await asyncio.gather(*(http.post("/v1/render", json=RENDER_BODY) for _ in range(12)))
                assert [r.status_code for r in rs] == [200] * 12
            assert (await http.get("/healthz")).json()["inference"]["waiting"] == 0

    with live_server(random_settings(queue_size=32)) as url:
        asyncio.run(bursts(url))
    assert 1 <= len(seen) <= 3, f"inference ran on {len(seen)} threads"
