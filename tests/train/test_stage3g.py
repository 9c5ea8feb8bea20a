"""Stage 3g: cached frozen-trunk features, mirrored labels, soft sun targets, and the stage on a fake dataset."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
from PIL import Image
import pytest
import torch

from model import LightingModel
from model.lighting.frame import elaz_to_dir
from model.lighting.panorama import dir_to_pixel
from model.lighting.sun import NO_SUN, sun_class
from model.train.cli import main as train_main
from model.data.samples import pack
from model.train.stages import soft_sun_targets
from model.train.trunk_cache import (Variant, _variant_images, build_fused_cache, build_trunk_cache, mirror_dir,
                                     mirror_dome)
from tests.train.fake_data import make_fake_dataset


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    return make_fake_dataset(tmp_path_factory.mktemp("fake3g"), scenes=2, lightings=2, probes=4, seed=3)


class TestMirror:
    @pytest.mark.parametrize("az_deg", [-170.0, -91.0, -33.0, 0.5, 47.0, 133.0, 179.0])
    def test_dome_and_direction_agree(self, az_deg):
        """The mirrored direction lands in the mirrored dome's column (c → 127 − c) and the same row.

        (Azimuths on a column edge are left out: cells are half-open, so an edge maps to the neighbour.)"""
        d = elaz_to_dir(torch.tensor([math.radians(30.0)]), torch.tensor([math.radians(az_deg)]))
        r, c = dir_to_pixel(d, 32)
        dome = torch.zeros(1, 3, 32, 128)
        dome[0, :, int(r), int(c)] = 1.0
        r2, c2 = dir_to_pixel(mirror_dir(d), 32)
        flipped = mirror_dome(dome)
        assert int(r2) == int(r) and flipped[0, 0, int(r2), int(c2)] == 1.0

    def test_mirror_is_an_involution_and_keeps_elevation(self):
        d = torch.nn.functional.normalize(torch.randn(20, 3), dim=1)
        assert torch.allclose(mirror_dir(mirror_dir(d)), d)
        assert torch.allclose(mirror_dir(d)[:, 2], d[:, 2])

    def test_photo_variant_is_deterministic_and_mirrored(self):
        img = torch.rand(2, 3, 240, 320)
        idx = np.array([4, 9])
        a = _variant_images(img, idx, Variant(True, 1))
        b = _variant_images(img, idx, Variant(True, 1))
        c = _variant_images(img, idx, Variant(False, 1))
        assert torch.equal(a, b) and torch.equal(a, torch.flip(c, dims=[-1]))
        assert not torch.equal(c, img)  # the camera shift changed the photo
        assert torch.equal(_variant_images(img, idx, Variant(False, None)), img)


class TestSoftTargets:
    def test_rows_are_distributions_peaked_at_the_true_cell(self):
        d = elaz_to_dir(torch.tensor([0.3, 1.2, 0.05]), torch.tensor([2.0, -1.0, 3.1]))
        sunny = torch.tensor([True, True, False])
        t = soft_sun_targets(d, sunny, 6.0)
        assert torch.allclose(t.sum(1), torch.ones(3))
        hard = sun_class(d, sunny)
        assert torch.equal(t.argmax(1), hard)
        assert t[2, NO_SUN] == 1.0 and t[0, NO_SUN] == 0.0
        assert 0.1 < float(t[0].max()) < 0.99  # spread over neighbours

    def test_zero_width_is_one_hot(self):
        d = elaz_to_dir(torch.tensor([0.7]), torch.tensor([-2.5]))
        t = soft_sun_targets(d, torch.tensor([True]), 0.0)
        assert t.sum() == 1.0 and t[0, sun_class(d, torch.tensor([True]))[0]] == 1.0


def _effnet_tiny_run(fake, home, run_name):
    """A tiny model with the shipped estimator's parts (frozen pretrained trunk, compact sun head, irradiance head),
    built before any stage and given to the run with --from; stages 1 and 2 run on it."""
    src = home / f"{run_name}-init.pt"
    LightingModel.build("tiny", seed=0, estimator={"backbone": "effnet_lite0", "sun_head": "compact",
                                                   "sun_irradiance_head": True}).save(src)
    common = ["--run", run_name, "--data", str(fake), "--batch", "2", "--steps", "1"]
    assert train_main(["stage1", "--from", str(src), *common]) == 0
    assert train_main(["stage2", *common]) == 0


def _finetune(run, fake, preset, batch=4, *extra):
    return train_main(["finetune", "--preset", preset, "--run", run, "--data", str(fake), "--batch", str(batch),
                       "--steps", "2", "--set", "n_shift=1", "--no-progress", *extra])


def _changed(a, b) -> set[str]:
    sa, sb = a.state_dict(), b.state_dict()
    return {".".join(k.split(".")[:2]) for k in sa if not torch.equal(sa[k], sb[k])}


@pytest.mark.slow
def test_cached_feature_presets(fake, home):
    _effnet_tiny_run(fake, home, "g")
    run = home / "runs" / "g"
    before = LightingModel.load(run / "model.pt")
    assert _finetune("g", fake, "global-heads") == 0
    log = [json.loads(x) for x in (run / "global-heads.jsonl").read_text().splitlines()]
    assert log[-1]["step"] == 2 and math.isfinite(log[-1]["loss/total"]) and 0 <= log[-1]["loss/acc_top1"] <= 1
    after = LightingModel.load(run / "model.pt")
    rec = after.meta["stages"]["global-heads"]
    assert rec["preset"] == "global-heads" and rec["stage"] == "finetune" and rec["done"]
    # what trains is what the preset names: the fusion and the global heads, nothing else
    assert _changed(before, after) == {"estimator.backbone", "estimator.sky_code_head", "estimator.sun_code_head",
                                       "estimator.sun_position_head"}
    trunk_b, trunk_a = before.estimator.backbone.trunk.state_dict(), after.estimator.backbone.trunk.state_dict()
    assert all(torch.equal(trunk_a[k], trunk_b[k]) for k in trunk_b)  # the trunk stayed frozen
    # the full stage 3 continues from there
    assert train_main(["stage3", "--run", "g", "--data", str(fake), "--batch", "2", "--steps", "1"]) == 0
    mid = LightingModel.load(run / "model.pt")
    assert set(mid.meta["stages"]) >= {"stage1", "stage2", "global-heads", "stage3"}
    assert torch.equal(mid.estimator.sun_irradiance_head.state_dict()["layers.conv6.conv.bias"],
                       after.estimator.sun_irradiance_head.state_dict()["layers.conv6.conv.bias"])  # no loss: frozen
    # heads: the global heads only, on cached F_global; the fusion stays as stage 3 left it
    assert _finetune("g", fake, "heads") == 0
    end = LightingModel.load(run / "model.pt")
    assert _changed(mid, end) == {"estimator.sky_code_head", "estimator.sun_code_head", "estimator.sun_position_head"}
    assert end.meta["stages"]["heads"]["steps"] == 2
    # sun-position: the model's own head (the architecture is the built one) alone
    assert _finetune("g", fake, "sun-position") == 0
    s3 = LightingModel.load(run / "model.pt")
    assert s3.cfg == end.cfg and _changed(end, s3) == {"estimator.sun_position_head"}
    log = [json.loads(x) for x in (run / "sun-position.jsonl").read_text().splitlines()]
    assert "loss/sun_cos" in log[-1] and "loss/sky_code" not in log[-1] and math.isfinite(log[-1]["loss/total"])
    # visibility: the visibility head alone, on the same cached F_global; a second round under its own record
    assert _finetune("g", fake, "visibility", 2) == 0
    v3 = LightingModel.load(run / "model.pt")
    assert _changed(s3, v3) == {"estimator.visibility_head"}
    log = [json.loads(x) for x in (run / "visibility.jsonl").read_text().splitlines()]
    assert math.isfinite(log[-1]["loss/vis"]) and 0 <= log[-1]["loss/acc_sunny"] <= 1
    assert _finetune("g", fake, "visibility", 2, "--as", "visibility-2") == 0
    assert {"visibility", "visibility-2"} <= set(LightingModel.load(run / "model.pt").meta["stages"])
    v3 = LightingModel.load(run / "model.pt")
    # sun-code: the sun-code head alone, with the measured sun-energy term; nothing else moves
    assert _finetune("g", fake, "sun-code") == 0
    e3 = LightingModel.load(run / "model.pt")
    assert _changed(v3, e3) == {"estimator.sun_code_head"}
    log = [json.loads(x) for x in (run / "sun-code.jsonl").read_text().splitlines()]
    assert "loss/sun_energy" in log[-1] and "loss/pano_sky" not in log[-1] and math.isfinite(log[-1]["loss/sun_energy"])
    # irradiance: the model's irradiance head, started from the sun-code head's layers; nothing else moves
    assert _finetune("g", fake, "irradiance") == 0
    i3 = LightingModel.load(run / "model.pt")
    assert i3.cfg == e3.cfg and _changed(e3, i3) == {"estimator.sun_irradiance_head"}
    head, code = i3.estimator.sun_irradiance_head.state_dict(), i3.estimator.sun_code_head.state_dict()
    assert head["layers.conv6.conv.weight"].shape[0] == 1
    assert not torch.equal(head["layers.conv1.conv.weight"], code["layers.conv1.conv.weight"])  # it trained
    torch.testing.assert_close(head["layers.conv1.conv.weight"], code["layers.conv1.conv.weight"], atol=0.05, rtol=0)
    st = i3.meta["stages"]["irradiance"]
    assert st["steps"] == 2 and st["sunny_photos"] == int(np.asarray(pack(fake).sunny).sum())
    log = [json.loads(x) for x in (run / "irradiance.jsonl").read_text().splitlines()]
    assert math.isfinite(log[-1]["loss/irradiance"]) and math.isfinite(log[-1]["loss/abs_log_median"])
    with torch.no_grad():
        g = i3.global_lighting(i3.encode(torch.rand(1, 3, 240, 320)))
    assert g.sun_irradiance is not None and torch.isfinite(g.sun_irradiance).all()


def test_cached_presets_refuse_a_model_without_the_frozen_trunk(fake, home, capsys):
    common = ["--run", "nofrozen", "--data", str(fake), "--batch", "2", "--steps", "1", "--no-progress"]
    assert train_main(["stage1", "--model", "tiny", *common]) == 0
    assert train_main(["stage2", *common]) == 0
    with pytest.raises(SystemExit, match="frozen pretrained trunk"):
        train_main(["finetune", "--preset", "visibility", *common])
    with pytest.raises(SystemExit):
        train_main(["finetune", *common])
    assert "required: --preset" in capsys.readouterr().err


@pytest.mark.slow
def test_trunk_cache_matches_live_trunk(fake, tmp_path):
    m = LightingModel.build("tiny", estimator={"backbone": "effnet_lite0"})
    data = pack(fake, cache=tmp_path / "c", progress=False)
    variants = [Variant(False, None), Variant(True, 0)]
    cache = build_trunk_cache(m, data, variants, sky_clip=50.0, cache_root=tmp_path / "tc", batch=3, progress=False)
    idx = np.array([3, 1])
    img = data.batch(idx)["image"]
    with torch.no_grad():
        for j, v in enumerate(variants):
            live = m.estimator.backbone.features(_variant_images(img, idx, v))
            got = cache.take(idx, np.array([j, j]))
            for a, b in zip(got, live):
                assert a.shape == b.shape
                assert torch.allclose(a, b, rtol=1e-2, atol=1e-2 * float(b.abs().max()))
    # the fused cache holds the fusion's output of the cached trunk features
    fused = build_fused_cache(m, cache, batch=4, progress=False)
    with torch.no_grad():
        ref = m.estimator.backbone.fusion(cache.take(idx, np.array([1, 1])))
    got = fused.take(idx, np.array([1, 1]))[0]
    assert got.shape == ref.shape and torch.allclose(got, ref, rtol=1e-2, atol=1e-2 * float(ref.abs().max()))
    # mirrored code labels are the encoders' codes of the mirrored dome
    G = mirror_dome(data.batch([2])["sky"])
    from model.lighting.tonemap import tonemap

    with torch.no_grad():
        z = m.sky_encoder(tonemap(G.clamp_max(50.0)))
    assert torch.allclose(cache.z_sky_flip[2:3], z, atol=1e-5)
    # a second build finds the finished cache and does not recompute
    stamp = (cache.path / "features.npy").stat().st_mtime_ns
    again = build_trunk_cache(m, data, variants, sky_clip=50.0, cache_root=tmp_path / "tc", progress=False)
    assert again.path == cache.path and (cache.path / "features.npy").stat().st_mtime_ns == stamp


@pytest.mark.slow
def test_trunk_cache_grown_dataset_reuses_its_prefix(fake, tmp_path):
    """A dataset that grew computes only its new samples; the copied rows equal a fresh build's."""
    from model.data.samples import PackedDataset

    m = LightingModel.build("tiny", estimator={"backbone": "effnet_lite0"})
    full = pack(fake, cache=tmp_path / "c", progress=False)
    variants = [Variant(False, None), Variant(True, 0)]

    def subset(n):
        return PackedDataset(**{**full.__dict__, "names": full.names[:n]})

    small = build_trunk_cache(m, subset(len(full) - 2), variants, sky_clip=50.0, cache_root=tmp_path / "tc", progress=False)
    grown = build_trunk_cache(m, full, variants, sky_clip=50.0, cache_root=tmp_path / "tc", progress=False)
    assert grown.path != small.path
    prog = json.loads((grown.path / "progress.json").read_text())
    meta = json.loads((grown.path / "meta.json").read_text())
    assert prog["done"] == len(full) and Path(meta.get("copied_from", "")).name == small.path.name
    assert meta["copied"] == len(full) - 2
    fresh = build_trunk_cache(m, full, variants, sky_clip=50.0, cache_root=tmp_path / "other", progress=False)
    a, b = np.asarray(grown.features), np.asarray(fresh.features)
    assert a.shape == b.shape and np.allclose(a.astype(np.float32), b.astype(np.float32), atol=2e-3, rtol=1e-2)
    # a dataset cut short (its last scenes kept out) is copied whole from a longer cache: nothing to compute
    cut = build_trunk_cache(m, subset(len(full) - 3), variants, sky_clip=50.0, cache_root=tmp_path / "tc", progress=False)
    cmeta = json.loads((cut.path / "meta.json").read_text())
    assert cmeta["copied"] == len(full) - 3 and cmeta["copied_from"] in (str(grown.path), str(small.path))
    assert np.array_equal(np.asarray(cut.features), a[: len(full) - 3])
    # another trunk's cache is not reused
    m2 = LightingModel.build("tiny", seed=1, estimator={"backbone": "effnet_lite0"})
    with torch.no_grad():
        for p in m2.estimator.backbone.trunk.parameters():
            p.mul_(1.01)
    other = build_trunk_cache(m2, full, variants, sky_clip=50.0, cache_root=tmp_path / "tc", progress=False)
    assert "copied_from" not in json.loads((other.path / "meta.json").read_text())


