"""``urbanlight``: the command-line tool (entry point ``service.cli:main`` in pyproject.toml).

    urbanlight serve [--host H] [--port P] [--weights FILE | --random-weights]
    urbanlight estimate PHOTO_OR_FOLDER... [--pixels X,Y ...] [--quality MODE] --out DIR [--url URL] [--shard K/N]
    urbanlight render --codes FILE (--sun AZ,EL | --no-sun | --datetime T --lat LAT --lon LON --heading H) --out DIR
    urbanlight info [--url URL]

``estimate``, ``render`` and ``info`` run the model in-process (no server; the same code as the HTTP routes, over
``model.LightingModel``) unless ``--url`` names a running service, which they then use through
:class:`service.client.Client`. Both ways write the same files.

Exit codes: 0 success; 1 some inputs failed (unreadable photo, point outside the image, ...: the others are still
done); 2 bad arguments; 3 no model or no service (missing or corrupt checkpoint, service unreachable).
Heavy imports (torch, the model) happen only when a command runs, so ``--help`` is instant.
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import io
import json
import math
import os
import re
import shutil
import sys
from collections import Counter
from pathlib import Path
from typing import Any

__all__ = ["main", "build_parser", "parse_shard", "parse_xy", "collect_photos", "output_names", "shard_items",
           "EXIT_OK", "EXIT_FAILED", "EXIT_USAGE", "EXIT_UNAVAILABLE"]

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_UNAVAILABLE = 0, 1, 2, 3
IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".webp", ".bmp", ".tif", ".tiff"}
"""Files taken from a folder (files named on the command line are taken whatever their extension)."""
MANIFEST = "manifest.json"
"""Written last into each photo's output folder: a folder with it is complete (resume skips it)."""
PREVIEW_ROWS = 12
"""Points drawn in a preview PNG (all of them get EXR files)."""
FRAME = ("lighting frame (SPEC §2.1): z up (gravity), y = camera forward projected on the horizontal plane, "
         "x = camera right; azimuth 0 = ahead, +90 = right, in (-180, 180]; panoramas equirectangular, row 0 at "
         "the zenith, camera-forward at the centre; linear HDR relative to the photo's exposure")
SH_BASIS = ("order 2, 9x3: row k = l(l+1)+m, column RGB; L_k = integral of L Y_k over the sphere, orthonormal real "
            "basis without Condon-Shortley phase, in our frame; 'threejs': 27 floats in three.js's frame (x, z, -y) "
            "for THREE.SphericalHarmonics3.fromArray / THREE.LightProbe")
_EXIT_HELP = ("exit codes: 0 ok; 1 some inputs failed (the others are done); 2 bad arguments; "
              "3 no model or no service (checkpoint missing or corrupt, service unreachable)")
_NEG = re.compile(r"^-\d+$|^-\d*\.\d+$|^-?[\d.]+(e[-+]?\d+)?,-?[\d.]+(e[-+]?\d+)?$", re.IGNORECASE)


class UsageError(Exception):
    """A bad argument found after parsing (exit 2)."""


class Unavailable(Exception):
    """No model or no service (exit 3)."""


# ---------------------------------------------------------------------------------------------------- arguments
def parse_xy(text: str) -> tuple[float, float]:
    """'X,Y' -> (x, y), finite numbers (an argparse type)."""
    parts = text.replace(" ", "").split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        x, y = float(parts[0]), float(parts[1])
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected two numbers X,Y (e.g. 400,610)") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise argparse.ArgumentTypeError(f"{text!r}: coordinates must be finite")
    return x, y


