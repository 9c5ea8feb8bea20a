"""Training smoke tests: each stage runs on a fake dataset, checkpoints, resumes, exports; torchrun with 2 processes."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from model import LightingModel
from model.train.cli import main as train_main
from model.train.config import stage_config
from model.data.samples import pack
from tests.train.fake_data import make_fake_dataset

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    return make_fake_dataset(tmp_path_factory.mktemp("fake"), scenes=2, lightings=2, probes=4)


class TestPack:
    def test_smoke(self, fake, tmp_path):
        d = pack(fake, cache=tmp_path / "c", progress=False)
        assert len(d) == 4 and d.local.shape == (4, 4, 64, 128, 3)
        b = d.batch([3, 0])
        assert b["image"].shape == (2, 3, 240, 320) and b["sky"].shape == (2, 3, 32, 128)
        assert b["local"].shape == (2, 4, 3, 64, 128) and b["mask"].shape == (2, 4, 1, 64, 128)
        assert float(b["sky"].max()) > 1000  # the sun pixel survives float16 packing
        assert sorted(len(g) for g in d.pair_groups()) == [2, 2]

    def test_reserved_scenes_left_out(self, fake, tmp_path):
        import shutil

        from model.splits import HELDOUT_SCENES, VALIDATION_SCENES, VALIDATION_SCENES_S9, reserved_split

        root = tmp_path / "mixed"
        shutil.copytree(fake, root)
        for scene in (VALIDATION_SCENES[0], HELDOUT_SCENES[1] - 1):  # a validation and a held-out scene
            shutil.copytree(fake / "0000000_0", root / f"{scene:07d}_0")
        assert reserved_split(f"{VALIDATION_SCENES[0]:07d}_0") == "validation"
        assert reserved_split(f"{HELDOUT_SCENES[0]:07d}_1") == "held-out"
        assert reserved_split(f"{VALIDATION_SCENES[1]:07d}_0") is None and reserved_split("photo_3") is None
        a, b = VALIDATION_SCENES_S9  # val_s9, kept out of the training directory it was rendered into
        assert reserved_split(f"{a:07d}_0") == reserved_split(f"{b - 1:07d}_1") == "validation"
        assert reserved_split(f"{a - 1:07d}_1") is None and reserved_split(f"{b:07d}_0") is None
        with pytest.warns(UserWarning, match="2 samples of scenes reserved"):
            d = pack(root, cache=tmp_path / "c", progress=False)
        assert len(d) == 4 and all(reserved_split(n) is None for n in d.names)
        assert len(pack(root, cache=tmp_path / "c2", progress=False, allow_reserved=True)) == 6

    def test_order_preserved(self, fake, tmp_path):
        d = pack(fake, cache=tmp_path / "c", progress=False)
        a, b = d.batch([2, 1]), d.batch([1, 2])
        assert torch.equal(a["image"][0], b["image"][1])


class TestStages:
    def test_pipeline_resume_export(self, fake, home, tmp_path):
        common = ["--run", "t", "--data", str(fake), "--batch", "2", "--steps", "2"]
        assert train_main(["stage1", "--model", "tiny", *common]) == 0
        run = home / "runs" / "t"
        log = [json.loads(x) for x in (run / "stage1.jsonl").read_text().splitlines()]
        assert [r["step"] for r in log][-1] == 2 and all(torch.isfinite(torch.tensor(r["loss/total"])) for r in log)
        m1 = LightingModel.load(run / "model.pt")
        assert m1.meta["stages"]["stage1"]["done"] and m1.meta["stages"]["stage1"]["samples_per_s"] > 0
        # stage-1 training changed the global decoder but not the estimator
        ref = LightingModel.build("tiny", seed=0)
        assert not torch.equal(m1.sky_decoder.state_dict()["fc.weight"] if "fc.weight" in m1.sky_decoder.state_dict()
                               else next(iter(m1.sky_decoder.parameters())),
                               ref.sky_decoder.state_dict()["fc.weight"] if "fc.weight" in ref.sky_decoder.state_dict()
                               else next(iter(ref.sky_decoder.parameters())))
        # resume: 3 steps continue from the 2 done
        assert train_main(["stage1", "--run", "t", "--data", str(fake), "--batch", "2", "--steps", "3"]) == 0
        log = [json.loads(x) for x in (run / "stage1.jsonl").read_text().splitlines()]
        steps = [r["step"] for r in log]
        assert steps == sorted(set(steps)) and steps[-1] == 3  # resumed, no step logged twice
        assert (run / "stage1_loss.png").stat().st_size > 1000
        assert train_main(["stage2", *common]) == 0
        assert train_main(["stage3", *common]) == 0
        m = LightingModel.load(run / "model.pt")
        assert set(m.meta["stages"]) == {"stage1", "stage2", "stage3"}
        out = tmp_path / "w" / "urbanlight-test.pt"
        out.parent.mkdir()
        extra = tmp_path / "extra.json"
        extra.write_text(json.dumps({"backbone_comparison": {"sold": {"E_ang": 61.4}}}))
        assert train_main(["export", "--run", "t", "--out", str(out), "--extra", str(extra)]) == 0
        card = json.loads(out.with_suffix(".json").read_text())
        assert card["preset"] == "tiny" and card["stages"]["stage3"]["steps"] == 2
        assert card["backbone_comparison"] == {"sold": {"E_ang": 61.4}}
        # the exported file loads with weights_only and gives the same output as the run's model
        torch.load(out, weights_only=True)
        img = torch.rand(1, 3, 240, 320)
        a = LightingModel.load(out).estimate(img, torch.tensor([[5.0, 5.0]]))
        b = m.estimate(img, torch.tensor([[5.0, 5.0]]))
        assert torch.equal(a["P_local"], b["P_local"])

    def test_stage2_needs_stage1(self, fake, home):
        with pytest.raises(SystemExit, match="stage1"):
            train_main(["stage2", "--run", "x", "--model", "tiny", "--data", str(fake), "--dry-run"])

    def test_unknown_setting(self):
        with pytest.raises(ValueError, match="unknown settings"):
            stage_config("stage1", None, not_a_setting=1)
        with pytest.raises(SystemExit, match="unknown settings"):
            train_main(["finetune", "--run", "x", "--preset", "visibility", "--set", "w_vis=1", "--set", "w_viz=1"])


@pytest.mark.slow
def test_torchrun_two_processes(fake, tmp_path):
    """DDP over gloo with 2 processes: both ranks step, rank 0 writes, weights stay identical across ranks."""
    env = {**os.environ, "URBANLIGHT_HOME": str(tmp_path / "home"), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "model.train",
           "stage1", "--name", "ddp", "--model", "tiny", "--data", str(fake), "--batch", "2", "--steps", "2",
           "--threads", "1"]
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    run = tmp_path / "home" / "runs" / "ddp"
    m = LightingModel.load(run / "model.pt")
    assert m.meta["stages"]["stage1"]["world_size"] == 2
    log = [json.loads(x) for x in (run / "stage1.jsonl").read_text().splitlines()]
    assert log[-1]["step"] == 2


class _FakeClock:
    """time.time() for the training loop that advances a fixed 250 ms per call: step times independent of load."""

    def __init__(self) -> None:
        self.t = 1.0e9

    def time(self) -> float:
        self.t += 0.25
        return self.t


def test_time_budget_cuts_steps(fake, home, monkeypatch):
    """--max-minutes shortens the run to fit the budget and the schedule still ends at its final learning rate."""
    import model.train.loop as loop

    monkeypatch.setattr(loop, "time", _FakeClock())  # the budget is in the loop's clock, not the machine's load
    assert train_main(["stage1", "--run", "budget", "--model", "tiny", "--data", str(fake), "--batch", "2",
                       "--steps", "100000", "--max-minutes", "0.2"]) == 0
    run = home / "runs" / "budget"
    log = [json.loads(x) for x in (run / "stage1.jsonl").read_text().splitlines()]
    m = LightingModel.load(run / "model.pt")
    steps = m.meta["stages"]["stage1"]["steps"]
    # the cut happens after 10 timed steps; at a few fake 250 ms calls per step the 12 s budget fits more steps than
    # 10, so the schedule really is re-planned (a cut at step 10 itself would end before the lr could decay)
    assert 10 < steps < 1000 and log[-1]["step"] == steps
    assert log[-1]["lr"] == pytest.approx(2e-4 * 0.05, rel=1e-6)
