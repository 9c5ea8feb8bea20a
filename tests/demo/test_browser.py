"""The demo page in a real browser: Debian's headless Chromium driven by Playwright, against the running service.

Loads ``/`` from a live uvicorn server (random ``tiny`` model), uploads a test photo, clicks two points, waits for
the results and checks the sun arrow, two previews and the verdicts; moves the sun (``/v1/render``); checks the
keyboard path and the messages for a 422 and a 413. Screenshots (1280x800 and phone width) go to a temporary
folder and, when ``URBANLIGHT_SCREENSHOT_DIR`` is set, there too (for a person to look at).

Needs ``chromium`` on PATH (``apt-get install chromium``; ``scripts/setup.sh --dev`` installs it) and the Python
package ``playwright`` (the ``dev`` extra; it drives that browser and never downloads one). Skipped, saying so,
only where either is missing.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pytest
from PIL import Image

from tests.client.helpers import street_photo

pytestmark = pytest.mark.slow

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
# Chromium on a closed network: no background connections, no component updates, no first-run; root needs
# --no-sandbox. Playwright's launch() always starts from a fresh temporary profile (it refuses --user-data-dir).
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic",
                 "--disable-dev-shm-usage"]


@pytest.fixture(scope="module")
def browser():
    if CHROMIUM is None:
        pytest.skip("browser test skipped: no `chromium` on PATH (Debian: apt-get install chromium; "
                    "scripts/setup.sh --dev installs it)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("browser test skipped: the Python package `playwright` is missing (pip install -e '.[dev]')")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, timeout=60_000)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture(scope="module")
def shots(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("screenshots")
    extra = os.environ.get("URBANLIGHT_SCREENSHOT_DIR")

    def save(page, name: str, full_page: bool = False) -> Path:
        path = tmp / name
        page.screenshot(path=str(path), full_page=full_page)
        if extra:
            Path(extra).mkdir(parents=True, exist_ok=True)
            shutil.copy(path, Path(extra) / name)
        return path

    return save


def _photo(tmp: Path) -> Path:
    path = tmp / "street.png"
    street_photo(640, 480, seed=0).save(path)
    return path


def test_demo_page_end_to_end(browser, demo_url, shots, tmp_path):
    host = urlparse(demo_url).netloc
    problems: list[str] = []
    outside: list[str] = []
    ctx = browser.new_context(viewport={"width": 1280, "height": 800}, accept_downloads=True)
    page = ctx.new_page()
    page.set_default_timeout(120_000)  # a loaded 2-core machine: an estimate can take tens of seconds

    def route(r):
        if urlparse(r.request.url).netloc != host and not r.request.url.startswith(("data:", "blob:")):
            outside.append(r.request.url)
            r.abort()
        else:
            r.continue_()

    page.route("**/*", route)
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type == "error" else None)

    page.goto(demo_url + "/")
    page.wait_for_function("document.getElementById('model-badge').textContent.includes('urbanlight')")
    assert "random weights" in page.text_content("#model-badge")

    # upload, two suggested points appear; two clicks replace them
    page.set_input_files("#photo", str(_photo(tmp_path)))
    page.wait_for_selector("#stage:not([hidden])")
    assert page.locator(".pt.suggested").count() == 2
    box = page.locator("#photo-img").bounding_box()
    page.mouse.click(box["x"] + 0.25 * box["width"], box["y"] + 0.85 * box["height"])
    page.mouse.click(box["x"] + 0.70 * box["width"], box["y"] + 0.50 * box["height"])
    assert page.locator(".pt").count() == 2 and page.locator(".pt.suggested").count() == 0
    page.click("#estimate")

    # results: two point cards with loaded previews and verdicts, the sun arrow, top-k, downloads, timings
    page.wait_for_function("document.querySelectorAll('.point-card img.sphere').length === 2 && "
                           "[...document.querySelectorAll('.point-card img')].every(i => i.complete && "
                           "i.naturalWidth > 0)")
    assert page.locator(".point-card img.pano").count() == 2
    verdicts = page.locator(".point-card .verdict").all_text_contents()
    assert len(verdicts) == 2 and set(verdicts) <= {"lit", "shadowed", "uncertain"}, verdicts
    assert page.is_visible("#sun-dial"), "the sun dial is not shown"
    assert page.is_visible("#sun-arrow"), "no sun arrow: the random tiny model found no sun for the test photo"
    assert "rotate(" in (page.get_attribute("#sun-arrow", "transform") or "")
    assert "sun az" in page.text_content("#dial-caption")
    assert page.locator("#topk tr").count() == 3
    assert page.is_visible("#vis-overlay")
    files = page.eval_on_selector_all("#downloads button", "bs => bs.map(b => b.dataset.file)")
    assert "sky_dome.exr" in files and "sh.json" in files and sum(f.startswith("local_") for f in files) == 2
    assert "ms on the server" in page.text_content("#timings")
    page.wait_for_timeout(200)
    desk = shots(page, "demo-1280x800.png")
    assert Image.open(desk).size == (1280, 800)

    # phone width: one column, nothing wider than the screen
    page.set_viewport_size({"width": 390, "height": 844})
    page.wait_for_timeout(200)
    assert page.evaluate("document.documentElement.scrollWidth") <= 390
    phone = shots(page, "demo-phone-390.png", full_page=True)
    assert Image.open(phone).width == 390
    page.set_viewport_size({"width": 1280, "height": 800})

    # SH download: JSON with both points
    with page.expect_download() as dl:
        page.click("#downloads button[data-file='sh.json']")
    sh = json.loads(Path(dl.value.path()).read_text())
    assert len(sh["pixels"]) == 2 and np.asarray(sh["pixels"][0]["coefficients"]).shape == (9, 3)

    # edit: type a sun position, re-render through /v1/render
    page.fill("#az", "60")
    page.fill("#el", "25")
    page.click("#render-sun")
    page.wait_for_function("document.getElementById('dome-state').textContent.startsWith('edited')")
    assert "60.0°" in page.text_content("#dial-caption")
    assert page.locator(".point-card img.sphere").count() == 2
    assert "sky_dome_edit.exr" in page.eval_on_selector_all("#downloads button", "bs => bs.map(b => b.dataset.file)")

    # the sun from date, time and place; then the sky of a second photo
    page.click("summary:has-text('Sun from date, time and place')")
    page.fill("#tz", "+02:00")
    page.click("#render-date")
    page.wait_for_function("document.getElementById('dome-state').textContent.includes('from date and place')")
    page.click("summary:has-text('Swap in the sky of another photo')")
    second = tmp_path / "street2.png"
    street_photo(400, 300, seed=5).save(second)
    page.set_input_files("#sky-photo", str(second))
    page.wait_for_function("document.getElementById('dome-state').textContent.includes('sky of street2.png')")
    assert page.locator(".point-card img.sphere").count() == 2
    shots(page, "demo-edited-1280x800.png")

    # keyboard: Tab reaches the controls, the photo and the dome; arrows + Enter add a point
    page.click("h1")
    seen = set()
    for _ in range(60):
        page.keyboard.press("Tab")
        seen.add(page.evaluate("document.activeElement.id"))
        if {"photo", "estimate", "stage", "dome", "az", "render-sun"} <= seen:
            break
    assert {"photo", "estimate", "stage", "dome", "az", "render-sun"} <= seen, seen
    # the sun moves on the dome with the arrow keys; Enter renders
    az0 = float(page.input_value("#az"))
    page.focus("#dome")
    page.keyboard.press("ArrowRight")
    assert float(page.input_value("#az")) == pytest.approx(az0 + 5)
    page.keyboard.press("Enter")
    page.wait_for_function(f"document.getElementById('dome-state').textContent.includes('az {az0 + 5:.1f}°')")
    page.focus("#stage")
    assert page.is_visible("#crosshair")
    page.keyboard.press("ArrowRight")
    page.keyboard.press("Enter")
    assert page.locator(".pt").count() == 3
    assert "Points changed" in page.text_content("#status")

    # a 422 from the service, in words
    bad = tmp_path / "not-a-photo.png"
    bad.write_text("hello, I am text")
    page.set_input_files("#photo", str(bad))
    page.wait_for_selector("#error:not([hidden])")
    msg = page.text_content("#error")
    assert "422" in msg and "not a recognised image format" in msg, msg

    # a 413: a photo over the server's 3 MB limit
    big = tmp_path / "big.png"
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (1000, 1100, 3), dtype=np.uint8)).save(big)
    assert big.stat().st_size > 3_000_000
    page.click("#error-close")
    page.set_input_files("#photo", str(big))
    page.wait_for_selector("#stage:not([hidden])")
    page.click("#estimate")
    page.wait_for_selector("#error:not([hidden])")
    msg = page.text_content("#error")
    assert "413" in msg and "too large" in msg and "accepts requests up to 2.9 MB" in msg, msg

    ctx.close()
    assert not outside, f"the page tried to load from outside the service: {outside}"
    # the 422/413 answers are logged by Chromium as failed resources; anything else is a real problem
    real = [p for p in problems if "status of 4" not in p]
    assert not real, real