def parse_shard(text: str) -> tuple[int, int]:
    """'K/N' -> (k, n) with 0 <= k < n (as ``python -m model.synth --shard``); photo i is in shard i % n."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text or "")
    if not m:
        raise argparse.ArgumentTypeError(f"{text!r}: expected K/N, e.g. 0/4 (shards 0/4 .. 3/4)")
    k, n = int(m.group(1)), int(m.group(2))
    if not (n >= 1 and 0 <= k < n):
        raise argparse.ArgumentTypeError(f"{text!r}: need 0 <= K < N (shards are numbered from 0)")
    return k, n


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a whole number") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: must be at least 1")
    return v


class _Parser(argparse.ArgumentParser):
    def __init__(self, *a, **kw):
        kw.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(*a, **kw)
        # Let "--sun -90,20" and "--pixels -0.5,3" through as values, not options (Python < 3.13 needs this).
        self._negative_number_matcher = _NEG


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="urbanlight", description="Outdoor lighting from one urban photo (SOLD-Net re-implementation): "
                "serve the HTTP API, or estimate and edit lighting from the command line.", epilog=_EXIT_HELP)
    p.add_argument("--version", action="store_true", help="print the version and exit")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    model = _Parser(add_help=False)
    g = model.add_argument_group("model (in-process, when no --url is given)")
    g.add_argument("--weights", type=Path, default=None,
                   help="checkpoint .pt (default: URBANLIGHT_WEIGHTS, else the shipped weights)")
    g.add_argument("--random-weights", action="store_true", help="random weights of --preset (plumbing tests)")
    g.add_argument("--preset", default=None, help="preset of --random-weights (default tiny)")
    g.add_argument("--seed", type=int, default=None, help="seed of --random-weights (default 0)")
    g.add_argument("--device", default=None, help="torch device (default cpu)")
    g.add_argument("--threads", type=_positive_int, default=None, help="torch threads (default: torch's choice)")
    remote = _Parser(add_help=False)
    g = remote.add_argument_group("service (instead of the in-process model)")
    g.add_argument("--url", default=os.environ.get("URBANLIGHT_URL") or None,
                   help="base URL of a running service, e.g. http://127.0.0.1:8000 (default: URBANLIGHT_URL; "
                        "none = in-process)")
    g.add_argument("--timeout", type=float, default=300.0, help="seconds to wait for each answer (default 300)")
    g.add_argument("--retries", type=int, default=3, help="retries after connection errors or a 503 (default 3)")

    s = sub.add_parser("serve", help="start the HTTP service (API + demo page at /)", epilog=_EXIT_HELP,
                       description="Start the HTTP service: the API under /v1, the demo page at /, docs at /docs. "
                       "One model per process: scale by running replicas behind a load balancer, not workers.")
    s.add_argument("--host", default="127.0.0.1", help="interface to listen on (default 127.0.0.1; 0.0.0.0 = all)")
    s.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    s.add_argument("--weights", type=Path, default=None,
                   help="checkpoint .pt (default: URBANLIGHT_WEIGHTS, else the shipped weights)")
    s.add_argument("--random-weights", action="store_true", help="serve random weights of --preset (testing)")
    s.add_argument("--preset", default=None, help="preset of --random-weights (default tiny)")
    s.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"])

    e = sub.add_parser(
        "estimate", parents=[model, remote], help="lighting of photos: EXR panoramas, SH, sun, visibility, previews",
        description="Estimate the lighting of photos (files or folders of JPEG/PNG/WebP). For each photo, writes "
        "OUT/NAME/: sky_dome.exr (128x32), local_X_Y.exr (128x64 per --pixels point), sh.json, sun.json "
        "(sun, candidates, codes for `urbanlight render`), visibility.png (320x240 network grid, 255 = lit), "
        "preview.png and manifest.json (written last). A photo whose folder is complete for the same "
        "photo, points, mode and model is skipped, so an interrupted run resumes where it stopped.",
        epilog="examples:\n  urbanlight estimate street.jpg --pixels 400,610 1210,540 --out out/\n"
               "  urbanlight estimate photos/ --out out/ --shard 0/4          # job 0 of 4\n"
               "  urbanlight estimate photos/ --out out/ --url http://gpu-box:8000\n\n" + _EXIT_HELP)
    e.add_argument("photos", nargs="+", type=Path, metavar="PHOTO", help="photo files and/or folders of photos")
    e.add_argument("--pixels", nargs="+", type=parse_xy, default=[], metavar="X,Y",
                   help="points in the photo's pixel coordinates (x right, y down, integers = pixel centres), "
                        "the same for every photo; none = global lighting only")
    e.add_argument("--out", type=Path, required=True, help="output folder (one subfolder per photo)")
    e.add_argument("--quality", default=None, help="quality mode (`urbanlight info` lists them; default: the default)")
    e.add_argument("--fit", default="resize", choices=["resize", "crop", "pad"],
                   help="how a non-4:3 photo is fitted (default resize)")
    e.add_argument("--top-k", type=_positive_int, default=None, help="sun candidates to list (1-16, default 3)")
    e.add_argument("--shard", type=parse_shard, default=(0, 1), metavar="K/N",
                   help="do only photos i with i %% N == K of the sorted list (0 <= K < N), for job arrays")
    e.add_argument("--recursive", action="store_true", help="also take photos in subfolders")
    e.add_argument("--force", action="store_true", help="redo photos whose output is already complete")
    e.add_argument("--quiet", action="store_true", help="no progress bar")

    r = sub.add_parser(
        "render", parents=[model, remote], help="re-render estimated lighting under a new sun",
        description="Decode the lighting codes of an estimate (sun.json of `urbanlight estimate`, estimate.json of "
        "the demo page, or an API answer) under a new sun. Writes OUT/: sky_dome.exr, local_X_Y.exr (one per "
        "point of the estimate), sh.json, sun.json and preview.png.",
        epilog="examples:\n  urbanlight render --codes out/street/sun.json --sun 60,25 --out edit/\n"
               "  urbanlight render --codes out/street --sun=-90,10 --out edit/\n"
               "  urbanlight render --codes out/street/sun.json --datetime 2024-06-21T17:00+02:00 "
               "--lat 48.85 --lon 2.35 --heading 270 --out edit/\n\n" + _EXIT_HELP)
    r.add_argument("--codes", type=Path, required=True, metavar="FILE",
                   help="JSON with the codes (or a folder of `urbanlight estimate` holding sun.json)")
    how = r.add_mutually_exclusive_group(required=True)
    how.add_argument("--sun", type=parse_xy, metavar="AZ,EL",
                     help="sun azimuth and elevation in degrees (az 0 = ahead, +90 = right; el 0 = horizon)")
    how.add_argument("--no-sun", action="store_true", help="render without a sun (overcast)")
    how.add_argument("--datetime", metavar="ISO", help="timezone-aware time, e.g. 2024-06-21T17:00+02:00 "
                     "(needs --lat, --lon, --heading)")
    r.add_argument("--lat", type=float, default=None, help="latitude in degrees (with --datetime)")
    r.add_argument("--lon", type=float, default=None, help="longitude in degrees (with --datetime)")
    r.add_argument("--heading", type=float, default=None,
                   help="compass bearing of the camera's view, 0 = north, 90 = east (with --datetime)")
    r.add_argument("--sun-irradiance", type=float, default=None, metavar="E", dest="sun_irradiance",
                   help="the sun's irradiance (mean RGB, radiance x sr; 0 .. 1e6) to decode it with; default: the "
                        "estimate's (global.sun_irradiance), which a moved sun keeps")
    r.add_argument("--quality", default=None, help="quality mode (default: the default)")
    r.add_argument("--out", type=Path, required=True, help="output folder")

    i = sub.add_parser("info", parents=[model, remote], help="the model card (identity, modes, metrics) as JSON",
                       description="Print the model card as JSON: identity, quality modes, parameter count, "
                       "checkpoint meta and config, and the limits of the service it describes: with --url that "
                       "service's, else those `urbanlight serve` would enforce with the same settings "
                       "(URBANLIGHT_* variables; estimate and render in-process take any number of points).",
                       epilog=_EXIT_HELP)
    del i
    return p


# ---------------------------------------------------------------------------------------------------- inputs
def collect_photos(paths: list[Path], recursive: bool = False) -> list[Path]:
    """Files as given, plus the photos (by extension) in folders; de-duplicated and sorted by path."""
    out: dict[str, Path] = {}
    for p in paths:
        if p.is_dir():
            it = p.rglob("*") if recursive else p.iterdir()
            for f in it:
                if f.is_file() and f.suffix.lower() in IMAGE_EXTS and not f.name.startswith("."):
                    out.setdefault(str(f.resolve()), f)
        elif p.is_file():
            out.setdefault(str(p.resolve()), p)
        else:
            raise UsageError(f"{p}: no such file or folder")
    return sorted(out.values(), key=lambda f: str(f))


def output_names(photos: list[Path]) -> list[str]:
    """One folder name per photo: its stem, made unique (``a.jpg`` + ``a.png`` -> ``a_jpg``, ``a_png``)."""
    def clean(s: str) -> str:
        s = re.sub(r"[^A-Za-z0-9._-]+", "_", s).strip("_") or "photo"
        return "_" + s if s.startswith(".") else s

    stems = [clean(p.stem) for p in photos]
    c = Counter(stems)
    names = [s if c[s] == 1 else clean(f"{s}_{p.suffix.lstrip('.')}") for s, p in zip(stems, photos)]
    c2, seen, final = Counter(names), Counter(), []
    for nm in names:
        seen[nm] += 1
        final.append(nm if c2[nm] == 1 else f"{nm}_{seen[nm]}")
    return final


def shard_items(items: list, shard: tuple[int, int]) -> list:
    k, n = shard
    return [it for i, it in enumerate(items) if i % n == k]


def num_name(v: float) -> str:
    """10.0 -> '10', 10.5 -> '10.5', -0.5 -> '-0.5' (file names local_X_Y.exr, as the demo page's downloads)."""
    v = float(v)
    if v.is_integer():
        return str(int(v))
    return f"{v:.4f}".rstrip("0").rstrip(".")


def local_names(pixels: list | None, n: int) -> list[str]:
    """local_X_Y.exr per point (local_I.exr when the positions are unknown); duplicates get _2, _3."""
    if pixels and len(pixels) == n:
        base = [f"local_{num_name(x)}_{num_name(y)}" for x, y in pixels]
    else:
        base = [f"local_{i}" for i in range(n)]
    seen: Counter = Counter()
    out = []
    for b in base:
        seen[b] += 1
        out.append(f"{b}.exr" if seen[b] == 1 else f"{b}_{seen[b]}.exr")
    return out


# ---------------------------------------------------------------------------------------------------- backends
IN_PROCESS: dict[str, Any] = {"cache_size": 0, "max_pixels_per_request": 1_000_000, "queue_timeout_s": 3600.0}
"""Settings of the in-process model that differ from a service's: no feature cache, any number of points, no
queue deadline (one photo at a time, in this process)."""


class Local:
    """The model in this process: the service's own pipeline (:mod:`service.pipeline`) over an Engine (no HTTP)."""

    def __init__(self, a: argparse.Namespace):
        import torch

        from model.errors import CheckpointError
        from service.inference import Engine, load_models
        from service.settings import Settings

        over: dict[str, Any] = dict(IN_PROCESS)
        for k in ("weights", "preset", "seed", "device"):
            if getattr(a, k, None) is not None:
                over[k] = getattr(a, k)
        if getattr(a, "random_weights", False):
            over["random_weights"] = True
        if getattr(a, "threads", None):
            torch.set_num_threads(a.threads)
        try:
            settings = Settings(**over)
            # what `urbanlight serve` with the same settings would enforce: the limits `info` reports
            self.service_settings = Settings(**{k: v for k, v in over.items() if k not in IN_PROCESS})
            self.engine = Engine(settings, load_models(settings))
        except CheckpointError as e:
            raise Unavailable(f"{e}\nhint: pass --weights FILE (or set URBANLIGHT_WEIGHTS), use --url to use a "
                              "running service, or --random-weights for a plumbing test") from None
        except ValueError as e:  # unknown preset and the like
            raise UsageError(str(e)) from None

    def card(self):
        """The service's model card, with the limits of a service started with these settings (in-process
        commands themselves lift the per-request limits of :data:`IN_PROCESS`)."""
        from service.routers.health import limits_of, model_card

        e = self.engine
        card = model_card(e, e.models[e.default_quality])
        return card.model_copy(update={"limits": limits_of(self.service_settings)})

    def estimate(self, name: str, data: bytes, pixels, quality, fit, top_k):
        import torch

        from service import pipeline
        from service.client import EstimateResult
        from service.schemas import ESTIMATE_OUTPUTS

        xy = torch.tensor([[float(x), float(y)] for x, y in pixels], dtype=torch.float64).reshape(-1, 2)
        resp = pipeline.estimate(self.engine, data, xy, set(ESTIMATE_OUTPUTS), quality=quality, fit=fit,
                                 top_k=top_k)
        return EstimateResult.from_json(resp.model_dump(mode="json", by_alias=True))

    def render(self, req):
        from service import pipeline
        from service.client import RenderResult

        return RenderResult.from_json(pipeline.render(self.engine, req).model_dump(mode="json"))

    def close(self) -> None:
        pass


class Remote:
    """A running service at ``--url``, through :class:`service.client.Client`."""

    def __init__(self, a: argparse.Namespace):
        from service.client import Client

        self.client = Client(a.url, timeout=a.timeout, retries=max(0, a.retries))

    def card(self):
        return self.client.model_card()

    def estimate(self, name: str, data: bytes, pixels, quality, fit, top_k):
        return self.client.estimate((name, data), list(pixels), outputs="all", quality=quality, fit=fit,
                                    top_k=top_k)

    def render(self, req):
        return self.client.render(req)

    def close(self) -> None:
        self.client.close()


def make_backend(a: argparse.Namespace):
    if a.url:
        for opt in ("weights", "preset", "seed", "device", "threads"):
            if getattr(a, opt, None) is not None:
                raise UsageError(f"--{opt} is for the in-process model; with --url the service's model is used")
        if getattr(a, "random_weights", False):
            raise UsageError("--random-weights is for the in-process model; with --url the service's model is used")
        return Remote(a)
    return Local(a)


def _input_error_types() -> tuple[type, ...]:
    from model.errors import InputError
    from service.client import APIError

    return InputError, APIError


# ---------------------------------------------------------------------------------------------------- writing
def _write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=2, allow_nan=False) + "\n")


