"""The Ours_SH add-on: training on frozen features (loss goes down), the add-on file, and its use by `fast`."""

from __future__ import annotations

import pytest
import torch

from model import LightingModel
from model.addons import load_sh_head, save_sh_head
from model.errors import CheckpointError
from model.modes import MODES
from model.nets.sh_head import SHHead
from model.data.samples import pack
from model.train.cli import main as train_main
from model.train.config import SHHeadConfig
from model.train.sh_head import extract_sh_data, sh_targets, train_sh_head
from tests.train.fake_data import make_fake_dataset


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    return make_fake_dataset(tmp_path_factory.mktemp("fake_sh"), scenes=4, lightings=2, probes=4)


@pytest.fixture(scope="module")
def model():
    return LightingModel.build("tiny", seed=3)


@pytest.fixture(scope="module")
def trained(fake, model, tmp_path_factory):
    data = pack(fake, cache=tmp_path_factory.mktemp("pack"), progress=False)
    d = extract_sh_data(model, data, batch=4, progress=False)
    cfg = SHHeadConfig(steps=60, batch=16, log_every=5, lr=3e-3, weight_decay=0.0)
    head, hist = train_sh_head(model, d, cfg, progress=False)
    return d, head, hist


class TestTargets:
    def test_constant_panorama(self):
        L = torch.ones(2, 3, 64, 128)
        c = sh_targets(L, torch.zeros(2, 1, 64, 128))
        assert c.shape == (2, 36, 3)
        assert abs(c[0, 0, 0].item() - (4 * torch.pi) ** 0.5) < 1e-3 and c[:, 1:].abs().max() < 1e-2  # T(1) = 1

    def test_sun_clipped(self):
        L = torch.ones(1, 3, 64, 128)
        L2 = L.clone()
        L2[..., 5, 40] = 2e4  # a sun pixel
        d = (sh_targets(L2, torch.zeros(1, 1, 64, 128)) - sh_targets(L, torch.zeros(1, 1, 64, 128))).abs().max()
        assert d < 0.01


class TestTraining:
    def test_data(self, trained, model):
        d, _, _ = trained
        assert d["x"].shape == (32, model.estimator.local_code_head.in_features) and d["y"].shape == (32, 36, 3)

    def test_loss_goes_down(self, trained):
        _, _, hist = trained
        first, last = hist["train"][0][1], hist["train"][-1][1]
        assert last < 0.7 * first, hist["train"]
        assert hist["n_val"] > 0 and hist["val_last"] is not None

    def test_folded_standardisation(self, trained):
        d, head, _ = trained
        assert torch.isfinite(head(d["x"][:4])).all() and not any(p.requires_grad for p in head.parameters())


class TestAddon:
    def test_round_trip_and_fast_mode(self, trained, model, tmp_path, tiny_image):
        _, head, _ = trained
        path = tmp_path / "tiny-sh.pt"
        save_sh_head(path, head, model, {"steps": 40})
        loaded, info = load_sh_head(path, model)
        x = torch.randn(3, head.in_features)
        torch.testing.assert_close(loaded(x), head(x))
        assert info["config"]["head"]["order"] == 5
        r = model.with_mode("fast", sh_path=path)
        assert r.identity["local_decoder"] == "sh_head" and "note" not in r.identity
        out = r.estimate(tiny_image, torch.tensor([[10.0, 20.0], [300.0, 200.0]]))
        assert out["local"].sh_log.shape == (2, 2, 36, 3)
        assert out["P_local"].shape == (2, 2, 3, 64, 128) and torch.isfinite(out["P_local"]).all()
        assert out["P_local"].min() >= 0

    def test_refuses_other_model(self, trained, model, tmp_path):
        _, head, _ = trained
        path = tmp_path / "x-sh.pt"
        save_sh_head(path, head, model)
        other = LightingModel.build("small")
        with pytest.raises(CheckpointError, match="feature"):
            load_sh_head(path, other)
        wrong = SHHead(head.in_features)
        model2 = LightingModel.build("tiny", seed=4)  # other backbone / local-feature weights
        save_sh_head(path, wrong, model2)
        with pytest.raises(CheckpointError, match="local-feature weights"):
            load_sh_head(path, model)

    def test_follows_the_feature_networks_not_the_whole_checkpoint(self, trained, model, tmp_path):
        import copy

        from model.checkpoint import load_checkpoint, save_checkpoint

        _, head, _ = trained
        path = tmp_path / "g-sh.pt"
        save_sh_head(path, head, model)
        m2 = copy.deepcopy(model)
        with torch.no_grad():  # retrained global heads: the add-on still applies
            for p in m2.estimator.sun_position_head.parameters():
                p.add_(0.5)
            m2.sha256 = "c" * 64
            load_sh_head(path, m2)
            next(iter(m2.estimator.local_feature.parameters())).add_(1e-3)  # other local features: refused
        with pytest.raises(CheckpointError, match="local-feature weights"):
            load_sh_head(path, m2)
        # an older add-on without the feature digest falls back to the checkpoint hash
        ck = load_checkpoint(path, required=("sh_head",))
        cfg = {**ck["config"], "base": {k: v for k, v in ck["config"]["base"].items() if k != "features_sha256"}}
        cfg["base"]["sha256"] = "b" * 64
        save_checkpoint(path, cfg, ck["state_dicts"], ck["meta"])
        model.sha256 = "a" * 64
        try:
            with pytest.raises(CheckpointError, match="trained on the features"):
                load_sh_head(path, model)
        finally:
            model.sha256 = None

    def test_fast_without_addon_says_so(self, model):
        r = model.with_mode(MODES["fast"])
        assert r.identity["local_decoder"] == "renderer" and "SH add-on not available" in r.identity["note"]


def test_finetune_preset_writes_the_addon_and_export_ships_it(fake, tmp_path, monkeypatch):
    from model.addons import sh_addon_path

    monkeypatch.setenv("URBANLIGHT_HOME", str(tmp_path / "home"))
    run = tmp_path / "run"
    common = ["--run", str(run), "--data", str(fake), "--batch", "2", "--steps", "1", "--no-progress"]
    assert train_main(["stage1", "--model", "tiny", *common]) == 0
    with pytest.raises(SystemExit, match="stage3"):  # the SH head reads the trained estimator's features
        train_main(["finetune", "--preset", "sh-head", *common])
    assert train_main(["stage2", *common]) == 0
    assert train_main(["stage3", *common]) == 0
    assert train_main(["finetune", "--preset", "sh-head", "--run", str(run), "--data", str(fake), "--no-progress",
                       "--set", "steps=5", "--set", "batch=8"]) == 0
    m = LightingModel.load(run / "model.pt")
    rec = m.meta["stages"]["sh-head"]
    assert rec["done"] and rec["steps"] == 5
    assert rec["n_train_probes"] + rec["n_val_probes"] == 4 * len(pack(fake, progress=False))  # 4 probes a sample
    head, _ = load_sh_head(run / "model-sh.pt", m)
    out = tmp_path / "w" / "urbanlight-x.pt"
    assert train_main(["export", "--run", str(run), "--out", str(out)]) == 0
    shipped, _ = load_sh_head(sh_addon_path(out), LightingModel.load(out))
    x = torch.randn(2, head.in_features)
    torch.testing.assert_close(shipped(x), head(x))
