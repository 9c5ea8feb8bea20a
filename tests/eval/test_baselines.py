"""The mean-lighting baseline: averages, sun, cache."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from model.eval.baselines import MeanLighting, load_mean_lighting, mean_lighting
from model.exr import read_exr
from model.lighting.frame import dir_to_elaz
from tests.train.fake_data import make_fake_dataset


@pytest.fixture(scope="module")
def train_dir(tmp_path_factory):
    return make_fake_dataset(tmp_path_factory.mktemp("train"), scenes=2, lightings=2, probes=4, seed=3)


class TestMeanLighting:
    def test_smoke(self, train_dir):
        b = mean_lighting(train_dir, progress=False)
        dirs = sorted(p for p in train_dir.iterdir() if p.is_dir())
        sky = np.mean([read_exr(d / "sky.exr") for d in dirs], axis=0)
        probe = np.mean([read_exr(d / f"local_{i}.exr") for d in dirs for i in range(4)], axis=0)
        assert torch.allclose(b.dome, torch.from_numpy(sky).permute(2, 0, 1), rtol=1e-5)
        assert torch.allclose(b.probe, torch.from_numpy(probe).permute(2, 0, 1), rtol=1e-5)
        assert b.info["n_samples"] == 4 and b.info["n_probes"] == 16 and b.info["sunny_fraction"] == 0.75
        assert b.has_sun  # 3 of 4 fake samples are sunny
        # the fake suns all sit at dome pixel (5, 70): the mean dome's brightest pixel
        el, az = dir_to_elaz(b.sun_dir)
        assert float(el) == pytest.approx(np.radians(90 - 5.5 * 180 / 64), abs=1e-5)
        assert float(az) == pytest.approx(np.radians(70.5 * 360 / 128 - 180), abs=1e-5)

    def test_predict(self, train_dir):
        b = mean_lighting(train_dir, limit=2, progress=False)
        p = b.predict(3, 5)
        assert p["dome"].shape == (3, 3, 32, 128) and p["P_local"].shape == (3, 5, 3, 64, 128)
        assert p["has_sun"].tolist() == [True] * 3 and p["vis_class"].shape == (3, 5)

    def test_cache(self, train_dir, home):
        a = load_mean_lighting(train_dir, progress=False)
        cache = home / "cache" / "baselines"
        files = list(cache.glob("*.pt"))
        assert len(files) == 1 and a.info["cache"] == str(files[0])
        b = load_mean_lighting(train_dir, progress=False)  # from the cache
        assert torch.equal(a.dome, b.dome) and b.info == a.info
        c = load_mean_lighting(files[0])  # a baseline file given directly
        assert torch.equal(a.probe, c.probe) and c.has_sun == a.has_sun
        d = load_mean_lighting(train_dir, limit=1, progress=False)  # another key
        assert len(list(cache.glob("*.pt"))) == 2 and d.info["n_samples"] == 1
        assert torch.load(files[0], weights_only=True)["format"] == "urbanlight-mean-lighting"

    def test_exception(self, tmp_path):
        with pytest.raises(FileNotFoundError):
            load_mean_lighting(tmp_path / "nope")
        with pytest.raises(FileNotFoundError):
            mean_lighting(tmp_path, progress=False)
        with pytest.raises(ValueError):
            MeanLighting.from_dict({"format": "other", "info": json.dumps({})})
