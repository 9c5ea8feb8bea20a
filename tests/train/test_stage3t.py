"""Stage 3t (the full stage 3 with the pretrained trunk fine-tuned), ``--from`` and the loop's frozen networks."""

from __future__ import annotations

import json
import math

import pytest
import torch
from torch import nn

from model import LightingModel
from model.train.cli import main as train_main
from model.train.config import stage_config
from model.train.loop import train_loop
from tests.train.fake_data import make_fake_dataset


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    return make_fake_dataset(tmp_path_factory.mktemp("fake3t"), scenes=2, lightings=2, probes=4, seed=5)


def _bn_stats(m: LightingModel) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in m.estimator.backbone.trunk.state_dict().items() if "running_" in k}


@pytest.mark.slow
def test_estimator_trunk_fine_tunes_the_trunk_and_keeps_it_frozen_on_load(fake, home):
    common = ["--run", "t", "--data", str(fake), "--batch", "2", "--steps", "1"]
    LightingModel.build("tiny", estimator={"backbone": "effnet_lite0", "sun_irradiance_head": True}).save(
        home / "init.pt")
    assert train_main(["stage1", "--from", str(home / "init.pt"), *common]) == 0
    assert train_main(["stage2", *common]) == 0
    run = home / "runs" / "t"
    before = LightingModel.load(run / "model.pt")
    ft = ["finetune", "--preset", "estimator-trunk"]
    with pytest.raises(SystemExit, match="estimator-trunk"):  # it needs a model whose trunk is frozen
        unfrozen = LightingModel.build("tiny", estimator={"backbone": "effnet_lite0", "freeze_backbone": False})
        unfrozen.meta = {"stages": dict(before.meta["stages"])}
        unfrozen.save(home / "unfrozen.pt")
        train_main([*ft, "--run", "u", "--from", str(home / "unfrozen.pt"), "--data", str(fake),
                    "--batch", "2", "--steps", "1"])

    assert train_main([*ft, "--run", "t", "--data", str(fake), "--batch", "2", "--steps", "2"]) == 0
    after = LightingModel.load(run / "model.pt")
    tb, ta = before.estimator.backbone.trunk.state_dict(), after.estimator.backbone.trunk.state_dict()
    weights = [k for k in tb if "running_" not in k and "num_batches" not in k]
    assert any(not torch.equal(tb[k], ta[k]) for k in weights)  # the trunk trained
    sb, sa = _bn_stats(before), _bn_stats(after)
    assert all(torch.equal(sb[k], sa[k]) for k in sb)  # with its BN statistics kept
    for name in ("visibility_head", "sun_position_head", "sun_irradiance_head", "local_code_head"):
        pb = next(iter(getattr(before.estimator, name).parameters()))
        pa = next(iter(getattr(after.estimator, name).parameters()))
        assert not torch.equal(pb, pa), name  # every estimator network trained with it
    sd_b, sd_a = before.state_dict(), after.state_dict()
    assert all(torch.equal(sd_b[k], sd_a[k]) for k in sd_b if not k.startswith("estimator."))  # decoders frozen
    # the saved model's trunk is frozen again, with the fine-tuned weights
    assert after.cfg.estimator.freeze_backbone and after.estimator.backbone.frozen
    after.estimator.train()
    assert not after.estimator.backbone.trunk.training
    assert not any(p.requires_grad for p in after.estimator.backbone.trunk.parameters())
    st = after.meta["stages"]["estimator-trunk"]
    assert st["steps"] == 2 and st["config"]["trunk_lr_mult"] == 0.1 and "stage3" not in after.meta["stages"]
    assert st["trainable_params"] == sum(p.numel() for p in after.estimator.parameters())
    log = [json.loads(x) for x in (run / "estimator-trunk.jsonl").read_text().splitlines()]
    for key in ("loss/sun_cos", "loss/irradiance", "loss/pano_app", "loss/vis", "loss/total"):
        assert math.isfinite(log[-1][key]), key
    # the trunk's learning rate is the configured fraction of the others'
    state = torch.load(run / "estimator-trunk.state.pt", weights_only=True)
    lrs = [grp["lr"] for grp in state["opt"]["param_groups"]]
    assert len(lrs) == 2 and lrs[1] == pytest.approx(lrs[0] * 0.1)

    # --from: a new run continues from a weights file, with its stages' records; an existing run ignores it
    new_run = home / "elsewhere" / "t2"  # a run given as a path that does not exist yet
    assert train_main([*ft, "--run", str(new_run), "--from", str(run / "model.pt"), "--data", str(fake),
                       "--batch", "2", "--steps", "1"]) == 0
    t2 = LightingModel.load(new_run / "model.pt")
    assert t2.meta["started_from"] == str(run / "model.pt")
    assert {"stage1", "stage2", "estimator-trunk"} <= set(t2.meta["stages"])
    assert t2.meta["stages"]["estimator-trunk"]["steps"] == 1
    with pytest.raises(SystemExit, match="no such weights file"):
        train_main([*ft, "--run", "t3", "--from", str(home / "missing.pt"), "--data", str(fake)])


def test_stage3_defaults_are_the_papers_losses():
    """Stage 3 keeps its losses; estimator-trunk adds the cached presets' sun terms on a slower schedule."""
    s3, s3t = stage_config("stage3"), stage_config("finetune", "estimator-trunk")
    assert s3.w_sun_cos == 0 and s3.w_irradiance == 0 and s3.sun_sigma_deg == 0
    assert s3t.w_sun_cos > 0 and s3t.w_irradiance > 0 and s3t.sun_sigma_deg == 15.0 and s3t.lr < s3.lr
    with pytest.raises(ValueError, match="trunk_lr_mult"):
        stage_config("stage3", None, trunk_lr_mult=0.5)


class _WithFrozen(nn.Module):
    def __init__(self, frozen):
        super().__init__()
        self.w = nn.Parameter(torch.ones(1))
        self._frozen = frozen

    def forward(self, x):
        loss = (self.w * x).sum()
        return {"total": loss}


@pytest.mark.parametrize("as_dict", [True, False])
def test_train_loop_moves_a_stages_frozen_networks_to_its_device(tmp_path, monkeypatch, as_dict):
    """The frozen decoders a stage holds outside its parameters go to the training device with it (on a GPU they
    would otherwise stay on the CPU)."""
    moved = []
    dec = nn.Linear(2, 2)
    real_to = nn.Linear.to

    def spy(self, *a, **k):
        moved.append(a[0] if a else k.get("device"))
        return real_to(self, *a, **k)

    monkeypatch.setattr(nn.Linear, "to", spy)
    mod = _WithFrozen({"dec": dec} if as_dict else [dec])
    cfg = stage_config("stage3", None, steps=1, batch=1, precision="fp32")
    train_loop("t", mod, [{"params": [mod.w]}], lambda g: (torch.ones(1),), cfg, tmp_path, "cpu", progress=False)
    assert moved == ["cpu"]
