"""Fixtures of the client tests: the real service (random `tiny` model) on a loopback port, a test photo."""

from __future__ import annotations

import pytest

from tests.client.helpers import live_server, photo_bytes, random_settings


@pytest.fixture(scope="session")
def server_url():
    with live_server(random_settings()) as url:
        yield url


@pytest.fixture(scope="session")
def photo() -> bytes:
    return photo_bytes(400, 300, seed=1)
