"""Fixtures of the CLI tests: a folder of test photos (two good, one unreadable), the real service."""

from __future__ import annotations

import pytest

from tests.client.helpers import live_server, random_settings, street_photo


@pytest.fixture(scope="session")
def photos(tmp_path_factory):
    d = tmp_path_factory.mktemp("photos")
    for i, name in enumerate(("a", "b")):
        street_photo(320, 240, seed=i).save(d / f"{name}.png")
    (d / "d_bad.jpg").write_text("this is not a JPEG")
    (d / "notes.txt").write_text("not a photo: ignored in a folder")
    return d


@pytest.fixture(scope="session")
def server_url():
    with live_server(random_settings()) as url:
        yield url
