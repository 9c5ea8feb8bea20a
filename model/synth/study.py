"""Clean-photo study: the generator's denoised photos against high-spp references of the same views.

``python -m model.synth denoise-study --seeds A:B`` renders each scene's photo at every candidate quality and a
reference at ``--ref-spp`` (no denoiser), and reports the mean absolute relative error (MARE: mean |x − ref| over
the mean reference value) in linear RGB over the whole photo, over its surfaces (sky excluded), over its sun-lit
surfaces and over its shadowed ones (SPEC §3 "Clean photos"; the data issue's criterion (a)).

The reference is the mean of two independent renders of ``ref_spp / 2`` samples each (statistically the same as one
render of ``ref_spp``), so its own noise is measured: per region, the reference's noise floor is
``mean|h1 − h2| / 2`` over the mean reference value (the mean |error| of the full-spp reference for Gaussian
per-pixel noise), and a candidate's MARE net of it is ``sqrt(MARE² − floor²)`` (independent errors add in
quadrature). ``*_interior`` figures leave out the pixels within ``EDGE_PX`` of a sun/shadow boundary, where the
denoiser, whose albedo/normal guides carry no shadows, can blur light across the edge.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

__all__ = ["denoise_study", "probe_study", "interior", "region_figures", "EDGE_PX"]

EDGE_PX = 3
"""Pixels closer than this to a sun/shadow (or surface/sky) boundary are left out of the ``*_interior`` figures."""


def interior(mask: np.ndarray, r: int = EDGE_PX) -> np.ndarray:
    """Pixels of ``mask`` (H, W) whose (2r+1)² neighbourhood lies inside it (image borders extend the mask)."""
    m = np.asarray(mask, bool)
    if r <= 0:
        return m.copy()
    p = np.pad(m, r, mode="edge").astype(np.int32)
    c = np.pad(p.cumsum(0).cumsum(1), ((1, 0), (1, 0)))
    k = 2 * r + 1
    s = c[k:, k:] - c[:-k, k:] - c[k:, :-k] + c[:-k, :-k]
    return m & (s == k * k)


def _mare(x, ref, m):
    if m is not None and int(m.sum()) <= 200:
        return None
    a, b = (x, ref) if m is None else (x[m], ref[m])
    return float(np.abs(a - b).mean() / max(float(b.mean()), 1e-12))


def region_masks(vis: np.ndarray, hit: np.ndarray) -> dict:
    """The study's pixel regions: all, surface (not sky), sun (lit surfaces), shadow, and their interiors."""
    lit = (vis > 0.5) & hit
    shadow = ~(vis > 0.5) & hit
    return {"": None, "_surface": hit, "_sun": lit, "_shadow": shadow,
            "_sun_interior": interior(lit), "_shadow_interior": interior(shadow)}


def region_figures(x: np.ndarray, ref: np.ndarray, masks: dict) -> dict:
    """{'mare' + region: MARE of x against ref over each region of :func:`region_masks` (None under 200 pixels)}."""
    x, ref = np.asarray(x, np.float64), np.asarray(ref, np.float64)
    return {"mare" + k: _mare(x, ref, m) for k, m in masks.items()}


def _floors(h1: np.ndarray, h2: np.ndarray, masks: dict) -> dict:
    """The reference's own noise per region (module docstring): mean|h1 − h2| / 2 over the mean of (h1 + h2) / 2."""
    h1, h2 = np.asarray(h1, np.float64), np.asarray(h2, np.float64)
    ref = 0.5 * (h1 + h2)
    out = {}
    for k, m in masks.items():
        if m is not None and int(m.sum()) <= 200:
            out["floor" + k] = None
            continue
        d = np.abs(h1 - h2) if m is None else np.abs(h1 - h2)[m]
        r = ref if m is None else ref[m]
        out["floor" + k] = float(0.5 * d.mean() / max(float(r.mean()), 1e-12))
    return out