@pytest.mark.slow
def test_trunk_cache_reuses_samples_wherever_they_sit(fake, tmp_path, monkeypatch):
    """New samples that sort between old ones (a render filling a gap of scene seeds) do not make the whole cache
    recompute: every shared sample's row is copied by name, only the new one is computed, and an interrupted fill
    resumes from the rows it finished."""
    from model.data.samples import PackedDataset
    from model.train import trunk_cache as tc

    m = LightingModel.build("tiny", estimator={"backbone": "effnet_lite0"})
    full = pack(fake, cache=tmp_path / "c", progress=False)
    variants = [Variant(False, None), Variant(True, 0)]
    keep = np.array([0, 2, 3])
    arrays = {k: (v[keep] if isinstance(v, np.ndarray) and len(v) == len(full) else v)
              for k, v in full.__dict__.items()}
    gap = PackedDataset(**{**arrays, "names": [full.names[i] for i in keep]})
    old = build_trunk_cache(m, gap, variants, sky_clip=50.0, cache_root=tmp_path / "tc", progress=False)

    computed = []
    real_rows = tc._rows

    def counting_rows(bb, data, vs, idx):
        computed.extend(np.asarray(idx).tolist())
        return real_rows(bb, data, vs, idx)

    with monkeypatch.context() as mp:
        mp.setattr(tc, "_rows", counting_rows)
        grown = build_trunk_cache(m, full, variants, sky_clip=50.0, cache_root=tmp_path / "tc", progress=False)
    meta = json.loads((grown.path / "meta.json").read_text())
    assert meta["copied"] == 3 and Path(meta["copied_from"]) == old.path
    assert sorted(computed) == [0, 1, 3]  # the new sample 1, plus the first and last shared rows as a check
    assert json.loads((grown.path / "progress.json").read_text())["done"] == len(full)
    fresh = build_trunk_cache(m, full, variants, sky_clip=50.0, cache_root=tmp_path / "fresh", progress=False)
    a, b = np.asarray(grown.features).astype(np.float32), np.asarray(fresh.features).astype(np.float32)
    close = lambda x, y: np.allclose(x, y, atol=2e-3, rtol=1e-2)  # noqa: E731
    assert close(a[:, 0], b[:, 0])  # clean variant: the same wherever the sample sat
    assert close(a[0], b[0]) and close(a[1], b[1])  # unmoved and new samples: every variant
    assert np.array_equal(np.asarray(grown.features)[2], np.asarray(old.features)[1])  # moved: copied as it was

    # an interrupted fill resumes: forget one finished row and rebuild; only that row is computed
    filled = np.load(grown.path / "filled.npy")
    filled[2] = False
    tc._save_filled(grown.path, filled)
    computed.clear()
    monkeypatch.setattr(tc, "_rows", counting_rows)
    again = build_trunk_cache(m, full, variants, sky_clip=50.0, cache_root=tmp_path / "tc", progress=False)
    assert computed == [2] and json.loads((again.path / "progress.json").read_text())["done"] == len(full)


