"""Take the README's demo-page screenshot: the shipped weights on an example photo, in headless Chromium.

    .venv/bin/python docs/screenshot.py [--photo examples/sunny_street.png] [--points 170,143 272,89] [--out docs/demo.png]

Starts the service (shipped weights, default settings) on a free loopback port, opens the demo page at 1280x800,
uploads the photo, clicks the points (photo pixel coordinates), presses *Estimate lighting*, waits for the
results and saves the screenshot. Needs ``chromium`` on PATH and the ``playwright`` package (``setup.sh --dev``);
Playwright drives that browser and downloads none.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run", "--disable-dev-shm-usage"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--photo", type=Path, default=ROOT / "examples/sunny_street.png")
    ap.add_argument("--points", nargs="+", default=["170,143", "272,89"], metavar="X,Y")
    ap.add_argument("--out", type=Path, default=ROOT / "docs/demo.png")
    a = ap.parse_args(argv)
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        sys.exit("no chromium on PATH (apt-get install chromium)")
    from PIL import Image
    from playwright.sync_api import sync_playwright

    from service.settings import Settings
    from tests.client.helpers import live_server

    w, h = Image.open(a.photo).size
    pts = [tuple(float(v) for v in p.split(",")) for p in a.points]
    with live_server(Settings(), timeout_s=300) as url, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=ARGS, timeout=60_000)
        page = browser.new_context(viewport={"width": 1280, "height": 800}).new_page()
        page.set_default_timeout(300_000)
        page.goto(url + "/")
        page.wait_for_function("document.getElementById('model-badge').textContent.includes('urbanlight')")
        page.set_input_files("#photo", str(a.photo))
        page.wait_for_selector("#stage:not([hidden])")
        box = page.locator("#photo-img").bounding_box()
        for x, y in pts:
            page.mouse.click(box["x"] + (x + 0.5) / w * box["width"], box["y"] + (y + 0.5) / h * box["height"])
        page.click("#estimate")
        page.wait_for_function(f"document.querySelectorAll('.point-card img.sphere').length === {len(pts)} && "
                               "[...document.querySelectorAll('.point-card img')].every(i => i.complete && "
                               "i.naturalWidth > 0)")
        page.wait_for_timeout(300)
        page.screenshot(path=str(a.out))
        browser.close()
    print(f"screenshot: {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
