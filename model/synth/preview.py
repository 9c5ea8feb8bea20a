"""Contact sheet of a dataset for a person to look at: photos with a sun arrow, sky dome, probes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

__all__ = ["contact_sheet"]


def _tm(h: np.ndarray) -> np.ndarray:
    x = np.clip(np.nan_to_num(h), 0, None)
    x = x / (1 + x)
    return (np.clip(x, 0, 1) ** (1 / 2.2) * 255).astype(np.uint8)


def _sun_arrow(draw, meta, W, H):
    from model.synth.camera import Camera, project

    if not meta.get("sunny") or not meta.get("sun"):
        draw.text((6, 4), "no sun", fill=(255, 80, 80))
        return
    el, az = math.radians(meta["sun"]["elevation_deg"]), math.radians(meta["sun"]["azimuth_deg"])
    s = np.array([math.cos(el) * math.sin(az), math.cos(el) * math.cos(az), math.sin(el)])
    c = meta["camera"]
    cam = Camera(c["fov_h_deg"], c["pitch_deg"], c["height_m"], W, H)
    cx, cy = W / 2, H / 2
    _, fwd, _ = cam.basis()
    if s @ fwd > 0.05:
        x, y = project(cam, cam.origin + 1000 * s)
    else:
        x, y = cx + 1e4 * math.sin(az), cy - 1e4 * math.sin(el)
    dx, dy = x - cx, y - cy
    L = math.hypot(dx, dy)
    if L > 1e-6:
        sc = min(1.0, 0.45 * min(W, H) / L) if not (0 <= x < W and 0 <= y < H) else 1.0
        x, y = cx + dx * sc, cy + dy * sc
    draw.line([(cx, cy), (x, y)], fill=(255, 230, 0), width=2)
    draw.ellipse([x - 5, y - 5, x + 5, y + 5], outline=(255, 230, 0), width=2)
    draw.text((6, 4), f"sun az {meta['sun']['azimuth_deg']:.0f} el {meta['sun']['elevation_deg']:.0f}",
              fill=(255, 230, 0))


def contact_sheet(dataset: Path, png: str | Path, n: int = 12, cols: int = 4) -> None:
    """Write a PNG with up to ``n`` samples of ``dataset`` (photo + sun arrow + pixels, sky dome, 2 probes)."""
    from PIL import Image, ImageDraw

    from model.exr import read_exr

    dirs = sorted(p for p in Path(dataset).iterdir() if p.is_dir() and (p / "meta.json").is_file())
    if len(dirs) > n:
        idx = np.linspace(0, len(dirs) - 1, n).round().astype(int)
        dirs = [dirs[i] for i in idx]
    W, H = 320, 240
    tile_h = H + 80 + 80
    rows = max(1, math.ceil(len(dirs) / cols))
    sheet = Image.new("RGB", (cols * W, rows * tile_h), (30, 30, 30))
    for k, d in enumerate(dirs):
        meta = json.loads((d / "meta.json").read_text())
        img = Image.open(d / "image.png").convert("RGB").resize((W, H))
        dr = ImageDraw.Draw(img)
        for (x, y), v in zip(meta["pixels"], meta["pixel_sun_visible"]):
            col = (0, 255, 0) if v else (255, 0, 255)
            dr.rectangle([x - 3, y - 3, x + 3, y + 3], outline=col)
        _sun_arrow(dr, meta, W, H)
        dr.text((6, H - 14), d.name, fill=(255, 255, 255))
        sky = Image.fromarray(_tm(read_exr(d / "sky.exr"))).resize((W, 80), Image.NEAREST)
        probes = []
        for i in range(2):
            p = d / f"local_{i}.exr"
            probes.append(Image.fromarray(_tm(read_exr(p))).resize((W // 2, 80)) if p.exists() else
                          Image.new("RGB", (W // 2, 80)))
        x0, y0 = (k % cols) * W, (k // cols) * tile_h
        sheet.paste(img, (x0, y0))
        sheet.paste(sky, (x0, y0 + H))
        sheet.paste(probes[0], (x0, y0 + H + 80))
        sheet.paste(probes[1], (x0 + W // 2, y0 + H + 80))
    Path(png).parent.mkdir(parents=True, exist_ok=True)
    sheet.save(str(png))
