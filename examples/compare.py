"""Compare `urbanlight estimate` output for the example photos with their true lighting.

    urbanlight estimate examples/ --pixels 170,143 272,89 --out out/
    python examples/compare.py out/ [--sheet sheet.png]

For each examples/NAME.png with an output folder OUT/NAME/, prints the true sun and the estimated one (azimuth,
elevation, the angle between their directions, the irradiance), the no-sun probability, and per estimated point
its true sun visibility (from visibility/NAME.png) beside the model's verdict. ``--sheet`` also writes a contact
sheet: the photo with the points (green = truly lit, red = truly shadowed, white = no sun; the label is the verdict) and the
estimate's preview, captioned with both suns.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def angle_deg(a, b) -> float:
    dot = sum(x * y for x, y in zip(a, b)) / math.sqrt(sum(x * x for x in a) * sum(y * y for y in b))
    return math.degrees(math.acos(max(-1.0, min(1.0, dot))))


def compare(name: str, out: Path) -> dict:
    from PIL import Image

    truth = json.loads((HERE / f"{name}.json").read_text())
    est = json.loads((out / name / "sun.json").read_text())
    vis = Image.open(HERE / "visibility" / f"{name}.png").convert("L")
    g = est["global"]
    t_sun, e_sun = truth["sun"], g["sun"]
    row = {"name": name, "true_sun": t_sun, "estimated_sun": e_sun, "no_sun_probability": g["no_sun_probability"],
           "true_irradiance": truth["sun_irradiance"], "estimated_irradiance": g["sun_irradiance"],
           "angle_deg": angle_deg(t_sun["direction"], e_sun["direction"]) if t_sun and e_sun else None, "points": []}
    for p in est["pixels"]:
        x, y = int(round(p["x"])), int(round(p["y"]))
        inside = 0 <= x < vis.width and 0 <= y < vis.height
        true = ("lit" if vis.getpixel((x, y)) > 127 else "shadowed") if inside and truth["sunny"] else \
            "no sun" if inside else "outside"
        row["points"].append({"x": x, "y": y, "true": true,
                              "verdict": p["visibility_class"], "sun_visibility": p["sun_visibility"]})
    return row


def fmt_sun(s) -> str:
    return "none" if s is None else f"az {s['azimuth_deg']:7.1f}  el {s['elevation_deg']:5.1f}"


def sheet(rows: list[dict], out: Path, path: Path) -> None:
    from PIL import Image, ImageDraw

    tiles = []
    for r in rows:
        photo = Image.open(HERE / f"{r['name']}.png").convert("RGB")
        prev = Image.open(out / r["name"] / "preview.png").convert("RGB")
        prev = prev.resize((round(prev.width * photo.height / prev.height), photo.height))
        tile = Image.new("RGB", (photo.width + prev.width, photo.height + 30), "white")
        tile.paste(photo, (0, 0))
        tile.paste(prev, (photo.width, 0))
        d = ImageDraw.Draw(tile)
        for p in r["points"]:
            c = {"lit": (40, 200, 60), "shadowed": (230, 40, 40)}.get(p["true"], (250, 250, 250))
            d.ellipse((p["x"] - 5, p["y"] - 5, p["x"] + 5, p["y"] + 5), outline=c, width=3)
            d.text((p["x"] + 7, p["y"] - 6), p["verdict"], fill=c)
        ang = "" if r["angle_deg"] is None else f"  error {r['angle_deg']:.0f} deg"
        d.text((4, photo.height + 2), f"{r['name']}   true sun: {fmt_sun(r['true_sun'])}", fill="black")
        d.text((4, photo.height + 16), f"estimated: {fmt_sun(r['estimated_sun'])}{ang}   "
                                        f"p(no sun) {r['no_sun_probability']:.2f}", fill="black")
        tiles.append(tile)
    w = max(t.width for t in tiles)
    img = Image.new("RGB", (w, sum(t.height for t in tiles)), "white")
    y = 0
    for t in tiles:
        img.paste(t, (0, y))
        y += t.height
    if path.suffix.lower() in (".jpg", ".jpeg"):
        img.save(path, quality=85, optimize=True)
    else:
        img.save(path, optimize=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path, help="the --out folder of `urbanlight estimate examples/ ...`")
    ap.add_argument("--sheet", type=Path, help="also write a contact sheet PNG here")
    a = ap.parse_args(argv)
    names = sorted(p.stem for p in HERE.glob("*.json") if (a.out / p.stem / "sun.json").is_file())
    if not names:
        print(f"no estimate of an example photo in {a.out} (run urbanlight estimate examples/ --out {a.out})",
              file=sys.stderr)
        return 2
    rows = [compare(n, a.out) for n in names]
    for r in rows:
        ang = "" if r["angle_deg"] is None else f"   angle {r['angle_deg']:5.1f} deg"
        print(f"{r['name']}\n  true sun       {fmt_sun(r['true_sun'])}   irradiance {r['true_irradiance']:.2f}")
        e_irr = r["estimated_irradiance"]
        print(f"  estimated sun  {fmt_sun(r['estimated_sun'])}   irradiance "
              f"{'none' if e_irr is None else format(e_irr, '.2f')}{ang}   p(no sun) {r['no_sun_probability']:.2f}")
        for p in r["points"]:
            print(f"  point ({p['x']}, {p['y']}): true {p['true']:8s}  verdict {p['verdict']:9s} "
                  f"(sun visibility {p['sun_visibility']:.2f})")
    if a.sheet:
        sheet(rows, a.out, a.sheet)
        print(f"contact sheet: {a.sheet}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
