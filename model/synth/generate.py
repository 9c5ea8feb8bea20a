"""One scene seed -> its samples (one per lighting), and the on-disk sample layout of issue 3.

A sample directory holds ``image.png`` (320x240 sRGB), ``sky.exr`` (128x32), ``local_{i}.exr`` (128x64),
``local_{i}_mask.png``, ``visibility.png`` and ``meta.json``; every HDR label is k·L with the photo's
exposure k (SPEC §2.5), the sun splatted as E_sun/Omega_pixel times its visibility.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from model.exr import write_exr, write_mask_png
from model.lighting.sun import splat_sun
from model.lighting.tonemap import srgb_encode
from model.synth import GENERATOR_VERSION, camera, city, sky
from model.synth.denoise import denoise_probe

__all__ = ["GenConfig", "render_scene", "write_sample", "sample_name", "sample_complete", "exposure",
           "luminance", "PROBE_OFFSET", "splat"]

PROBE_OFFSET = 0.10
"""Probes sit 10 cm off the surface along its normal."""
EXPOSURE_PERCENTILE = 97.0
EXPOSURE_TARGET = 0.9
EXPOSURE_PERCENTILE_RANGE = (90.0, 99.5)
EXPOSURE_EV_RANGE = (-1.0, 1.0)
"""Auto-exposure of a render: the luminance percentile p (uniform in this range) of k·L is brought to 0.9, then
k is scaled by 2**ev with ev uniform in EXPOSURE_EV_RANGE; drawn per sample, the same for every sky condition."""


@dataclass
class GenConfig:
    """What to render for each scene seed."""

    quality: str = "default"
    lightings: int = 2
    n_pixels: int = 4
    width: int = 320
    height: int = 240
    condition: str | None = None  # force clear/partly/overcast (tests, development)
    photo_only: bool = False  # image, sky dome, visibility and meta only: no probes (SPEC §3 photo-only samples)

    def to_json(self) -> dict:
        return asdict(self)


def sample_name(seed: int, lighting: int) -> str:
    return f"{int(seed):07d}_{int(lighting)}"


REQUIRED = ("image.png", "sky.exr", "visibility.png", "meta.json")


def sample_complete(d: Path, n_pixels: int | None = None) -> bool:
    """Whether a sample directory holds every file (meta.json is written last, then the dir is renamed).

    The probe count comes from meta.json's ``pixels`` (``n_pixels`` is accepted for compatibility)."""
    if not (d / "meta.json").is_file():
        return False
    if not all((d / f).is_file() for f in REQUIRED):
        return False
    try:
        n = len(json.loads((d / "meta.json").read_text())["pixels"])
    except (json.JSONDecodeError, KeyError, OSError):
        return False
    return all((d / f"local_{i}.exr").is_file() and (d / f"local_{i}_mask.png").is_file() for i in range(n))


def luminance(rgb: np.ndarray) -> np.ndarray:
    return 0.2126 * rgb[..., 0] + 0.7152 * rgb[..., 1] + 0.0722 * rgb[..., 2]


def exposure(img: np.ndarray, percentile: float = EXPOSURE_PERCENTILE, ev: float = 0.0) -> float:
    """k such that the ``percentile`` of the luminance of k·img is 0.9, times 2**ev."""
    q = float(np.percentile(luminance(img), percentile))
    return (EXPOSURE_TARGET / q if q > 1e-12 else 1.0) * 2.0 ** float(ev)


def exposure_rule(seed: int, lighting: int) -> dict:
    """The randomised auto-exposure rule of one sample (:data:`EXPOSURE_PERCENTILE_RANGE`, :data:`EXPOSURE_EV_RANGE`)."""
    rng = np.random.default_rng([int(seed), 0xE7, int(lighting)])
    return {"percentile": float(rng.uniform(*EXPOSURE_PERCENTILE_RANGE)), "ev": float(rng.uniform(*EXPOSURE_EV_RANGE))}