class TestExpectedDirectionLoss:
    def test_peaked_at_truth_is_near_zero_and_wrong_is_large(self):
        from model.lighting.sun import cell_to_elaz
        from model.train.stages import expected_direction_loss

        el, az = cell_to_elaz(torch.tensor([100, 116]))
        d = elaz_to_dir(el, az).float()
        logits = torch.full((2, 257), -30.0)
        logits[0, 100] = 30.0  # right cell
        logits[1, 100] = 30.0  # the other sample's truth is cell 116
        loss_each = [float(expected_direction_loss(logits[i:i + 1], d[i:i + 1], torch.tensor([True])))
                     for i in range(2)]
        assert loss_each[0] < 1e-4 and loss_each[1] > 0.2
        # a flat distribution's mean points at the zenith: a low sun is far from it; sunless items are ignored
        flat = torch.zeros(1, 257)
        low = elaz_to_dir(torch.tensor(math.radians(5.0)), torch.tensor(0.3))[None].float()
        assert float(expected_direction_loss(flat, low, torch.tensor([True]))) > 0.8
        assert float(expected_direction_loss(logits[1:2], d[1:2], torch.tensor([False]))) == 0.0

    def test_has_gradient_toward_the_truth(self):
        from model.train.stages import expected_direction_loss

        d = elaz_to_dir(torch.tensor(math.radians(30.0)), torch.tensor(math.radians(40.0)))[None].float()
        logits = torch.zeros(1, 257, requires_grad=True)
        expected_direction_loss(logits, d, torch.tensor([True])).backward()
        true_cell = int(sun_class(d, torch.tensor([True])))
        assert logits.grad[0, true_cell] < 0  # raising the true cell's logit lowers the loss


