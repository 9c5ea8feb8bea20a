"""service/inference.py: the LRU feature cache (admission is service/gate.py's: tests/reliability/test_gate.py)."""

from __future__ import annotations

from service.inference import FeatureCache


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
