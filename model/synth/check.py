"""Validate a synthetic dataset (samples or domes) and summarise it: ``python -m model.synth check DIR``."""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path

import numpy as np

from model.splits import reserved_seed, reserved_split

__all__ = ["check_dataset", "check_sample"]

META_KEYS = ("sunny", "sun", "camera", "exposure_k", "pixels", "pixel_sun_visible", "pixel_normal", "scene_id",
             "lighting_id", "seed")


def check_sample(d: Path, read_arrays: bool = True) -> tuple[list[str], dict]:
    """Errors (strings) and a few statistics of one sample directory."""
    from PIL import Image

    from model.exr import read_exr

    errs: list[str] = []
    st: dict = {}
    mp = d / "meta.json"
    if not mp.is_file():
        return [f"{d.name}: no meta.json"], st
    try:
        m = json.loads(mp.read_text())
    except json.JSONDecodeError as e:
        return [f"{d.name}: meta.json unreadable ({e})"], st
    for k in META_KEYS:
        if k not in m:
            errs.append(f"{d.name}: meta lacks {k}")
    n = len(m.get("pixels", []))
    if n < 4 and m.get("kind") != "photo":
        errs.append(f"{d.name}: {n} pixels (< 4)")
    files = ["image.png", "sky.exr", "visibility.png"] + [f"local_{i}.exr" for i in range(n)] + \
        [f"local_{i}_mask.png" for i in range(n)]
    for f in files:
        if not (d / f).is_file():
            errs.append(f"{d.name}: missing {f}")
    st["meta"] = m
    if m.get("sunny") and not m.get("sun"):
        errs.append(f"{d.name}: sunny without sun")
    if not m.get("sunny") and m.get("sun"):
        errs.append(f"{d.name}: sun given but not sunny")
    for i, nn in enumerate(m.get("pixel_normal", [])):
        if abs(np.linalg.norm(nn) - 1) > 1e-3:
            errs.append(f"{d.name}: pixel_normal[{i}] not unit")
        if m.get("sunny") and m.get("sun_direction") and m["pixel_sun_visible"][i]:
            if float(np.dot(nn, m["sun_direction"])) <= 0:
                errs.append(f"{d.name}: lit pixel {i} faces away from the sun")
    if not read_arrays or errs:
        return errs, st
    iw, ih = m.get("image_size", [320, 240])
    img = np.asarray(Image.open(d / "image.png"))
    if img.shape != (ih, iw, 3):
        errs.append(f"{d.name}: image.png shape {img.shape}")
    sky = read_exr(d / "sky.exr")
    if sky.shape != (32, 128, 3):
        errs.append(f"{d.name}: sky.exr shape {sky.shape}")
    vis = np.asarray(Image.open(d / "visibility.png"))
    if vis.shape != (ih, iw) or not set(np.unique(vis)).issubset({0, 255}):
        errs.append(f"{d.name}: visibility.png shape {vis.shape} or values not 0/255")
    if not m.get("sunny") and vis.any():
        errs.append(f"{d.name}: not sunny but visibility has lit pixels")
    for i, (x, y) in enumerate(m.get("pixels", [])):
        if not (0 <= x < iw and 0 <= y < ih):
            errs.append(f"{d.name}: pixel {i} out of range")
        elif bool(vis[y, x] > 127) != bool(m["pixel_sun_visible"][i]):
            errs.append(f"{d.name}: pixel_sun_visible[{i}] disagrees with visibility.png")
    loc = []
    for i in range(n):
        a = read_exr(d / f"local_{i}.exr")
        if a.shape != (64, 128, 3):
            errs.append(f"{d.name}: local_{i}.exr shape {a.shape}")
        loc.append(a)
    arrs = [sky] + loc
    if any(not np.isfinite(a).all() or (a < 0).any() for a in arrs):
        errs.append(f"{d.name}: NaN/inf/negative HDR values")
    if m.get("sunny"):
        r, c = np.unravel_index(sky.mean(-1).argmax(), sky.shape[:2])
        el, az = m["sun"]["elevation_deg"], m["sun"]["azimuth_deg"]
        er = int(min(31, max(0, math.floor((90 - el) / 180 * 64))))
        ec = int(math.floor((az + 180) / 360 * 128)) % 128
        if abs(r - er) > 1 or min(abs(c - ec), 128 - abs(c - ec)) > 1:
            errs.append(f"{d.name}: brightest sky pixel ({r},{c}) is not the sun's ({er},{ec})")
    st.update(sky_max=float(sky.max()), sky_mean=float(sky.mean()), img_mean=float(img.mean() / 255),
              vis_frac=float((vis > 127).mean()))
    if loc:
        st.update(local_mean=float(np.mean([a.mean() for a in loc])), local_max=float(max(a.max() for a in loc)))
    return errs, st


