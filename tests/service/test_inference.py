"""service/inference.py: admission control (bounded concurrency + queue) and the LRU feature cache."""

from __future__ import annotations

import threading
import time

import pytest

from service.inference import Admission, FeatureCache, Overloaded


class TestAdmission:
    def test_capacity(self):
        a = Admission(max_concurrency=1, queue_size=1, timeout_s=5.0, retry_after_s=3)
        entered = threading.Event()
        release = threading.Event()
        done = []

        def holder():
            with a.slot():
                entered.set()
                release.wait(5)

        def waiter():
            with a.slot():
                done.append(True)

        t1 = threading.Thread(target=holder)
        t1.start()
        entered.wait(5)
        t2 = threading.Thread(target=waiter)
        t2.start()
        for _ in range(100):
            if a.waiting == 1:
                break
            time.sleep(0.01)
        assert (a.running, a.waiting) == (1, 1)
        with pytest.raises(Overloaded) as e, a.slot():  # one running + one queued = full
            pass
        assert e.value.retry_after_s == 3
        release.set()
        t1.join(5)
        t2.join(5)
        assert done == [True] and (a.running, a.waiting) == (0, 0)

    def test_queue_timeout(self):
        a = Admission(max_concurrency=1, queue_size=2, timeout_s=0.05, retry_after_s=1)
        with a.slot(), pytest.raises(Overloaded, match="within"), a.slot():
            pass
        assert (a.running, a.waiting) == (0, 0)

    def test_exception(self):
        with pytest.raises(ValueError):
            Admission(0, 1, 1.0, 1)


class TestFeatureCache:
    def test_lru(self):
        c = FeatureCache(2)
        c.put(("a",), 1)
        c.put(("b",), 2)
        assert c.get(("a",)) == 1  # a is now most recent
        c.put(("c",), 3)
        assert c.get(("b",)) is None and c.get(("a",)) == 1 and c.get(("c",)) == 3 and len(c) == 2

    def test_disabled(self):
        c = FeatureCache(0)
        c.put(("a",), 1)
        assert c.get(("a",)) is None