def net(mare: float | None, floor: float | None) -> float | None:
    """MARE net of the reference's noise floor, ``sqrt(max(mare² − floor², 0))`` (None where either is missing)."""
    if mare is None or floor is None:
        return None
    return math.sqrt(max(mare * mare - floor * floor, 0.0))


def denoise_study(seeds, candidates: dict, ref_spp: int = 1024, threads: int | None = None, log=print,
                  rows_file: Path | None = None, save_dir: Path | None = None) -> dict:
    """{candidate: {mare..., net_..., seconds}} averaged over ``seeds``, the reference's floors, and per-scene rows.

    ``rows_file`` (JSON lines) keeps each finished scene, so an interrupted study resumes where it stopped; rows of
    an earlier version of the study (no floors) are kept and averaged where they have the figure. ``save_dir``
    keeps each scene's arrays (reference halves, candidates, sun visibility, surface mask, albedo) as ``SEED.npz``.
    The first candidate is rendered through the generator (``generate.render_scene``), so its photo is the one a
    data set holds for that seed; the others re-render the same camera and lighting."""
    from model.synth.generate import GenConfig, render_scene
    from model.synth.render import Renderer, get_quality

    R = Renderer("clean", threads=threads, n_probes=4)
    half = max(1, int(ref_spp) // 2)
    rows = []
    if rows_file is not None and Path(rows_file).is_file():
        done = [json.loads(x) for x in Path(rows_file).read_text().splitlines() if x.strip()]
        rows = [r for r in done if r["seed"] in set(int(s) for s in seeds) and all(c in r for c in candidates)]
    finished = {r["seed"] for r in rows}
    names = list(candidates)
    for seed in seeds:
        if int(seed) in finished:
            continue
        t = time.time()
        smp = render_scene(R, seed, GenConfig(quality=get_quality(candidates[names[0]]), lightings=1,
                                              photo_only=True))[0]
        first_seconds = time.time() - t
        cam, rseed = smp["_camera"], smp["_rseed"]
        t = time.time()
        h1 = R.render_image(cam, half, (rseed ^ 0x5A17) + 101)
        h2 = R.render_image(cam, half, (rseed ^ 0x5A17) + 202)
        ref = 0.5 * (h1 + h2)
        vis, hit = smp["visibility"], smp["_hit"]
        masks = region_masks(vis, hit)
        floors = _floors(h1, h2, masks)
        albedo, _ = R.render_aovs(cam, 32, rseed + 1)
        lum = 0.2126 * ref[..., 0] + 0.7152 * ref[..., 1] + 0.0722 * ref[..., 2]
        alb = albedo.mean(-1)
        row = {"seed": int(seed), "condition": smp["meta"]["condition"], "ref_spp": 2 * half,
               "ref_seconds": time.time() - t, **floors,
               "pixels_sun": int(masks["_sun"].sum()), "pixels_shadow": int(masks["_shadow"].sum()),
               "pixels_sun_interior": int(masks["_sun_interior"].sum()),
               "pixels_shadow_interior": int(masks["_shadow_interior"].sum()),
               "albedo_sun": float(alb[masks["_sun"]].mean()) if masks["_sun"].any() else None,
               "albedo_shadow": float(alb[masks["_shadow"]].mean()) if masks["_shadow"].any() else None,
               "ref_luminance_sun": float(lum[masks["_sun"]].mean()) if masks["_sun"].any() else None,
               "ref_luminance_shadow": float(lum[masks["_shadow"]].mean()) if masks["_shadow"].any() else None}
        arrays = {"ref_h1": h1, "ref_h2": h2, "visibility": vis, "hit": hit, "albedo": albedo}
        for name in names:
            t = time.time()
            img = smp["_linear"] if name == names[0] else R.render_photo(cam, rseed, get_quality(candidates[name]))
            fig = region_figures(img, ref, masks)
            fig.update({"net" + k[4:]: net(v, floors["floor" + k[4:]]) for k, v in list(fig.items())})
            fig["seconds"] = first_seconds if name == names[0] else time.time() - t
            row[name] = fig
            arrays[name] = img
        rows.append(row)
        log(json.dumps(row))
        if rows_file is not None:
            with open(rows_file, "a") as f:
                f.write(json.dumps(row) + "\n")
        if save_dir is not None:
            Path(save_dir).mkdir(parents=True, exist_ok=True)
            np.savez_compressed(Path(save_dir) / f"{int(seed)}.npz", **{k.replace("-", "_"): np.asarray(v)
                                                                         for k, v in arrays.items()})
    rows.sort(key=lambda r: r["seed"])
    summary = {}
    for name in candidates:
        keys = sorted({k for r in rows for k in r[name]})
        s = {}
        for key in keys:
            v = [r[name][key] for r in rows if r[name].get(key) is not None]
            s[key] = float(np.mean(v)) if v else None
            if key.startswith("mare"):
                s[key.replace("mare", "worst", 1)] = float(np.max(v)) if v else None
        s["scenes"] = len(rows)
        summary[name] = s
    fk = sorted({k for r in rows for k in r if k.startswith("floor")})
    floors = {k: float(np.mean([r[k] for r in rows if r.get(k) is not None]))
              for k in fk if any(r.get(k) is not None for r in rows)}
    floors["scenes"] = sum(1 for r in rows if r.get("floor_shadow") is not None or r.get("floor") is not None)
    return {"ref_spp": int(ref_spp), "seeds": [int(s) for s in seeds], "summary": summary, "ref_floor": floors,
            "rows": rows}


def main_study(a) -> int:
    from model.synth.render import QUALITIES, Quality

    cands = {"clean": QUALITIES["clean"], "clean-8spp": Quality(8, 16, 3, denoise=True),
             "noisy-16spp": Quality(16, 16, 3)}
    seeds = range(*(int(v) for v in a.seeds.split(":")))
    rows_file = Path(a.json).with_suffix(".rows.jsonl") if a.json else None
    out = denoise_study(seeds, cands, a.ref_spp, a.threads, rows_file=rows_file,
                        save_dir=Path(a.save).expanduser() if getattr(a, "save", None) else None)
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    print(json.dumps({"summary": out["summary"], "ref_floor": out["ref_floor"]}, indent=1))
    return 0



# ------------------------------------------------------------------------------------------------ probe labels


def _pano_scores(x: list, ref: list, exclude, surface: list) -> dict:
    """log MAE (SPEC §2.5 ``T``, ``exclude`` left out) over every pixel and over surface pixels, and MARE."""
    import torch

    from model.eval.metrics import log_pano_errors

    a = torch.from_numpy(np.stack(x)).permute(0, 3, 1, 2).float()
    b = torch.from_numpy(np.stack(ref)).permute(0, 3, 1, 2).float()
    mae, _ = log_pano_errors(a, b, exclude)
    srf = torch.from_numpy(np.stack(surface))[:, None]
    mae_s, _ = log_pano_errors(a, b, exclude | ~srf)
    an, bn = a.double().numpy(), b.double().numpy()
    return {"log_mae": float(mae.mean()), "log_mae_surface": float(mae_s.mean()),
            "mare": float(np.abs(an - bn).mean() / max(float(bn.mean()), 1e-12))}


def probe_study(seeds, ref_spp: int = 512, threads: int | None = None, log=print,
                rows_file: Path | None = None) -> dict:
    """How far the generator's local-panorama labels lie from noise-free ones: the floor no decoder goes below.

    For each scene seed (one lighting, a full sample through ``generate.render_scene``) the probes are re-rendered
    at ``ref_spp`` as two independent halves with the label's own sun splat (``probe_labels``: same origins, same
    visibility); the reference is their mean. Candidates, scored against it by :func:`_pano_scores` (the sun's 9x9
    window left out): ``label`` (the 16-spp panorama of generator 0.4.0, quality ``clean-0.4``) and ``label_oidn``
    (that label as generator 0.5.0 and ``denoise-probes`` make it: its radiance without the sun through
    :func:`model.synth.denoise.denoise_probe`, then the sun splat added back). ``ref_floor`` is the two halves
    against each other divided by 2 (for independent noise, about the full reference's own error).

    Returns {ref_spp, seeds, summary: {candidate: figures}, rows}."""
    import torch

    from model.eval.metrics import sun_window_mask
    from model.lighting.panorama import PANO_H
    from model.synth.denoise import denoise_probe
    from model.synth.generate import GenConfig, probe_labels, render_scene, sun_pixels
    from model.synth.render import Renderer, get_quality

    R = Renderer("clean", threads=threads, n_probes=4)
    half = max(1, int(ref_spp) // 2)
    rows = []
    if rows_file is not None and Path(rows_file).is_file():
        rows = [json.loads(x) for x in Path(rows_file).read_text().splitlines() if x.strip()]
        rows = [r for r in rows if r["seed"] in {int(v) for v in seeds} and r.get("ref_spp") == 2 * half]
    finished = {r["seed"] for r in rows}
    for seed in seeds:
        if int(seed) in finished:
            continue
        t = time.time()
        smp = render_scene(R, int(seed), GenConfig(quality=get_quality("clean-0.4"), lightings=1))[0]
        label_seconds = time.time() - t
        O, meta = smp["_probe_origins"], smp["meta"]
        n = len(O)
        if not n:
            continue
        k, sunny = float(meta["exposure_k"]), bool(meta["sunny"])
        s = np.asarray(meta["sun_direction"] if sunny else (0.0, 0.0, 1.0), np.float64)
        e_sun = np.asarray(smp["_sun_irradiance_raw"], np.float64)
        t = time.time()
        base = (smp["_probe_seed"] ^ 0x5A17)
        h1, vis = probe_labels(R, O, s, e_sun, sunny, k, half, base + 101)
        h2, _ = probe_labels(R, O, s, e_sun, sunny, k, half, base + 202)
        ref_seconds = time.time() - t
        sun_px = sun_pixels(s, e_sun, k) if sunny else 0.0
        labels = [np.asarray(x, np.float32) for x in smp["locals"]]
        surface = [np.asarray(m_, bool) for m_ in smp["masks"]]
        refs = [0.5 * (a + b) for a, b in zip(h1, h2)]
        den = [denoise_probe(np.clip(lab - sun_px * v, 0.0, None), srf) + sun_px * v
               for lab, srf, v in zip(labels, surface, vis)]
        ex = sun_window_mask(torch.from_numpy(np.repeat(s[None], n, 0)).float(), torch.tensor([sunny] * n), PANO_H)
        fl = _pano_scores(h1, h2, ex, surface)
        row = {"seed": int(seed), "condition": meta.get("condition"), "ref_spp": 2 * half, "probes": n,
               "label_spp": meta["render"]["probe_spp"], "label_seconds": round(label_seconds, 2),
               "ref_seconds": round(ref_seconds, 2), "label": _pano_scores(labels, refs, ex, surface),
               "label_oidn": _pano_scores(den, refs, ex, surface), "ref_floor": {a: v / 2 for a, v in fl.items()}}
        rows.append(row)
        log(json.dumps(row))
        if rows_file is not None:
            with open(rows_file, "a") as f:
                f.write(json.dumps(row) + "\n")
    summary = {}
    for name in ("label", "label_oidn", "ref_floor"):
        keys = sorted({a for r in rows for a in r[name]})
        summary[name] = {a: float(np.mean([r[name][a] for r in rows])) for a in keys}
        summary[name]["scenes"] = len(rows)
    return {"ref_spp": 2 * half, "seeds": [int(v) for v in seeds], "summary": summary, "rows": rows}


def main_probe_study(a) -> int:
    seeds = range(*(int(v) for v in a.seeds.split(":")))
    rows_file = Path(a.json).with_suffix(".rows.jsonl") if a.json else None
    out = probe_study(seeds, a.ref_spp, a.threads, rows_file=rows_file)
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    print(json.dumps({"ref_spp": out["ref_spp"], "summary": out["summary"]}, indent=1))
    return 0
