"""Photo-only samples (no probes) pack with zero probes; a set mixing them with full samples is refused."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from model.exr import write_exr, write_mask_png
from model.data.samples import pack


def _photo_sample(root, name, sunny, seed):
    d = root / name
    d.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    Image.fromarray(rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)).save(d / "image.png")
    write_exr(d / "sky.exr", rng.uniform(0, 2, (32, 128, 3)).astype(np.float32))
    write_mask_png(d / "visibility.png", rng.random((240, 320)) > 0.5 if sunny else np.zeros((240, 320), bool))
    meta = {"kind": "photo", "sunny": sunny, "sun": {"elevation_deg": 30.0, "azimuth_deg": 10.0} if sunny else None,
            "pixels": [], "pixel_sun_visible": [], "scene_id": seed, "exposure_k": 2.0}
    (d / "meta.json").write_text(json.dumps(meta))
    return d


def test_photo_only_set_packs_without_probes(tmp_path):
    root = tmp_path / "photos"
    _photo_sample(root, "0100000_0", True, 1)
    _photo_sample(root, "0100001_0", False, 2)
    ds = pack(root, progress=False)
    assert len(ds) == 2 and ds.local.shape == (2, 0, 64, 128, 3) and ds.pixels.shape == (2, 0, 2)
    b = ds.batch([1, 0])
    assert b["image"].shape == (2, 3, 240, 320) and b["sunny"].tolist() == [False, True]
    assert b["vis"][0].sum() == 0 and b["vis"][1].sum() > 0
    ds2 = pack(root, progress=False)  # the cache is reused
    assert ds2.local.shape[1] == 0 and ds2.names == ds.names


def test_mixed_set_is_refused(tmp_path):
    root = tmp_path / "mixed"
    _photo_sample(root, "0100000_0", True, 1)
    d = _photo_sample(root, "0100001_0", True, 2)
    m = json.loads((d / "meta.json").read_text())
    m.update(kind="full", pixels=[[1, 2]] * 4)
    (d / "meta.json").write_text(json.dumps(m))
    with pytest.raises(ValueError, match="photo-only"):
        pack(root, progress=False)