def _strip_b64(obj):
    """The response without its base64 payloads (EXR/PNG): what sun.json keeps."""
    drop = {"sky_dome_exr", "sky_dome_png", "panorama_exr", "panoramas_exr", "previews", "sh", "png"}
    if isinstance(obj, dict):
        return {k: _strip_b64(v) for k, v in obj.items() if k not in drop}
    if isinstance(obj, list):
        return [_strip_b64(v) for v in obj]
    return obj


def _sh_doc(source: str, pixels: list | None, shs) -> dict:
    pts = []
    for i, s in enumerate(shs or []):
        d = {"index": i}
        if pixels and i < len(pixels):
            d.update(x=pixels[i][0], y=pixels[i][1])
        d.update(coefficients=s.coefficients, threejs=s.threejs)
        pts.append(d)
    return {"frame": FRAME, "basis": SH_BASIS, "source": source, "pixels": pts}


def write_estimate(dest: Path, res, photo_name: str, photo_data: bytes, key: dict) -> list[str]:
    """Write one photo's files into ``dest`` (an empty folder); returns their names (manifest last)."""
    from model.exr import write_exr

    files = []
    if res.sky_dome is not None:
        write_exr(dest / "sky_dome.exr", res.sky_dome)
        files.append("sky_dome.exr")
    px = res.pixels or []
    xy = [(p.x, p.y) for p in px]
    for name, pano in zip(local_names(xy, len(px)), res.panoramas or []):
        write_exr(dest / name, pano)
        files.append(name)
    _write_json(dest / "sh.json", _sh_doc("estimate", xy, [p.sh for p in px if p.sh is not None]))
    files.append("sh.json")
    doc = _strip_b64(res.model_dump(mode="json", by_alias=True))
    doc = {"photo": photo_name, "frame": FRAME, **doc}
    _write_json(dest / "sun.json", doc)
    files.append("sun.json")
    if res.visibility is not None:
        (dest / "visibility.png").write_bytes(base64.b64decode(res.visibility.png))
        files.append("visibility.png")
    estimate_preview(photo_data, photo_name, res).save(dest / "preview.png")
    files.append("preview.png")
    _write_json(dest / MANIFEST, {"photo": photo_name, "key": key, "files": files + [MANIFEST]})
    return files + [MANIFEST]