def _check_domes(d: Path, target: int | None) -> dict:
    shards = sorted(d.glob("domes_*.npz"))
    n, sunny, errs = 0, 0, []
    els = []
    mx = 0.0
    for p in shards:
        try:
            z = np.load(p)
            dome = z["dome"]
            if dome.shape[1:] != (3, 32, 128):
                errs.append(f"{p.name}: dome shape {dome.shape}")
            if not np.isfinite(dome).all():
                errs.append(f"{p.name}: non-finite values")
            n += len(dome)
            sunny += int(z["sunny"].sum())
            els.extend(np.degrees(np.arcsin(np.clip(z["sun_dir"][z["sunny"], 2], -1, 1))).tolist())
            mx = max(mx, float(dome.max()))
        except Exception as e:  # noqa: BLE001 - report any unreadable shard
            errs.append(f"{p.name}: unreadable ({e})")
    target = target or 100_000
    hist = np.histogram(els, bins=9, range=(0, 90))[0].tolist() if els else []
    text = (f"{d}: {len(shards)} dome shards, {n} domes (target {target}: {100 * n / target:.1f}%, "
            f"{max(0, target - n)} to go)\n  sunny {sunny}/{n} = {sunny / max(n, 1):.2f}; max value {mx:.3g}\n"
            f"  sun elevation histogram (0-90 by 10): {hist}\n" + "".join(f"  ERROR {e}\n" for e in errs[:50]))
    return {"text": text, "errors": errs, "count": n, "target": target, "sunny_fraction": sunny / max(n, 1)}


def photo_noise(dirs: list[Path], n: int = 300, seed: int = 0) -> dict:
    """Noise level (``model.synth.denoise.noise_level`` of the 8-bit photo decoded to linear) of up to ``n`` photos
    drawn at random: median, 99th percentile, max, and the median per sky condition."""
    from PIL import Image

    from model.synth.denoise import noise_level

    rng = np.random.default_rng(seed)
    pick = [dirs[i] for i in sorted(rng.choice(len(dirs), size=min(n, len(dirs)), replace=False))] if dirs else []
    levels, by = [], {}
    for p in pick:
        x = np.asarray(Image.open(p / "image.png").convert("RGB"), np.float32) / 255
        lin = np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)
        lv = noise_level(lin)
        levels.append(lv)
        try:
            cond = json.loads((p / "meta.json").read_text()).get("condition", "?")
        except (OSError, json.JSONDecodeError):
            cond = "?"
        by.setdefault(cond, []).append(lv)
    if not levels:
        return {"n": 0}
    return {"n": len(levels), "median": float(np.median(levels)), "p99": float(np.percentile(levels, 99)),
            "max": float(np.max(levels)), "by_condition": {k: float(np.median(v)) for k, v in sorted(by.items())}}


def view_distribution(metas: list[dict]) -> dict:
    """Share of photos with >= 5 % sky and with a median depth under 5 m (from each meta's ``view``), and quartiles."""
    v = [m["view"] for m in metas if m.get("view")]
    if not v:
        return {"n": 0}
    sky = np.array([x["sky_fraction"] for x in v])
    dep = np.array([x["median_depth_m"] for x in v])
    return {"n": len(v), "sky_ge_5pct": float(np.mean(sky >= 0.05)), "median_depth_lt_5m": float(np.mean(dep < 5.0)),
            "sky_fraction_quartiles": [float(q) for q in np.percentile(sky, [25, 50, 75])],
            "median_depth_quartiles_m": [float(q) for q in np.percentile(np.minimum(dep, 1e4), [25, 50, 75])]}


