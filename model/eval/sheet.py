"""The evaluation's contact sheet: photos, predicted vs true domes and probes, tone-mapped for a person to look at."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw
from torch import Tensor

from model.lighting.panorama import dir_to_pixel
from model.lighting.tonemap import display_tonemap

__all__ = ["write_contact_sheet"]


def _png(H: Tensor, scale: int) -> Image.Image:
    a = (display_tonemap(H).permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)
    im = Image.fromarray(a)
    return im.resize((im.width * scale, im.height * scale), Image.NEAREST)


def _mark_sun(dr: ImageDraw.ImageDraw, x0: int, y0: int, sun_dir: Tensor, scale: int, colour) -> None:
    row, col = dir_to_pixel(sun_dir[None], 32)
    cx, cy = x0 + (int(col) + 0.5) * scale, y0 + (int(row) + 0.5) * scale
    dr.ellipse([cx - 7, cy - 7, cx + 7, cy + 7], outline=(0, 0, 0), width=3)
    dr.ellipse([cx - 6, cy - 6, cx + 6, cy + 6], outline=colour, width=2)


def write_contact_sheet(path: Path, rows: list[dict]) -> None:
    """Per sample: the photo (probe 0 circled) | the true dome and each predictor's dome (true sun: green circle,
    predicted sun: red circle) | the model's and the true probe 0. HDR shown with :func:`display_tonemap`."""
    if not rows:
        return
    keys = list(rows[0]["pred"])
    scale, cw, dome_h, probe_h, pad, cap = 2, 256, 64, 128, 6, 14
    row_h = max(240, (1 + len(keys)) * (dome_h + cap), 2 * (probe_h + cap)) + pad
    sheet = Image.new("RGB", (320 + 2 * cw + 4 * pad, len(rows) * row_h + pad), (24, 24, 24))
    dr = ImageDraw.Draw(sheet)
    for r, row in enumerate(rows):
        y0 = r * row_h + pad
        photo = (row["image"].permute(1, 2, 0).numpy() * 255 + 0.5).clip(0, 255).astype(np.uint8)
        sheet.paste(Image.fromarray(photo), (pad, y0))
        x, y = float(row["xy"][0]) + pad, float(row["xy"][1]) + y0
        dr.ellipse([x - 5, y - 5, x + 5, y + 5], outline=(255, 40, 40), width=2)
        label = f"{row['name']}  {'sunny' if row['sunny'] else 'no sun'}"
        dr.rectangle([pad, y0, pad + 7 * len(label), y0 + 13], fill=(0, 0, 0))
        dr.text((pad + 2, y0 + 1), label, fill=(255, 255, 0))
        x1 = 320 + 2 * pad
        domes = [("true dome", row["dome_gt"], row["sun_dir"] if row["sunny"] else None, (40, 255, 40))]
        domes += [(f"{k} dome{'' if p['has_sun'] else ' (no sun)'}", p["dome"], p["sun_dir"] if p["has_sun"] else None,
                   (255, 40, 40)) for k, p in row["pred"].items()]
        for j, (text, D, sun, colour) in enumerate(domes):
            yy = y0 + j * (dome_h + cap)
            dr.text((x1, yy), text, fill=(220, 220, 220))
            sheet.paste(_png(D, scale), (x1, yy + cap))
            if sun is not None:
                _mark_sun(dr, x1, yy + cap, sun, scale, colour)
        x2 = x1 + cw + pad
        probes = [("model probe 0", row["pred"]["model"]["probe"]),
                  (f"true probe 0 ({'lit' if row['probe_vis'] else 'shadowed'})", row["probe_gt"])]
        for j, (text, P) in enumerate(probes):
            yy = y0 + j * (probe_h + cap)
            dr.text((x2, yy), text, fill=(220, 220, 220))
            sheet.paste(_png(P, scale), (x2, yy + cap))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path)