def is_complete(dest: Path, key: dict) -> bool:
    try:
        m = json.loads((dest / MANIFEST).read_text())
    except (OSError, ValueError):
        return False
    return m.get("key") == key and all((dest / f).is_file() for f in m.get("files", []))


# ---------------------------------------------------------------------------------------------------- previews
_VERDICT_RGB = {"lit": (200, 140, 0), "shadowed": (47, 93, 171), "uncertain": (110, 110, 110)}


def _font(size: int = 13):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow without FreeType sizes
        return ImageFont.load_default()


def _b64_image(b64: str):
    from PIL import Image

    im = Image.open(io.BytesIO(base64.b64decode(b64)))
    im.load()
    return im.convert("RGBA")


def _draw_dial(d, cx: float, cy: float, R: float, sun, font) -> None:
    d.rounded_rectangle([cx - R - 8, cy - R - 14, cx + R + 8, cy + R + 22], radius=8, fill=(10, 14, 20, 170))
    d.ellipse([cx - R, cy - R, cx + R, cy + R], outline=(255, 255, 255, 220), width=2)
    d.line([cx, cy - R, cx, cy - R + 7], fill=(255, 255, 255, 255), width=3)
    d.text((cx, cy - R - 2), "ahead", fill=(255, 255, 255, 255), font=_font(10), anchor="md")
    if sun is None:
        d.text((cx, cy + R + 12), "no sun", fill=(255, 255, 255, 255), font=font, anchor="mm")
        return
    az, el = math.radians(sun.azimuth_deg), max(0.0, min(90.0, sun.elevation_deg))
    tip = (cx + math.sin(az) * (R - 3), cy - math.cos(az) * (R - 3))
    d.line([cx, cy, *tip], fill=(242, 193, 78, 255), width=4)
    left = (tip[0] - math.sin(az - 0.45) * 11, tip[1] + math.cos(az - 0.45) * 11)
    right = (tip[0] - math.sin(az + 0.45) * 11, tip[1] + math.cos(az + 0.45) * 11)
    d.polygon([tip, left, right], fill=(242, 193, 78, 255))
    r = R * (1 - el / 90)
    sx, sy = cx + math.sin(az) * r, cy - math.cos(az) * r
    d.ellipse([sx - 4, sy - 4, sx + 4, sy + 4], fill=(255, 243, 176, 255), outline=(0, 0, 0, 255))
    d.text((cx, cy + R + 12), f"az {sun.azimuth_deg:.0f}° el {sun.elevation_deg:.0f}°", fill=(255, 255, 255, 255),
           font=font, anchor="mm")