def check_dataset(d: Path, target: int | None = None, read_arrays: bool = True, noise_samples: int = 0,
                  study: Path | None = None) -> dict:
    """Validate every sample directory under ``d`` and return {'text', 'errors', ...} statistics.

    ``noise_samples`` > 0 measures the noise level of that many photos (:func:`photo_noise`); ``study`` is the JSON of
    ``python -m model.synth denoise-study`` (the photos against high-spp references), whose summary is reported."""
    d = Path(d)
    man = {}
    if (d / "manifest.json").is_file():
        man = json.loads((d / "manifest.json").read_text())
    if man.get("kind") == "domes" or any(d.glob("domes_*.npz")):
        return _check_domes(d, target)
    dirs = sorted(p for p in d.iterdir() if p.is_dir() and not p.name.startswith("."))
    tmp = [p for p in d.iterdir() if p.name.startswith(".tmp_")]
    errs: list[str] = []
    stats, names = [], []
    for p in dirs:
        e, st = check_sample(p, read_arrays)
        errs += e
        if st.get("meta"):
            stats.append(st)
            names.append(p.name)
    metas = [s["meta"] for s in stats]
    n = len(metas)
    # a training set may hold scenes reserved for evaluation (val_s9 was rendered into data/train): training packs
    # leave them out, so the target and the count are of the other scenes; a set of reserved scenes only (held-out,
    # validation) is counted whole
    split = [reserved_split(nm) for nm in names]
    reserved = Counter(s for s in split if s)
    mixed = 0 < sum(reserved.values()) < n
    counted = [m for m, s in zip(metas, split) if not (mixed and s)]
    if target is None and man.get("runs"):
        lights = man.get("config", {}).get("lightings", 1)
        seeds = set()
        for r in man["runs"]:
            seeds.update(range(r["seeds"][0], r["seeds"][1]))
        if not all(reserved_seed(s) for s in seeds):
            seeds = {s for s in seeds if reserved_seed(s) is None}
        target = len(seeds) * lights
    sunny = [m for m in metas if m.get("sunny")]
    conds = Counter(m.get("condition", "?") for m in metas)
    els = [m["sun"]["elevation_deg"] for m in sunny if m.get("sun")]
    hist = np.histogram(els, bins=9, range=(0, 90))[0].tolist() if els else []
    scenes = Counter(m.get("scene_id") for m in metas)
    pairs = Counter(scenes.values())
    lit = [v for m in metas for v in m.get("pixel_sun_visible", [])]
    surf = Counter(s for m in metas for s in m.get("pixel_surface", []))
    ks = [m["exposure_k"] for m in metas if "exposure_k" in m]

    def rng(key):
        v = [s[key] for s in stats if key in s]
        return f"{min(v):.3g}..{max(v):.3g} (median {np.median(v):.3g})" if v else "-"

    lke = {True: [], False: []}
    for m in metas:
        if m.get("horizontal_illuminance_k", 0) > 0:
            lke[bool(m.get("sunny"))].append(math.log(m["horizontal_illuminance_k"]))
    fit = {k: (round(float(np.mean(v)), 3), round(float(np.std(v)), 3), len(v)) for k, v in lke.items() if v}
    times = [m.get("render_seconds_scene") for m in metas if m.get("render_seconds_scene")]
    nc = len(counted)
    tgt = target or nc
    c_scenes = Counter(m.get("scene_id") for m in counted)
    c_pairs = sum(1 for v in c_scenes.values() if v >= 2)
    progress = f"(target {tgt}: {100 * nc / max(tgt, 1):.1f}%, {max(0, tgt - nc)} to go)"  # nc == n unless mixed
    text = [f"{d}: {n} samples from {len(scenes)} scenes" + ("" if mixed else f" {progress}")
            + f"; {len(tmp)} unfinished tmp dirs",
            f"  training (scenes not reserved for evaluation): {nc} samples {progress} from {len(c_scenes)} scenes, "
            f"{c_pairs} with >= 2 lightings; reserved, left out of training: {dict(reserved)}" if mixed else "",
            f"  lightings per scene: {dict(sorted(pairs.items()))}",
            f"  sunny {len(sunny)}/{n} = {len(sunny) / max(n, 1):.2f}; conditions {dict(conds)}",
            f"  sun elevation histogram (0-90 by 10, sunny): {hist}",
            f"  pixels: {len(lit)} ({sum(lit)} lit = {sum(lit) / max(len(lit), 1):.2f}); surfaces {dict(surf)}",
            f"  exposure k: {min(ks):.3g}..{max(ks):.3g} (median {np.median(ks):.3g})" if ks else "  exposure k: -",
            f"  sky.exr max {rng('sky_max')}, mean {rng('sky_mean')}; local mean {rng('local_mean')}, "
            f"max {rng('local_max')}",
            f"  image mean {rng('img_mean')}; lit fraction of image {rng('vis_frac')}",
            f"  ln(k*E_h) (mean, std, n) by sunny, for domes.EXPOSURE_FIT: {fit}",
            f"  render seconds per scene: median {np.median(times):.2f}" if times else "",
            f"  errors: {len(errs)}"]
    views = view_distribution(metas)
    kinds = Counter(m.get("kind", "full") for m in metas)
    domains = Counter(m.get("domain", "train") for m in metas)
    skies = Counter(m.get("sky_model", "hosek") for m in metas)
    denoised = sum(bool(m.get("render", {}).get("denoised")) for m in metas)
    text.insert(2, f"  kinds {dict(kinds)}; domains {dict(domains)}; sky models {dict(skies)}; "
                   f"tone curves {dict(Counter(m.get('tone_curve', 'srgb') for m in metas))}; denoised {denoised}/{n}")
    if views.get("n"):
        text.insert(3, f"  views ({views['n']}): >= 5% sky {views['sky_ge_5pct']:.3f} (target >= 0.80); median depth "
                       f"< 5 m {views['median_depth_lt_5m']:.3f} (target <= 0.05); sky fraction quartiles "
                       f"{[round(q, 3) for q in views['sky_fraction_quartiles']]}, median depth quartiles (m) "
                       f"{[round(q, 1) for q in views['median_depth_quartiles_m']]}")
    noise = photo_noise(dirs, noise_samples) if noise_samples else {"n": 0}
    if noise.get("n"):
        text.append(f"  noise level (b) of {noise['n']} photos: median {noise['median']:.4f}, p99 {noise['p99']:.4f} "
                    f"(target <= 0.03), max {noise['max']:.4f}; by condition "
                    + ", ".join(f"{k} {v:.4f}" for k, v in noise["by_condition"].items()))
    st = None
    if study is not None and Path(study).is_file():
        st = json.loads(Path(study).read_text())

        def f(v, k):
            x = v.get(k)
            return "-" if x is None else f"{x:.4f}"

        fl = st.get("ref_floor", {})
        for name, v in st.get("summary", {}).items():
            text.append(f"  denoise study (a), {len(st['rows'])} scenes vs {st['ref_spp']} spp, {name}: mean abs. rel. "
                        f"error {f(v, 'mare')} (worst {f(v, 'worst')}; target <= 0.05), surfaces {f(v, 'mare_surface')}, "
                        f"sun-lit {f(v, 'mare_sun')}, shadow {f(v, 'mare_shadow')}; net of the reference's noise "
                        f"({fl.get('scenes', 0)} scenes): sun-lit {f(v, 'net_sun')}, shadow {f(v, 'net_shadow')}, "
                        f"away from shadow edges {f(v, 'net_sun_interior')} / {f(v, 'net_shadow_interior')}; "
                        f"{v['seconds']:.2f} s a photo")
        if fl:
            text.append(f"  denoise study reference noise floor (mean abs. rel.): surfaces {f(fl, 'floor_surface')}, "
                        f"sun-lit {f(fl, 'floor_sun')}, shadow {f(fl, 'floor_shadow')}")
    text += [f"  ERROR {e}" for e in errs[:50]]
    return {"text": "\n".join(t for t in text if t), "errors": errs, "count": n, "target": tgt,
            "kinds": dict(kinds), "domains": dict(domains), "views": views, "noise": noise,
            "denoise_study": st["summary"] if st else None,
            "denoise_study_ref_floor": st.get("ref_floor") if st else None,
            "counted": nc, "counted_scenes_paired": c_pairs, "reserved": dict(reserved),
            "sunny_fraction": len(sunny) / max(n, 1), "elevation_hist": hist, "conditions": dict(conds),
            "exposure_fit": {str(k): v for k, v in fit.items()}}
