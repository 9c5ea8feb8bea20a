"""Fixtures of the demo-page tests: the real service (random `tiny` model) on a loopback port."""

from __future__ import annotations

import pytest

from tests.client.helpers import live_server, random_settings


@pytest.fixture(scope="session")
def demo_url():
    with live_server(random_settings()) as url:
        yield url