TONE_CURVES = {"train": "srgb", "ood": "filmic"}
"""How each domain writes the photo: training data as SPEC §2.5's sRGB(clip(k·L)); the OOD sets through a filmic
curve (Narkowicz's ACES fit) that neither the renders nor the training-time augmentations use."""


def tone_map(x: np.ndarray, curve: str) -> np.ndarray:
    """LDR photo in [0, 1] (sRGB-encoded) from linear k·L (H, W, 3)."""
    x = np.clip(np.asarray(x, np.float64), 0.0, None)
    if curve == "filmic":
        x = np.clip(x * (2.51 * x + 0.03) / (x * (2.43 * x + 0.59) + 0.14), 0.0, 1.0)
    elif curve != "srgb":
        raise ValueError(f"unknown tone curve {curve!r}")
    return srgb_encode(torch.from_numpy(np.clip(x, 0.0, 1.0))).numpy()


def splat(pano: np.ndarray, sun_dir: np.ndarray, irradiance: np.ndarray) -> np.ndarray:
    """pano (H, 128, 3) + the sun's E/Omega in its pixel (model.lighting.sun.splat_sun)."""
    t = torch.from_numpy(np.ascontiguousarray(pano.transpose(2, 0, 1)[None], np.float32)).double()
    s = torch.from_numpy(np.asarray(sun_dir, np.float64)[None])
    e = torch.from_numpy(np.asarray(irradiance, np.float64)[None])
    return splat_sun(t, s, e)[0].numpy().transpose(1, 2, 0).astype(np.float32)


def _eps(p):
    return 2e-3 + 2e-5 * np.linalg.norm(p, axis=-1, keepdims=True)


def _choose_pixels(rng, hits, vis0, sunny0, cam, n, R, origin):
    H, W = cam.height, cam.width
    t = hits["t"].reshape(H, W)
    nrm = hits["n"].reshape(H, W, 3)
    ok = np.isfinite(t) & (t < 80.0)
    m = max(2, int(round(4 * W / 320)))
    ok[:m], ok[-m:], ok[:, :m], ok[:, -m:] = False, False, False, False
    nz = nrm[..., 2]
    cat = np.where(nz > 0.7, 0, np.where(np.abs(nz) < 0.35, 1, 2))  # ground, facade, other
    lit = vis0 > 0.5
    want = [(0, True), (1, False), (1, True), (0, False), (2, True), (2, False)] if sunny0 else \
        [(0, None), (1, None), (0, None), (1, None), (2, None)]
    chosen: list[tuple[int, int]] = []
    k = 0
    min_d = 12 * W / 320
    tries = 0
    while len(chosen) < n and tries < 40 * n:
        tries += 1
        c, l = want[k % len(want)]
        pools = [ok & (cat == c) & ((lit == l) if l is not None else True)]
        if l is not None:
            pools.append(ok & (lit == l))
        pools.append(ok)
        ys = xs = None
        for pool in pools:
            ys, xs = np.nonzero(pool)
            if len(ys):
                break
        if ys is None or not len(ys):
            break
        j = int(rng.integers(0, len(ys)))
        x, y = int(xs[j]), int(ys[j])
        if any((x - a) ** 2 + (y - b) ** 2 < min_d ** 2 for a, b in chosen) and tries < 30 * n:
            continue
        i = y * W + x
        p = hits["p"][i]
        o = p + PROBE_OFFSET * hits["n"][i]
        # the probe origin must lie in free space seen from the camera (not inside other geometry)
        dvec = o - origin
        dist = float(np.linalg.norm(dvec))
        if R.occluded(origin[None], (dvec / dist)[None], np.array([dist * 0.999]))[0] and tries < 30 * n:
            continue
        chosen.append((x, y))
        k += 1
    return chosen


