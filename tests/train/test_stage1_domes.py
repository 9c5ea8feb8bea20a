"""Stage 1 on domes with validation (model.train.stage1_domes): stop rule, rotation, a resumable tiny run."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from model.facade import LightingModel
from model.lighting.panorama import roll_azimuth
from model.lighting.sun import sun_mask
from model.data.samples import DomeSource
from model.train.cli import main as train_main
from model.train.config import Stage1PlateauConfig
from model.train.stage1_domes import STAGE, LrCuts, rotated_batch, stop_rule


def _shards(d, n, seed, per=8):
    d.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for a in range(0, n, per):
        k = min(per, n - a)
        el, az = rng.uniform(0.1, 1.4, k), rng.uniform(-3.1, 3.1, k)
        sd = np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], -1).astype(np.float32)
        dome = rng.uniform(0.2, 2.0, (k, 3, 32, 128)).astype(np.float32)
        m = sun_mask(torch.from_numpy(sd)).numpy()
        dome = dome + 500.0 * m * (rng.random((k, 1, 1, 1)) < 0.7)
        np.savez(d / f"domes_{a:07d}_{a + k:07d}.npz", dome=dome, sun_dir=sd, sunny=np.ones(k, bool),
                 condition=rng.integers(0, 3, k).astype(np.int8))
    return d


@pytest.mark.parametrize(("hist", "stop"), [
    ([1.0, 0.9, 0.8], False),  # too few evaluations
    ([1.0, 0.9, 0.8, 0.7], False),
    ([1.0, 0.9, 0.899, 0.898, 0.897], True),  # 0.3 % better over the last 3
    ([1.0, 0.9, 0.95, 0.96, 0.97], True),  # worse
    ([1.0, 0.9, 0.95, 0.96, 0.89], False),  # 1.1 % better
])
def test_stop_rule(hist, stop):
    assert stop_rule(hist, 3, 0.01) is stop


def test_stop_rule_waits_for_a_cut_rate_to_run():
    stalled = [1.0, 0.9, 0.899, 0.898, 0.897]
    assert stop_rule(stalled, 3, 0.01, since_cut=None, settle=2) is False  # the first rate alone never stops
    assert stop_rule(stalled, 3, 0.01, since_cut=1, settle=2) is False  # the cut rate has run one evaluation
    assert stop_rule(stalled, 3, 0.01, since_cut=2, settle=2) is True
    assert stop_rule([1.0, 0.9, 0.95, 0.96, 0.89], 3, 0.01, since_cut=5, settle=2) is False  # still improving


def test_lr_cuts_follow_the_scheduler():
    p = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.SGD([p], lr=1.0)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=1, min_lr=0.25)
    cuts, hist = LrCuts(), []
    for v in (1.0, 1.0, 1.0):  # two stalled evaluations after the first: cut at the third
        hist.append(v)
        cuts.step(sched, opt, v, len(hist))
    assert cuts.cut_at == 3 and opt.param_groups[0]["lr"] == 0.5
    assert cuts.since(5, 0.5, 0.25) == 2
    assert LrCuts().since(4, 0.25, 0.25) == 4 and LrCuts().since(4, 0.5, 0.25) is None  # the floor counts as cut
    assert LrCuts.resumed({}, 0.25, 0.5, 7).cut_at == 7 and LrCuts.resumed({}, 0.5, 0.5, 7).cut_at is None
    assert LrCuts.resumed({"lr_cut_at": 3}, 0.25, 0.5, 7).cut_at == 3


def test_rotated_batch_moves_the_sun_with_the_dome(tmp_path):
    src = DomeSource(_shards(tmp_path / "d", 8, 0))
    cfg = Stage1PlateauConfig(batch=8, distort_p=0.0, rotate_p=1.0)
    H, sd, sunny = rotated_batch(src, cfg, torch.Generator().manual_seed(1))
    g = torch.Generator().manual_seed(1)
    idx = torch.randint(len(src), (8,), generator=g).numpy()
    ks = torch.randint(128, (8,), generator=g)
    orig = src.batch(idx)
    assert (ks != 0).any()
    for i, k in enumerate(ks.tolist()):
        assert torch.equal(H[i], roll_azimuth(orig["dome"][i], k))
    rolled = torch.stack([roll_azimuth(sun_mask(orig["sun_dir"][i:i + 1])[0], k) for i, k in enumerate(ks.tolist())])
    assert torch.equal(sun_mask(sd), rolled)


@pytest.mark.slow
def test_tiny_run_resumes_and_keeps_the_best(tmp_path):
    tr, va = _shards(tmp_path / "train", 16, 2), _shards(tmp_path / "val", 8, 3)
    run = tmp_path / "run"
    common = ["stage1", "--preset", "plateau", "--run", str(run), "--domes", str(tr), "--val", str(va),
              "--no-progress", "--threads", "1",
              "--set", "batch=2", "--set", "eval_every=2", "--set", "val_n=8", "--set", "log_every=1"]
    assert train_main([*common, "--model", "small-v2", "--set", "steps=4"]) == 0
    m = LightingModel.load(run / "model.pt")
    rec = m.meta["stages"]["stage1"]
    assert m.preset == "small-v2" and rec["done"] and rec["steps_total"] == 4 and len(rec["val_history"]) == 2
    assert rec["best_val_log_mae"] == min(rec["val_history"])
    assert LightingModel.load(run / "latest.pt").meta["stages"]["stage1"]["steps"] == 4
    assert train_main([*common, "--set", "steps=6"]) == 0  # resumes at step 4
    rows = [json.loads(r) for r in (run / f"{STAGE}.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in rows if "loss/total" in r]
    assert steps == [1, 2, 3, 4, 5, 6]
    rec = LightingModel.load(run / "model.pt").meta["stages"]["stage1"]
    assert rec["steps_total"] == 6 and len(rec["val_history"]) == 3
    from model.train.cli import build_parser, run_stage

    _, held = run_stage(build_parser().parse_args([*common, "--set", "steps=8"]), run)  # as the recipe calls it
    best = LightingModel.load(run / "model.pt")
    assert held.meta["stages"]["stage1"]["steps_total"] == 8 == best.meta["stages"]["stage1"]["steps_total"]
    assert all(torch.equal(held.state_dict()[k], v) for k, v in best.state_dict().items())  # the best, not the last
    with pytest.raises(SystemExit, match="unknown setting"):
        train_main([*common, "--set", "stepz=1"])


@pytest.mark.slow
def test_time_cap_in_core_hours_stops_the_run(tmp_path):
    tr, va = _shards(tmp_path / "train", 8, 4), _shards(tmp_path / "val", 4, 5)
    run = tmp_path / "run"
    assert train_main(["stage1", "--preset", "plateau", "--run", str(run), "--model", "tiny", "--domes", str(tr),
                       "--val", str(va), "--no-progress",
                 "--threads", "1", "--set", "batch=2", "--set", "max_hours=1e-9", "--set", "eval_every=100"]) == 0
    rec = LightingModel.load(run / "model.pt").meta["stages"]["stage1"]
    assert rec["steps_total"] == 1 and rec["stop_reason"].startswith("time cap") and rec["cpu_s_total"] > 0


@pytest.mark.precision("bf16")
def test_precision_is_recorded_and_kept_on_resume(tmp_path):
    """The run trains in the precision its start decided (``auto`` = bf16 here, as an AMX machine decides), records
    it in the state and the model's record, and a resumed run keeps it even when asked for another."""
    tr, va = _shards(tmp_path / "train", 8, 6), _shards(tmp_path / "val", 4, 7)
    run = tmp_path / "run"
    common = ["stage1", "--preset", "plateau", "--run", str(run), "--model", "tiny", "--domes", str(tr), "--val",
              str(va), "--no-progress", "--threads", "1", "--set", "batch=2", "--set", "eval_every=100"]
    assert train_main([*common, "--set", "steps=2"]) == 0
    assert torch.load(run / f"{STAGE}.state.pt", weights_only=True)["precision"] == "bf16"
    assert LightingModel.load(run / "model.pt").meta["stages"]["stage1"]["precision"] == "bf16"
    assert train_main([*common, "--set", "steps=3", "--set", 'precision="fp32"']) == 0
    rec = LightingModel.load(run / "model.pt").meta["stages"]["stage1"]
    assert rec["steps_total"] == 3 and rec["precision"] == "bf16" and rec["precision_probe"]["resumed"]
