"""Fine-tuning preset trunk-sun: what trains, what stays, the distillation's starting point, labels, resuming."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from model import LightingModel
from model.data.samples import pack
from model.train import trunk_sun as T
from model.train.trunk_cache import build_trunk_cache, default_variants
from tests.train.fake_data import make_fake_dataset

CFG = T.TrunkSunConfig(steps=3, batch=4, sub_batch=2, pixel_every=1, warmup=1, eval_every=2, local_pixels=4)


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    return make_fake_dataset(tmp_path_factory.mktemp("fake_ts"), scenes=2, lightings=2, probes=4, seed=5)


def _snapshot(mod: torch.nn.Module) -> dict:
    return {k: v.detach().clone() for k, v in mod.state_dict().items()}


def _same(a: dict, b: dict) -> bool:
    return all(torch.equal(a[k], b[k]) for k in a)


def test_trains_the_upper_trunk_and_heads_and_nothing_else(fake, tmp_path):
    m = LightingModel.load()
    est = m.estimator
    stages = est.backbone.trunk.stages
    before = {"early": _snapshot(stages[:5]), "upper": _snapshot(stages[5:]), "fusion": _snapshot(est.backbone.fusion),
              "sun_pos": _snapshot(est.sun_position_head), "vis": _snapshot(est.visibility_head),
              "hourglass": _snapshot(est.local_feature), "local_head": _snapshot(est.local_code_head),
              "D_sky": _snapshot(m.sky_decoder), "E_sky": _snapshot(m.sky_encoder)}
    rec = T.train_trunk_sun(m, [fake], tmp_path / "run", CFG, log=lambda s: None)
    assert rec["steps"] == 3 and rec["photos"] == 4
    assert rec["data"]["n"] == 4 and rec["data"]["scenes"] == [[0, 1]]  # what model.eval checks overlap against
    for k in ("upper", "fusion", "sun_pos", "vis"):
        assert not _same(before[k], _snapshot({"upper": stages[5:], "fusion": est.backbone.fusion,
                                               "sun_pos": est.sun_position_head, "vis": est.visibility_head}[k])), k
    for k, mod in (("early", stages[:5]), ("hourglass", est.local_feature), ("local_head", est.local_code_head),
                   ("D_sky", m.sky_decoder), ("E_sky", m.sky_encoder)):
        assert _same(before[k], _snapshot(mod)), k


def test_distillation_starts_at_zero_and_labels_follow_the_mirror(fake):
    m = LightingModel.load()
    sc = T._sky_clip(m)
    data = pack(fake, progress=False)
    variants = default_variants(1)  # [clean, shifted, mirrored clean, mirrored shifted]
    cache = build_trunk_cache(m, data, variants, sc, progress=False)
    pool = T._Pool([(data, cache, T._labels(m, data, CFG, sc))])
    idx = np.array([0, 0, 1, 2])
    vidx = np.array([0, 2, 0, 2])
    b = T._batch(pool, idx, vidx, variants, sub=2)
    vis0 = torch.from_numpy(np.asarray(data.vis[0], dtype=np.float32))
    assert torch.equal(b["vis"][0, 0], vis0) and torch.equal(b["vis"][1, 0], torch.flip(vis0, dims=[-1]))
    assert torch.allclose(b["sun_dir"][1], b["sun_dir"][0] * torch.tensor([-1.0, 1.0, 1.0]))
    net = T.TrunkSun(m, CFG, sc).train()
    losses = net(b, torch.Generator().manual_seed(0))
    assert float(losses["local"]) < 1e-8  # the student starts as the teacher
    assert torch.isfinite(losses["total"]) and float(losses["total"]) > 0
    with torch.no_grad():  # a moved fusion moves the local codes: the term measures it
        for p in net.fusion.parameters():
            p.add_(0.05 * torch.randn_like(p))
    assert float(net(b, torch.Generator().manual_seed(0))["local"]) > 1e-6


def test_resumes_and_keeps_the_best_validated_weights(fake, tmp_path):
    run = tmp_path / "run"
    m = LightingModel.load()
    T.train_trunk_sun(m, [fake], run, CFG, val_dirs=[fake], log=lambda s: None)
    assert (run / "trunk_sun.state.pt").exists() and (run / "model.pt").exists()
    m2 = LightingModel.load()
    rec = T.train_trunk_sun(m2, [fake], run, replace(CFG, steps=5), val_dirs=[fake], log=lambda s: None)
    assert rec["steps"] == 5  # a larger step count extends the resumed schedule
    assert [h["step"] for h in rec["history"]] == [0, 2, 3, 4, 5]  # continued, not restarted
    best = rec["best"]
    assert best["score"] == min(h["score"] for h in rec["history"])
    kept = LightingModel.load(run / "model.pt").estimator.state_dict()
    assert all(torch.equal(kept[k], v) for k, v in m2.estimator.state_dict().items())


def test_val_score_penalises_a_missed_sunless_class():
    base = {"e_ang_mean": 20.0, "sunny_recall": 1.0, "nosun_recall": 1.0}
    assert T.val_score(base) == 20.0
    assert T.val_score({**base, "nosun_recall": 0.0}) == pytest.approx(35.0)
