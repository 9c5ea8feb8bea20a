"""Sky domes only (training stage 1): many 128x32 domes with their sun, no scene render.

A dome is made exactly as a full sample's ``sky.exr`` (same sky sampler and composition, the sun splatted),
at a coarser envmap to be fast, and scaled by an exposure k drawn so that ``k * E_h`` (E_h: horizontal
illuminance of sky + sun) follows the distribution measured on rendered scenes (:data:`EXPOSURE_FIT`,
re-fit with :func:`fit_exposure` on a rendered dataset).

Only the training domain's sky models are drawn (``sky.sample_sky(..., domain="train")``; the models
``sky.SKY_MODELS`` reserves for the out-of-domain sets never appear in a dome shard); new training sky models of
:mod:`model.synth.sky` flow in through ``sample_sky`` and ``compose``.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from model.synth import GENERATOR_VERSION, sky

__all__ = ["sample_domes", "write_dome_shards", "fit_exposure", "EXPOSURE_FIT", "DOME_STREAM", "DOME_DOMAIN"]

DOME_STREAM = 1000
"""Lighting index used for dome seeds, so domes never repeat a scene's lighting 0/1."""
DOME_DOMAIN = "train"
"""The sky domain of every dome (``model.synth.sky.SKY_MODELS``): the OOD-reserved models are left out."""
ENV_RES = (128, 256)
EXPOSURE_FIT = {  # ln(k * E_h): mean and std, by sunny; fit_exposure on train_photo_v4 (558 samples, 0.4.0)
    True: (1.63, 0.81),
    False: (1.35, 0.91),
}
"""The domes' exposure: ln(k·E_h) drawn from a normal with these (mean, std), by sunny, to match the scene samples'.
Shards record the fit they were drawn with (manifest ``runs[].exposure_fit``)."""

_EVAL = None


def _evaluator(threads=None):
    global _EVAL
    if _EVAL is None:
        from model.synth.render import HosekWilkie

        _EVAL = HosekWilkie(threads=threads)
    return _EVAL


def sample_domes(seeds, threads: int | None = None, exposure_fit: dict | None = None,
                 env_res: tuple[int, int] = ENV_RES) -> dict:
    """Domes for the given seeds (deterministic per seed).

    Returns:
        dict with ``dome`` (N, 3, 32, 128) float32 linear k·L with the sun splatted, ``sun_dir`` (N, 3)
        float32 (toward the sun, lighting frame; defined even when not sunny), ``sunny`` (N,) bool,
        ``seed`` (N,) int64, ``exposure_k`` (N,) float32, ``sun_irradiance`` (N, 3) float32 (k·E_sun, 0 if
        not sunny), ``condition`` (N,) int8 (0 clear, 1 partly, 2 overcast).
    """
    from model.synth.generate import splat

    ev = _evaluator(threads)
    fit = exposure_fit or EXPOSURE_FIT
    dirs = sky.envmap_directions(*env_res)
    seeds = [int(s) for s in seeds]
    n = len(seeds)
    out = {"dome": np.zeros((n, 3, 32, 128), np.float32), "sun_dir": np.zeros((n, 3), np.float32),
           "sunny": np.zeros(n, bool), "seed": np.array(seeds, np.int64), "exposure_k": np.zeros(n, np.float32),
           "sun_irradiance": np.zeros((n, 3), np.float32), "condition": np.zeros(n, np.int8)}
    for i, s in enumerate(seeds):
        sp = sky.sample_sky(s, DOME_STREAM, domain=DOME_DOMAIN)
        sv = sky.sun_vector(sp.sun_el, sp.sun_az)
        hw, esun = ev.evaluate(sv, sp.turbidity, sp.albedo, dirs)
        res = sky.compose(sp, dirs, hw, esun)
        d = sky.dome(res["env"], ss=2)
        if res["sunny"]:
            d = splat(d, sv, res["sun_irradiance"])
        mu, sd = fit[bool(res["sunny"])]
        rng = np.random.default_rng([s, 0xE4])
        k = math.exp(mu + sd * float(rng.standard_normal())) / max(res["horizontal_illuminance"], 1e-9)
        out["dome"][i] = (d * k).transpose(2, 0, 1)
        out["sun_dir"][i] = sv
        out["sunny"][i] = res["sunny"]
        out["exposure_k"][i] = k
        out["sun_irradiance"][i] = res["sun_irradiance"] * k
        out["condition"][i] = sky.CONDITIONS.index(sp.condition)
    return out


def write_dome_shards(out: Path, seeds: range, per_shard: int = 1000, shard: tuple[int, int] = (0, 1),
                      threads: int | None = None) -> list[Path]:
    """npz shards ``domes_{a:07d}_{b:07d}.npz`` of ``per_shard`` seeds each; skips existing shards (resumable)."""
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    starts = list(range(seeds.start, seeds.stop, per_shard))
    k, nsh = shard
    starts = [a for j, a in enumerate(starts) if j % nsh == k]
    man = out / "manifest.json"
    meta = json.loads(man.read_text()) if man.exists() else {"kind": "domes", "runs": []}
    meta.update(generator_version=GENERATOR_VERSION, env_res=list(ENV_RES), exposure_fit={str(a): b for a, b in
                                                                                            EXPOSURE_FIT.items()},
                sky_domain=DOME_DOMAIN, sky_model=getattr(sky, "SKY_MODELS", {}).get(DOME_DOMAIN))
    meta["runs"].append({"seeds": [seeds.start, seeds.stop], "per_shard": per_shard, "shard": f"{k}/{nsh}",
                         "exposure_fit": {str(a): b for a, b in EXPOSURE_FIT.items()}})
    man.write_text(json.dumps(meta, indent=1))
    paths = []
    for a in tqdm(starts, unit="shard", mininterval=10):
        b = min(a + per_shard, seeds.stop)
        p = out / f"domes_{a:07d}_{b:07d}.npz"
        paths.append(p)
        if p.exists():
            continue
        d = sample_domes(range(a, b), threads=threads)
        tmp = out / f".tmp_{p.stem}_{os.getpid()}.npz"
        np.savez(tmp, **d)
        os.replace(tmp, p)
        print(f"{p.name}: {int(d['sunny'].sum())}/{len(d['sunny'])} sunny", flush=True)
    return paths


def fit_exposure(dataset: Path) -> dict:
    """Mean/std of ln(k * E_h) by sunny over a rendered dataset's meta.json files."""
    vals = {True: [], False: []}
    for m in Path(dataset).expanduser().glob("*/meta.json"):
        j = json.loads(m.read_text())
        e = j.get("horizontal_illuminance_k")
        if e and e > 0:
            vals[bool(j["sunny"])].append(math.log(e))
    return {k: (float(np.mean(v)), float(np.std(v)), len(v)) for k, v in vals.items() if v}