def _point_rows(canvas, d, y0: int, rows: list[tuple[str, str | None, Any]], font) -> None:
    """Rows of (label, verdict, PixelPreviews) from y0: panorama 256x128, sphere 96x96, text."""
    from PIL import Image

    for label, verdict, pv in rows:
        if pv is not None:
            pano = _b64_image(pv.panorama_png).resize((256, 128), Image.BILINEAR)
            canvas.paste(pano, (8, y0))
            sph = _b64_image(pv.sphere_png).resize((96, 96), Image.BILINEAR)
            bg = Image.new("RGBA", sph.size, (40, 40, 40, 255))
            canvas.paste(Image.alpha_composite(bg, sph), (272, y0 + 16))
        d.text((376, y0 + 20), label, fill=(20, 20, 20, 255), font=font)
        if verdict:
            col = _VERDICT_RGB.get(verdict, (110, 110, 110))
            d.rounded_rectangle([376, y0 + 42, 376 + 9 * len(verdict) + 14, y0 + 62], radius=9, fill=col + (255,))
            d.text((383, y0 + 45), verdict.upper(), fill=(255, 255, 255, 255), font=_font(11))
        y0 += 136


def estimate_preview(photo_data: bytes, photo_name: str, res):
    """A PNG-able RGB image: the photo with points and the sun dial, the dome, each point's previews."""
    from PIL import Image, ImageDraw, ImageOps

    font = _font(13)
    W = 512
    try:
        with Image.open(io.BytesIO(photo_data)) as im:
            photo = ImageOps.exif_transpose(im).convert("RGB")
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError):  # the service read it; PIL may not
        photo = Image.new("RGB", (res.image.width, res.image.height), (90, 90, 90))
    pw, ph = photo.size
    h_photo = max(1, round(ph * W / pw))
    px = res.pixels or []
    shown = px[:PREVIEW_ROWS]
    H = 28 + h_photo + 8 + 128 + 24 + 136 * len(shown) + (20 if len(px) > len(shown) else 0) + 8
    canvas = Image.new("RGBA", (W + 16 + 64, H), (244, 245, 247, 255))
    d = ImageDraw.Draw(canvas, "RGBA")
    g = res.global_
    sun = g.sun if g is not None else None
    title = f"{photo_name} · {res.model.name} ({res.model.preset}{', random weights' if res.model.random_weights else ''})"
    d.text((8, 7), title, fill=(20, 20, 20, 255), font=font)
    canvas.paste(photo.resize((W, h_photo), Image.BILINEAR), (8, 28))
    _draw_dial(d, 8 + 52, 28 + 60, 38, sun, font)
    sx, sy = W / res.image.width, h_photo / res.image.height
    for i, p in enumerate(px):
        x, y = 8 + (p.x + 0.5) * sx, 28 + (p.y + 0.5) * sy
        col = _VERDICT_RGB.get(p.visibility_class, (31, 111, 235))
        d.ellipse([x - 9, y - 9, x + 9, y + 9], fill=col + (255,), outline=(255, 255, 255, 255), width=2)
        d.text((x, y), str(i + 1), fill=(255, 255, 255, 255), font=_font(11), anchor="mm")
    y = 28 + h_photo + 8
    if g is not None and g.sky_dome_png:
        canvas.paste(_b64_image(g.sky_dome_png).resize((W, 128), Image.BILINEAR), (8, y))
        if sun is not None:
            mx = 8 + (sun.azimuth_deg + 180) / 360 * W
            my = y + (90 - max(0.0, min(90.0, sun.elevation_deg))) / 90 * 128
            d.ellipse([mx - 9, my - 9, mx + 9, my + 9], outline=(255, 123, 84, 255), width=3)
    p_no = g.no_sun_probability if g is not None else float("nan")
    d.text((8, y + 132), f"sky dome · no-sun probability {p_no:.3f}"
           + (f" · sun az {sun.azimuth_deg:.1f}°, el {sun.elevation_deg:.1f}°" if sun else " · no sun"),
           fill=(60, 60, 60, 255), font=font)
    rows = [(f"#{i + 1} ({num_name(p.x)}, {num_name(p.y)}) vis {p.sun_visibility:.2f}", p.visibility_class,
             p.previews) for i, p in enumerate(shown)]
    _point_rows(canvas, d, y + 152, rows, font)
    if len(px) > len(shown):
        d.text((8, H - 24), f"+{len(px) - len(shown)} more points (see local_*.exr)", fill=(60, 60, 60, 255),
               font=font)
    return canvas.convert("RGB")