def probe_labels(R, origins: np.ndarray, sun_dir, e_sun, sunny: bool, k: float, spp: int, seed: int,
                 surfaces: list | None = None):
    """Local panorama labels at probe origins (P, 3): k·(rendered radiance + the sun splat times its
    visibility from the origin). With ``surfaces`` (each probe's (64, 128) hit mask) the radiance k·L is denoised
    first (:func:`denoise_probe`) and k times the sun splat added after. Returns (list of (64, 128, 3) arrays, list
    of visibility 0/1)."""
    origins = np.asarray(origins, np.float64).reshape(-1, 3)
    if not len(origins):
        return [], []
    panos = R.render_probes(origins, spp, seed)
    out, vis = [], []
    s = np.asarray(sun_dir, np.float64)
    occ = R.occluded(origins, np.broadcast_to(s, origins.shape)) if sunny else np.ones(len(origins), bool)
    for j in range(len(origins)):
        pano = panos[j]
        v = 1.0 if (sunny and not occ[j]) else 0.0
        vis.append(v)
        if surfaces is not None:
            out.append(denoise_probe(pano * k, surfaces[j]) + v * sun_pixels(s, e_sun, k))
            continue
        if v > 0:
            pano = splat(pano, s, e_sun)
        out.append(pano * k)
    return out, vis


def sun_pixels(sun_dir, e_sun, k: float = 1.0) -> np.ndarray:
    """k times the sun splat alone: a (64, 128, 3) panorama that is zero outside the sun's 1-4 pixels."""
    return splat(np.zeros((64, 128, 3), np.float32), np.asarray(sun_dir, np.float64),
                 np.asarray(e_sun, np.float64) * k)


