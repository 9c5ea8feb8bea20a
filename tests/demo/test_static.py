"""The demo page's files are served by the service itself: no CDN, no build step, nothing outside service/static."""

from __future__ import annotations

import re

import httpx
import pytest

from service.routers.demo import STATIC_DIR


@pytest.fixture(scope="module")
def http(demo_url):
    with httpx.Client(base_url=demo_url, timeout=30) as c:
        yield c


def test_index_and_assets(http):
    r = http.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    html = r.text
    assert '<script type="module" src="static/app.js"></script>' in html
    refs = re.findall(r'(?:src|href)="([^"]+)"', html)
    assert refs, "no references found"
    for ref in refs:
        assert not re.match(r"^(https?:)?//", ref), f"external reference {ref}"
        if ref.startswith(("#", "data:")) or ref == "docs":
            continue
        assert http.get("/" + ref).status_code == 200, ref
    js = http.get("/static/app.js")
    assert js.status_code == 200 and js.headers["content-type"].startswith("text/javascript")
    assert http.get("/static/style.css").headers["content-type"].startswith("text/css")


def test_no_external_or_build_dependencies():
    js = (STATIC_DIR / "app.js").read_text()
    css = (STATIC_DIR / "style.css").read_text()
    assert not re.search(r"https?://", js + css), "the page must load nothing from outside the service"
    assert not re.search(r"^\s*import\s", js, re.MULTILINE), "one self-contained module: no imports"
    assert "@import" not in css and "url(" not in css


def test_the_page_calls_real_endpoints(http):
    js = (STATIC_DIR / "app.js").read_text()
    paths = set(http.get("/openapi.json").json()["paths"])
    for ep in ("v1/model", "v1/estimate", "v1/render"):
        assert f'"{ep}"' in js and "/" + ep in paths
    assert "/" not in paths and not any(p.startswith("/static") for p in paths)


@pytest.mark.parametrize("path", ["/static/nothing.js", "/static/%2e%2e/main.py", "/static/..%2fsettings.py",
                                  "/static/", "/static/README-section.md/x", "/static/" + "a" * 250 + ".js",
                                  "/static/" + "a" * 255 + ".js", "/static/" + "b" * 4000, "/static/x%00.js"],
                         ids=lambda p: p if len(p) < 40 else f"{p[:20]}...({len(p)} chars)")
def test_nothing_else_is_served(http, path):
    r = http.get(path)
    assert r.status_code == 404 and r.json()["error"] == "not_found"