def render_preview(res, pixels: list | None):
    from PIL import Image, ImageDraw

    font = _font(13)
    W = 512
    pv = res.previews or []
    shown = pv[:PREVIEW_ROWS]
    H = 28 + 128 + 24 + 136 * len(shown) + 8
    canvas = Image.new("RGBA", (W + 16 + 64, H), (244, 245, 247, 255))
    d = ImageDraw.Draw(canvas, "RGBA")
    s = res.sun
    what = ("no sun" if s is None else f"sun az {s.azimuth_deg:.1f}°, el {s.elevation_deg:.1f}°"
            + ("" if s.above_horizon else " (below the horizon)") + (f" from {s.source}" if s.source else ""))
    d.text((8, 7), f"render · {res.model.name} ({res.model.preset}) · {what}", fill=(20, 20, 20, 255), font=font)
    if res.sky_dome_png:
        canvas.paste(_b64_image(res.sky_dome_png).resize((W, 128), Image.BILINEAR), (8, 28))
        if s is not None and s.above_horizon:
            mx = 8 + (s.azimuth_deg + 180) / 360 * W
            my = 28 + (90 - max(0.0, min(90.0, s.elevation_deg))) / 90 * 128
            d.ellipse([mx - 9, my - 9, mx + 9, my + 9], outline=(255, 123, 84, 255), width=3)
    rows = []
    for i, p in enumerate(shown):
        where = f" ({num_name(pixels[i][0])}, {num_name(pixels[i][1])})" if pixels and i < len(pixels) else ""
        rows.append((f"#{i + 1}{where}", None, p))
    _point_rows(canvas, d, 28 + 128 + 24, rows, font)
    return canvas.convert("RGB")


