"""In-place upgrades of rendered data sets to a later generator's labels, where the change needs no new render.

``python -m model.synth denoise-probes --data DIR`` gives a generator-0.4.0 set of full samples the local-panorama
labels of 0.5.0: each ``local_{i}.exr`` is k·(L + v·sun splat); the sun part, known from ``meta.json``
(``sun_direction``, ``sun_irradiance`` = k·E_sun, ``probe_sun_visible``), is taken off, the radiance k·L is denoised
on the probe's surface pixels (``local_{i}_mask.png``) by :func:`model.synth.denoise.denoise_probe`, and the sun
put back, as ``generate.probe_labels`` does for a new render. ``meta.render.probes_denoised`` marks a done sample
(so a second run skips it); until then each label's original is kept as ``.orig_local_{i}.exr`` and read from there,
so an interrupted run resumes without denoising a label twice. The set's packed cache (``.packed``) is removed, as
its arrays hold the old labels.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

__all__ = ["denoise_probes", "denoise_sample_probes"]


def denoise_sample_probes(d: Path) -> bool:
    """Upgrade one sample directory in place; False if it has no probes or is done already."""
    from model.exr import read_exr, read_mask_png, write_exr
    from model.synth.denoise import denoise_probe
    from model.synth.generate import sun_pixels

    d = Path(d)
    meta = json.loads((d / "meta.json").read_text())
    render = meta.setdefault("render", {})
    n = len(meta.get("pixels", []))
    if render.get("probes_denoised") or n == 0:
        return False
    sunny = bool(meta["sunny"])
    sun = sun_pixels(meta["sun_direction"], meta["sun_irradiance"]) if sunny else np.zeros((64, 128, 3), np.float32)
    vis = meta.get("probe_sun_visible") or [False] * n
    for i in range(n):
        orig = d / f".orig_local_{i}.exr"  # the 0.4.0 label, kept until the sample is marked done
        if not orig.exists():
            shutil.copy2(d / f"local_{i}.exr", d / f".tmp_orig_local_{i}.exr")
            os.replace(d / f".tmp_orig_local_{i}.exr", orig)
        lab = read_exr(orig)
        surface = read_mask_png(d / f"local_{i}_mask.png") > 0.5
        add = sun * float(bool(vis[i]) and sunny)
        out = denoise_probe(np.clip(lab - add, 0.0, None), surface) + add
        tmp = d / f".tmp_local_{i}.exr"
        write_exr(tmp, out)
        os.replace(tmp, d / f"local_{i}.exr")
    render["probes_denoised"] = True
    meta["probes_denoised_in_place"] = True
    tmp = d / ".tmp_meta.json"
    tmp.write_text(json.dumps(meta, indent=1))
    os.replace(tmp, d / "meta.json")
    for i in range(n):
        (d / f".orig_local_{i}.exr").unlink(missing_ok=True)
    return True


def denoise_probes(root: Path, progress: bool = True) -> dict:
    """Upgrade every finished sample of ``root``; returns {upgraded, skipped}."""
    from tqdm import tqdm

    from model.data.samples import list_samples

    root = Path(root).expanduser()
    dirs = list_samples(root)
    up = 0
    for d in tqdm(dirs, unit="sample", disable=not progress, mininterval=10):
        up += denoise_sample_probes(d)
    if up and (root / ".packed").exists():
        shutil.rmtree(root / ".packed")
    return {"upgraded": up, "skipped": len(dirs) - up}