def render_scene(R, seed: int, cfg: GenConfig, lightings: list[int] | None = None, scene=None) -> list[dict]:
    """Render every lighting of one scene seed. Returns one dict per lighting with arrays and meta.

    ``scene`` replaces the generated city (a city.CityScene in its own frame; tests). Each returned dict
    also carries ``_city`` (the scene in the lighting frame), ``_camera``, ``_probe_origins`` (P, 3) and
    ``_probe_seed`` (the probes' render seed) for checks and studies; they are not written.
    """
    from model.splits import domain_of
    from model.synth.render import get_quality

    q = get_quality(cfg.quality)
    domain = domain_of(seed)
    t0 = time.time()
    sc = city.generate_city(seed, domain) if scene is None else scene
    cam = scw = hits = None
    best = None
    ys, xs = np.mgrid[0:cfg.height, 0:cfg.width]
    for attempt in range(12):
        cam = camera.sample_camera(sc, seed, attempt).with_resolution(cfg.width, cfg.height)
        scw = city.to_camera_frame(sc, (cam.x_city, cam.y_city), cam.heading_city)
        R.set_city(scw)
        dirs = camera.camera_rays(cam, xs.ravel() + 0.5, ys.ravel() + 0.5)
        hits = R.trace(cam.origin[None], dirs)
        near = np.mean(hits["t"] < 2.5)
        back = np.mean(hits["backface"])
        usable = np.mean(np.isfinite(hits["t"]) & (hits["t"] < 80.0))
        view = camera.view_stats(hits["t"])
        sane = near < 0.35 and back < 0.02 and usable > 0.15
        if sane and camera.view_ok(view):
            best = None
            break
        score = (sane, camera.view_ok(view), min(view["sky_fraction"], 0.05) + min(view["median_depth_m"], 5) / 100)
        if best is None or score > best[0]:
            best = (score, attempt)
    if best is not None:  # no attempt passed every rule: take the best one
        cam = camera.sample_camera(sc, seed, best[1]).with_resolution(cfg.width, cfg.height)
        scw = city.to_camera_frame(sc, (cam.x_city, cam.y_city), cam.heading_city)
        R.set_city(scw)
        hits = R.trace(cam.origin[None], camera.camera_rays(cam, xs.ravel() + 0.5, ys.ravel() + 0.5))
        view = camera.view_stats(hits["t"])
    origin = cam.origin
    H, W = cfg.height, cfg.width
    p_hit = hits["p"]
    n_hit = hits["n"]
    rng = np.random.default_rng([int(seed), 0x91])
    lights = list(range(cfg.lightings)) if lightings is None else list(lightings)
    # lighting 0 is always evaluated first (pixels are chosen under it)
    order = sorted(set(lights) | {0})
    pixels = None
    results = []
    for li in order:
        sp = sky.sample_sky(seed, li, cfg.condition, domain)
        s = sky.sun_vector(sp.sun_el, sp.sun_az)
        hw, esun = R.hosek_wilkie(s, sp.turbidity, sp.albedo)
        out = sky.compose(sp, R.env_directions(), hw, esun)
        sunny = out["sunny"]
        e_sun = out["sun_irradiance"]
        R.set_lighting(out["env"], s, e_sun)
        # exact sun visibility at the primary hits
        vis = np.zeros(H * W, np.float32)
        if sunny:
            facing = hits["hit"] & ((n_hit @ s) > 0)
            idx = np.nonzero(facing)[0]
            if len(idx):
                o = p_hit[idx] + _eps(p_hit[idx]) * n_hit[idx]
                occ = R.occluded(o, np.broadcast_to(s, o.shape))
                vis[idx[~occ]] = 1.0
        vis = vis.reshape(H, W)
        if li == 0:
            pixels = [] if cfg.photo_only else _choose_pixels(rng, hits, vis, sunny, cam, cfg.n_pixels, R, origin)
        if li not in lights:  # (lighting 0 only chose the pixels)
            continue
        rseed = (int(seed) * 7919 + li * 104729 + 17) & 0x7FFFFFFF
        img = R.render_photo(cam, rseed, q)
        rule = exposure_rule(seed, li)
        k = exposure(img, rule["percentile"], rule["ev"])
        dome = sky.dome(out["env"], ss=4)
        if sunny:
            dome = splat(dome, s, e_sun)
        results.append(dict(li=li, sp=sp, out=out, s=s, sunny=sunny, e_sun=e_sun, vis=vis, img=img, k=k,
                            dome=dome, rseed=rseed, env=out["env"], rule=rule))
    # probes: geometry-only parts once, radiance per lighting
    pix = np.array(pixels, np.int64).reshape(-1, 2)
    ii = pix[:, 1] * W + pix[:, 0]
    P = p_hit[ii]
    N = n_hit[ii]
    O = P + PROBE_OFFSET * N
    pano_dirs = _pano_dirs()
    masks = []
    for o in O:
        h = R.trace(o[None], pano_dirs.reshape(-1, 3))
        masks.append(h["hit"].reshape(64, 128))
    samples = []
    curve = TONE_CURVES[domain]
    for res in results:
        li = res["li"]
        if len(O):
            R.set_lighting(res["env"], res["s"], res["e_sun"])
        locals_, pvis = probe_labels(R, O, res["s"], res["e_sun"], res["sunny"], res["k"], q.probe_spp,
                                     res["rseed"] + 1, surfaces=masks if q.probe_denoise else None)
        k = res["k"]
        sun_meta = None
        if res["sunny"]:
            sun_meta = {"azimuth_deg": math.degrees(res["sp"].sun_az), "elevation_deg": math.degrees(res["sp"].sun_el)}
        img_ldr = tone_map(k * res["img"], curve)
        meta = {
            "sunny": bool(res["sunny"]),
            "sun": sun_meta,
            "camera": cam.meta(),
            "exposure_k": float(k),
            "pixels": [[int(x), int(y)] for x, y in pix],
            "pixel_sun_visible": [bool(res["vis"][y, x] > 0.5) for x, y in pix],
            "pixel_normal": [[float(v) for v in nn] for nn in N],
            "scene_id": int(seed),
            "lighting_id": int(li),
            "seed": int(seed),
            "sun_direction": [float(v) for v in res["s"]] if res["sunny"] else None,
            "sun_irradiance": [float(v) * k for v in res["e_sun"]],
            "probe_sun_visible": [bool(v > 0.5) for v in pvis],
            "pixel_depth_m": [float(hits["t"][i]) for i in ii],
            "pixel_surface": [["ground", "facade", "other"][0 if nn[2] > 0.7 else (1 if abs(nn[2]) < 0.35 else 2)]
                              for nn in N],
            "pixel_slot": [city.SLOTS[int(hits["slot"][i])].name if hits["slot"][i] >= 0 else None for i in ii],
            "probe_offset_m": PROBE_OFFSET,
            "condition": res["sp"].condition,
            "sun_transmittance": res["out"]["sun_transmittance"],
            "sky_params": res["sp"].to_json(),
            "horizontal_illuminance_k": res["out"]["horizontal_illuminance"] * k,
            "scene": {"layout": sc.layout, **{kk: v for kk, v in scw.info.items() if kk != "height_range"},
                      "materials": [m.desc for m in scw.materials]},
            "visibility_sky_value": 0,
            "generator_version": GENERATOR_VERSION,
            "kind": "photo" if cfg.photo_only else "full",
            "domain": domain,
            "sky_model": res["sp"].sky_model,
            "tone_curve": curve,
            "exposure_rule": res["rule"],
            "view": view,
            "quality": cfg.quality if isinstance(cfg.quality, str) else asdict(q),
            "render": {"image_spp": q.image_spp, "probe_spp": q.probe_spp, "max_depth": q.max_depth,
                       "denoised": bool(q.denoise), "aov_spp": int(q.aov_spp) if q.denoise else 0,
                       **({"probes_denoised": True} if q.probe_denoise else {})},
            "variant": R.variant,
            "image_size": [W, H],
        }
        samples.append({"name": sample_name(seed, li), "image": img_ldr, "sky": res["dome"] * k,
                        "locals": locals_, "masks": masks, "visibility": res["vis"], "meta": meta,
                        "_city": scw, "_camera": cam, "_sun_irradiance_raw": res["e_sun"], "_linear": res["img"],
                        "_hit": hits["hit"].reshape(H, W), "_rseed": res["rseed"], "_probe_origins": O,
                        "_probe_seed": res["rseed"] + 1})
    for smp in samples:  # not in meta.json: files stay byte-identical for a seed
        smp["seconds"] = (time.time() - t0) / max(len(samples), 1)
    return samples


_PANO_DIRS = None


def _pano_dirs() -> np.ndarray:
    global _PANO_DIRS
    if _PANO_DIRS is None:
        from model.lighting.panorama import pano_directions

        _PANO_DIRS = pano_directions(64).double().numpy()
    return _PANO_DIRS


def write_sample(sample: dict, out_dir: Path) -> Path:
    """Write a sample atomically: into a temporary directory, then rename. Returns the final path."""
    out_dir = Path(out_dir)
    final = out_dir / sample["name"]
    tmp = out_dir / f".tmp_{sample['name']}_{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    from PIL import Image

    Image.fromarray(np.round(sample["image"] * 255).astype(np.uint8), mode="RGB").save(tmp / "image.png")
    write_exr(tmp / "sky.exr", sample["sky"])
    for i, (pano, m) in enumerate(zip(sample["locals"], sample["masks"])):
        write_exr(tmp / f"local_{i}.exr", pano)
        write_mask_png(tmp / f"local_{i}_mask.png", m)
    write_mask_png(tmp / "visibility.png", sample["visibility"])
    (tmp / "meta.json").write_text(json.dumps(sample["meta"], indent=1))
    if final.exists():
        shutil.rmtree(final)
    os.rename(tmp, final)
    return final