# ---------------------------------------------------------------------------------------------------- commands
def _err(msg: str) -> None:
    print(f"urbanlight: error: {msg}", file=sys.stderr)


def _detail(e: Exception) -> str:
    from service.client import APIError

    if isinstance(e, APIError):
        d = e.detail if isinstance(e.detail, str) else json.dumps(e.detail)
        return f"{d} (HTTP {e.status} {e.kind})"
    return str(e)


def cmd_serve(a: argparse.Namespace) -> int:
    import logging

    from service.server import serve
    from service.settings import Settings

    over: dict[str, Any] = {}
    if a.weights is not None:
        over["weights"] = a.weights
    if a.random_weights:
        over["random_weights"] = True
    if a.preset is not None:
        over["preset"] = a.preset
    settings = Settings(**over)
    if not settings.random_weights:
        from model import DEFAULT_WEIGHTS

        w = settings.weights or DEFAULT_WEIGHTS
        if not Path(w).is_file():
            raise Unavailable(f"{w}: no such checkpoint file\nhint: --weights FILE, URBANLIGHT_WEIGHTS, or "
                              "--random-weights to try the service with random weights")
    logging.basicConfig(level=a.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    print(f"urbanlight: serving on http://{a.host}:{a.port}/ (demo page at /, API docs at /docs)", file=sys.stderr)
    # One worker: one model copy per process; scale by replicas.
    serve(settings, host=a.host, port=a.port, log_level=a.log_level)
    return EXIT_OK


def cmd_info(a: argparse.Namespace) -> int:
    backend = make_backend(a)
    try:
        card = backend.card()
    finally:
        backend.close()
    print(json.dumps(card.model_dump(mode="json"), indent=2))
    return EXIT_OK


def _check_quality(card, quality: str | None) -> None:
    if quality is not None and quality not in card.qualities:
        raise UsageError(f"--quality {quality!r}: this model offers {card.qualities}")


def cmd_estimate(a: argparse.Namespace) -> int:
    from tqdm import tqdm

    photos = collect_photos(a.photos, a.recursive)
    if not photos:
        raise UsageError(f"no photos ({', '.join(sorted(IMAGE_EXTS))}) in {', '.join(map(str, a.photos))}")
    names = output_names(photos)
    mine = shard_items(list(zip(photos, names)), a.shard)
    k, n = a.shard
    if a.out.exists() and not a.out.is_dir():
        raise UsageError(f"--out {a.out}: exists and is not a folder")
    a.out.mkdir(parents=True, exist_ok=True)
    pixels = [tuple(map(float, p)) for p in a.pixels]
    in_err = _input_error_types()
    from service.client import APIError, ConnectionFailed

    backend = make_backend(a)
    try:
        card = backend.card()
        _check_quality(card, a.quality)
        ident = card.model.model_dump(mode="json", exclude={"quality"})
        quality = a.quality or card.model.quality
        done = skipped = 0
        failed: list[str] = []
        bar = tqdm(mine, unit="photo", desc=f"estimate {k}/{n}" if n > 1 else "estimate", file=sys.stderr,
                   disable=True if a.quiet else None, dynamic_ncols=True)
        for path, name in bar:
            dest = a.out / name
            try:
                data = path.read_bytes()
            except OSError as e:
                failed.append(f"{path}: cannot read ({e.strerror or e})")
                tqdm.write(f"urbanlight: {failed[-1]}", file=sys.stderr)
                continue
            key = {"sha256": hashlib.sha256(data).hexdigest(), "pixels": [list(p) for p in pixels],
                   "quality": quality, "fit": a.fit, "top_k": a.top_k, "model": ident}
            if not a.force and is_complete(dest, key):
                skipped += 1
                continue
            try:
                res = backend.estimate(path.name, data, pixels, a.quality, a.fit, a.top_k)
            except ConnectionFailed:
                raise
            except in_err as e:
                if isinstance(e, APIError) and e.status >= 500 and e.status != 503:
                    failed.append(f"{path}: the service failed: {_detail(e)}")
                else:
                    failed.append(f"{path}: {_detail(e)}")
                tqdm.write(f"urbanlight: {failed[-1]}", file=sys.stderr)
                continue
            tmp = a.out / f".{name}.partial-{os.getpid()}"
            for old in a.out.glob(f".{name}.partial-*"):
                shutil.rmtree(old, ignore_errors=True)
            tmp.mkdir()
            try:
                write_estimate(tmp, res, path.name, data, key)
                if dest.exists():
                    shutil.rmtree(dest)
                tmp.rename(dest)
            finally:
                if tmp.exists():
                    shutil.rmtree(tmp, ignore_errors=True)
            done += 1
        bar.close()
    finally:
        backend.close()
    shard = f" (shard {k}/{n} of {len(photos)})" if n > 1 else ""
    print(f"urbanlight estimate: {len(mine)} photo{'s' if len(mine) != 1 else ''}{shard}: {done} done, "
          f"{skipped} already complete, {len(failed)} failed -> {a.out}", file=sys.stderr)
    for f in failed:
        print(f"  failed: {f}", file=sys.stderr)
    return EXIT_FAILED if failed else EXIT_OK


def cmd_render(a: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from model.exr import write_exr
    from service.client import codes_from, render_request

    path = a.codes / "sun.json" if a.codes.is_dir() else a.codes
    try:
        obj = json.loads(path.read_text())
        codes = codes_from(obj)
    except OSError as e:
        raise UsageError(f"--codes {path}: cannot read ({e.strerror or e})") from None
    except (ValueError, TypeError, KeyError) as e:
        raise UsageError(f"--codes {path}: {e}") from None
    kw: dict[str, Any] = {}
    if a.datetime is not None:
        missing = [f"--{n}" for n in ("lat", "lon", "heading") if getattr(a, n) is None]
        if missing:
            raise UsageError(f"--datetime also needs {' '.join(missing)}")
        kw.update(datetime=a.datetime, latitude=a.lat, longitude=a.lon, heading_deg=a.heading)
    else:
        if any(getattr(a, n) is not None for n in ("lat", "lon", "heading")):
            raise UsageError("--lat, --lon and --heading go with --datetime")
        kw["sun"] = None if a.no_sun else a.sun
    if a.sun_irradiance is not None:
        kw["sun_irradiance"] = a.sun_irradiance
    try:
        req = render_request(obj, outputs=["sky_dome", "panoramas", "sh", "previews", "sun_light"],
                             quality=a.quality, **kw)
    except ValidationError as e:
        msgs = "; ".join(f"{'.'.join(map(str, er['loc'])) or 'request'}: {er['msg']}" for er in e.errors())
        raise UsageError(f"invalid render request (--codes {path} and the sun options): {msgs}") from None
    backend = make_backend(a)
    try:
        res = backend.render(req)
    except _input_error_types() as e:
        _err(_detail(e))
        return EXIT_FAILED
    finally:
        backend.close()
    out = a.out
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    pixels = codes.get("pixels")
    files = []
    if res.sky_dome is not None:
        write_exr(out / "sky_dome.exr", res.sky_dome)
        files.append("sky_dome.exr")
    for name, pano in zip(local_names(pixels, len(res.panoramas or [])), res.panoramas or []):
        write_exr(out / name, pano)
        files.append(name)
    _write_json(out / "sh.json", _sh_doc("render", pixels, res.sh))
    doc = _strip_b64(res.model_dump(mode="json"))
    doc = {"codes": str(path), "frame": FRAME, **doc}
    _write_json(out / "sun.json", doc)
    render_preview(res, pixels).save(out / "preview.png")
    files += ["sh.json", "sun.json", "preview.png"]
    s = res.sun
    what = "no sun" if s is None else f"sun az {s.azimuth_deg:.1f}, el {s.elevation_deg:.1f}"
    print(f"urbanlight render: {what}: {len(files)} files -> {out}", file=sys.stderr)
    return EXIT_OK


COMMANDS = {"serve": cmd_serve, "estimate": cmd_estimate, "render": cmd_render, "info": cmd_info}


def main(argv: list[str] | None = None) -> int:
    """Run the tool; returns the exit code (the console script exits with it)."""
    parser = build_parser()
    try:
        a = parser.parse_args(argv)
    except SystemExit as e:  # --help (0) or a bad argument (2, message already printed)
        return int(e.code or 0) if not isinstance(e.code, str) else EXIT_USAGE
    if a.version:
        from model import __version__

        print(f"urbanlight {__version__}")
        return EXIT_OK
    if not a.command:
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    from service.client import APIError, ConnectionFailed, RequestTimeout

    try:
        return COMMANDS[a.command](a)
    except UsageError as e:
        _err(str(e))
        print(f"(see: urbanlight {a.command} --help)", file=sys.stderr)
        return EXIT_USAGE
    except (Unavailable, ConnectionFailed, RequestTimeout) as e:
        _err(str(e))
        return EXIT_UNAVAILABLE
    except APIError as e:  # the service refused a request that is not about one input (e.g. GET /v1/model)
        _err(f"the service at {a.url} answered: {_detail(e)}")
        return EXIT_UNAVAILABLE
    except KeyboardInterrupt:
        _err("interrupted (finished photos are kept; run again to resume)")
        return 130


if __name__ == "__main__":
    sys.exit(main())
