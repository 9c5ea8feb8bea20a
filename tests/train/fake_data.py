"""A tiny dataset in the sample layout of SPEC §3 with random but well-formed content (for training tests)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

from model.exr import write_exr, write_mask_png


def make_fake_dataset(root: Path, scenes: int = 2, lightings: int = 2, probes: int = 4, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    root = Path(root)
    for s in range(scenes):
        pixels = [[int(rng.integers(0, 320)), int(rng.integers(0, 240))] for _ in range(probes)]
        masks = [rng.random((64, 128)) > 0.5 for _ in range(probes)]
        for li in range(lightings):
            d = root / f"{s:07d}_{li}"
            d.mkdir(parents=True, exist_ok=True)
            sunny = bool((s + li) % 3 != 2)
            Image.fromarray(rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)).save(d / "image.png")
            sky = rng.random((32, 128, 3)).astype(np.float32)
            if sunny:
                sky[5, 70] = 5000.0
            write_exr(d / "sky.exr", sky)
            for i in range(probes):
                write_exr(d / f"local_{i}.exr", (rng.random((64, 128, 3)) * 2).astype(np.float32))
                write_mask_png(d / f"local_{i}_mask.png", masks[i])
            write_mask_png(d / "visibility.png", rng.random((240, 320)) > 0.5)
            meta = {"sunny": sunny, "sun": {"azimuth_deg": 20.0, "elevation_deg": 70.0} if sunny else None,
                    "camera": {"fov_h_deg": 60.0, "pitch_deg": 0.0, "height_m": 1.6}, "exposure_k": 1.0,
                    "pixels": pixels, "pixel_sun_visible": [bool(i % 2) for i in range(probes)],
                    "pixel_normal": [[0.0, 0.0, 1.0]] * probes, "scene_id": s, "lighting_id": li, "seed": s}
            (d / "meta.json").write_text(json.dumps(meta))
    return root