@pytest.mark.slow
def test_trunk_cache_prefix_from_another_dataset_of_the_same_samples(fake, tmp_path):
    """Datasets of symlinks to one store's samples (train_s3 ⊂ train_s4) share the cache work: the grown one copies
    the smaller one's rows from that dataset's .packed folder; a dataset with the same sample names but other photos
    is refused by recomputing the first and last rows."""
    m = LightingModel.build("tiny", estimator={"backbone": "effnet_lite0"})
    variants = [Variant(False, None), Variant(True, 0)]
    names = sorted(p.name for p in fake.iterdir() if (p / "meta.json").exists())
    data_dir = tmp_path / "data"
    for ds, keep in (("small", names[:-2]), ("grown", names)):
        (data_dir / ds).mkdir(parents=True)
        for n in keep:
            (data_dir / ds / n).symlink_to(fake / n)
    other = data_dir / "other"  # the same names, different photos
    shutil.copytree(fake, other, ignore=shutil.ignore_patterns(".packed"))
    for n in names:
        img = np.asarray(Image.open(other / n / "image.png"))
        Image.fromarray(255 - img).save(other / n / "image.png")

    small = build_trunk_cache(m, pack(data_dir / "small", progress=False), variants, sky_clip=50.0, progress=False)
    grown = build_trunk_cache(m, pack(data_dir / "grown", progress=False), variants, sky_clip=50.0, progress=False)
    meta = json.loads((grown.path / "meta.json").read_text())
    assert grown.path.parent == data_dir / "grown" / ".packed"
    assert Path(meta["copied_from"]) == small.path and meta["copied"] == len(names) - 2
    a = np.asarray(grown.features)[: len(names) - 2].astype(np.float32)
    assert np.array_equal(a, np.asarray(small.features).astype(np.float32))

    odata = pack(other, progress=False)
    o = build_trunk_cache(m, odata, variants, sky_clip=50.0, progress=False)
    assert "copied_from" not in json.loads((o.path / "meta.json").read_text())
    fresh = np.asarray(o.features).astype(np.float32)
    assert not np.allclose(fresh, np.asarray(grown.features).astype(np.float32), atol=2e-3, rtol=1e-2)
