"""Stage 2 on probes with validation (model.train.stage2_probes, ``stage2 --preset plateau``): a tiny run that
evaluates, resumes and keeps the best networks; the stop rule and the time cap; re-packing a growing data set; the
validation scoring shared with ``model.eval --autoencoders``; clear errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from model.eval.autoencoders import evaluate_local, load_local_probes, local_figures
from model.facade import LightingModel
from model.train import stage2_probes
from model.train.cli import main as train_main
from model.train.stage2_probes import STAGE
from tests.train.fake_data import make_fake_dataset


def _shift_scenes(root: Path, offset: int) -> Path:
    """Give the samples of a fake dataset other scene ids (``offset`` + id), names following."""
    for d in sorted(p for p in root.iterdir() if (p / "meta.json").is_file()):
        meta = json.loads((d / "meta.json").read_text())
        meta["scene_id"] = meta["scene_id"] + offset
        (d / "meta.json").write_text(json.dumps(meta))
        d.rename(root / f"{meta['scene_id']:07d}_{meta['lighting_id']}")
    return root


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One torch thread, as the runs' --threads 1 (two threads on a busy 2-core machine wait on each other)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Training samples (3 scenes x 2 lightings), validation samples (2 other scenes, one lighting), and a tiny
    model whose record says stage 1 ran."""
    root = tmp_path_factory.mktemp("s2p")
    train = make_fake_dataset(root / "train", scenes=3, lightings=2, probes=4, seed=21)
    val = _shift_scenes(make_fake_dataset(root / "val", scenes=2, lightings=1, probes=4, seed=22), 100)
    m = LightingModel.build("tiny", seed=0)
    m.meta = {"name": "urbanlight-tiny", "preset": "tiny", "stages": {"stage1": {"steps": 1}}}
    m.save(root / "s1.pt")
    return {"train": train, "val": val, "s1": root / "s1.pt", "root": root}


def _argv(data, run, *settings, val=True):
    argv = ["stage2", "--preset", "plateau", "--run", str(run), "--from", str(data["s1"]), "--data",
            str(data["train"]), "--threads", "1", "--no-progress", "--set", "batch=4", "--set", "log_every=1"]
    if val:
        argv += ["--val", str(data["val"])]
    for s in settings:
        argv += ["--set", s]
    return argv


def _rows(run):
    return [json.loads(r) for r in (run / f"{STAGE}.jsonl").read_text().splitlines()]


def test_shared_scoring_is_evaluate_local(data):
    m = LightingModel.build("tiny", seed=3)
    ref = evaluate_local(m, data["val"], limit=1)  # the first sample: 4 probes
    probes = load_local_probes(data["val"], max_probes=4)
    assert probes["names"] == [sorted(p.name for p in data["val"].iterdir())[0]] and len(probes["local"]) == 4
    for batch in (3, 64):  # a batch boundary inside the set changes nothing
        f = local_figures(m, probes, batch=batch)
        for k in ("log_mae", "silhouette_iou", "fixed_pattern"):
            assert f[k] == pytest.approx(ref["model"][k], rel=1e-5, abs=1e-7), (k, batch)
    assert f["n"] == ref["model"]["n"] == 4
    other = local_figures(LightingModel.build("tiny", seed=4), probes)
    assert other["log_mae"] != pytest.approx(f["log_mae"], rel=1e-4)  # the figures follow the model


@pytest.mark.slow
def test_tiny_run_evaluates_resumes_and_keeps_the_best(data, tmp_path):
    run = tmp_path / "run"
    assert train_main(_argv(data, run, "steps=4", "eval_every=2", "val_n=8")) == 0
    m = LightingModel.load(run / "model.pt")
    rec = m.meta["stages"]["stage2"]
    assert m.preset == "tiny" and rec["done"] and rec["preset"] == "plateau" and rec["steps_total"] == 4
    assert len(rec["val_history"]) == 2 and rec["best_val_log_mae"] == min(rec["val_history"])
    assert rec["val"]["n_probes"] == 8 and rec["val"]["scenes"] == [[100, 101]]
    assert rec["val"]["training_scene_overlap"] == 0 and rec["data"]["scenes"] == [[0, 2]] and rec["pairs"] == 3
    assert rec["probes_per_s"] > 0 and rec["cpu_s"] > 0 and rec["eval_cpu_s"] > 0 and rec["machine"]
    assert "stage1" in m.meta["stages"]  # the record of the stage it builds on is kept
    evals = [r for r in _rows(run) if "val" in r]
    assert [r["step"] for r in evals] == [2, 4]
    for r in evals:
        assert {"log_mae", "silhouette_iou", "fixed_pattern", "log_mae_ratio_to_mean_panorama"} <= set(r["val_figures"])
    assert (run / f"{STAGE}_curve.png").stat().st_size > 1000
    assert LightingModel.load(run / "latest.pt").meta["stages"]["stage2"]["steps"] == 4
    # the networks kept score as model.eval --autoencoders scores them
    ref = evaluate_local(m, data["val"])["model"]
    for k in ("log_mae", "silhouette_iou", "fixed_pattern"):
        assert rec["best_val_figures"][k] == pytest.approx(ref[k], rel=1e-5, abs=1e-7), k

    with open(run / f"{STAGE}.jsonl", "a") as f:  # a row logged after the last checkpoint, before a crash
        f.write(json.dumps({"step": 5, "loss/total": 9.0}) + "\n")
    assert train_main(_argv(data, run, "steps=6", "eval_every=2", "val_n=8")) == 0  # resumes at step 4
    rows = _rows(run)
    assert [r["step"] for r in rows if "loss/total" in r] == [1, 2, 3, 4, 5, 6]
    assert all(r.get("loss/total") != 9.0 for r in rows)
    rec = LightingModel.load(run / "model.pt").meta["stages"]["stage2"]
    assert rec["steps_total"] == 6 and len(rec["val_history"]) == 3 and rec["val_history"][:2] == [r["val"] for r in evals]


@pytest.mark.precision("bf16")
def test_precision_is_recorded_and_kept_on_resume(data, tmp_path):
    """The run trains in the precision its start decided (here ``auto`` = bf16, as an AMX machine decides), records
    it, and a resumed run keeps it even when asked for another."""
    run = tmp_path / "run"
    assert train_main(_argv(data, run, "steps=2", "eval_every=100", "val_n=4")) == 0
    rec = LightingModel.load(run / "model.pt").meta["stages"]["stage2"]
    assert rec["precision"] == "bf16" and rec["precision_probe"]["probed"] is False
    assert torch.load(run / f"{STAGE}.state.pt", weights_only=True)["precision"] == "bf16"
    assert train_main(_argv(data, run, "steps=3", "eval_every=100", "val_n=4", "precision=\"fp32\"")) == 0
    rec = LightingModel.load(run / "model.pt").meta["stages"]["stage2"]
    assert rec["steps_total"] == 3 and rec["precision"] == "bf16" and rec["precision_probe"]["resumed"]


@pytest.mark.parametrize(("settings", "steps", "reason"), [
    pytest.param(("lr=0", "lr_min=0", "eval_every=1", "stop_window=2", "steps=50"), 3, "validation better by <",
                 marks=pytest.mark.slow),
    (("max_hours=1e-9", "eval_every=100"), 1, "time cap"),
])
def test_stop_rule_and_time_cap_end_the_run(data, tmp_path, settings, steps, reason):
    run = tmp_path / "run"
    assert train_main(_argv(data, run, "val_n=4", *settings)) == 0
    rec = LightingModel.load(run / "model.pt").meta["stages"]["stage2"]
    assert rec["steps_total"] == steps and rec["stop_reason"].startswith(reason)
    if steps > 1:  # nothing learns at lr 0: the same figure each evaluation
        assert len(set(rec["val_history"])) == 1 and len(rec["val_history"]) == 3


@pytest.mark.slow
def test_a_grown_data_set_is_packed_again(data, tmp_path, monkeypatch):
    train = shutil.copytree(data["train"], tmp_path / "train", ignore=shutil.ignore_patterns(".packed"))
    more = _shift_scenes(make_fake_dataset(tmp_path / "more", scenes=1, lightings=2, probes=4, seed=23), 50)
    real = stage2_probes.local_figures
    calls = []

    def renderer_adds_a_scene(*a, **k):  # the first evaluation finds two more samples (8 from 6: +33 %)
        if not calls:
            for d in more.iterdir():
                shutil.copytree(d, train / d.name)
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(stage2_probes, "local_figures", renderer_adds_a_scene)
    run = tmp_path / "run"
    argv = _argv(data, run, "steps=4", "eval_every=2", "val_n=4")
    argv[argv.index(str(data["train"]))] = str(train)
    assert train_main(argv) == 0
    rec = LightingModel.load(run / "model.pt").meta["stages"]["stage2"]
    assert rec["repacks"] == [{"step": 2, "samples": 8, "pairs": 4}]
    assert rec["data_latest"]["n"] == 8 and rec["data_latest"]["scenes"] == [[0, 2], [50, 50]]
    packs = [p for p in (train / ".packed").iterdir() if (p / "done.json").exists()]
    assert len(packs) == 1 and len(json.loads((packs[0] / "done.json").read_text())["names"]) == 8  # old copy gone


@pytest.mark.parametrize(("change", "message"), [
    ({"val": None}, "give --val DIR"),
    ({"val": "missing"}, "no such directory"),
    ({"val": "empty"}, "no samples"),
    ({"val": "photo"}, "no sample with local panoramas"),
    ({"train": "empty"}, "no finished samples"),
    ({"train": "photo"}, "photo-only samples"),
    ({"train": "single"}, "two lightings"),
    ({"start": None}, "run stage1 first"),
])
def test_clear_errors(data, tmp_path, change, message):
    (tmp_path / "empty").mkdir()
    single = data["root"] / "single"  # full samples, one lighting per scene
    if not single.exists():
        make_fake_dataset(single, scenes=2, lightings=1, probes=4, seed=24)
    photo = data["root"] / "photo"  # photo-only samples (no probes)
    if not photo.exists():
        make_fake_dataset(photo, scenes=2, lightings=2, probes=0, seed=25)
    dirs = {"missing": tmp_path / "missing", "empty": tmp_path / "empty", "single": single, "photo": photo}
    pick = lambda key: dirs[change[key]] if change.get(key) else data[key]  # noqa: E731
    argv = ["stage2", "--preset", "plateau", "--run", str(tmp_path / "run"), "--data", str(pick("train")),
            "--threads", "1", "--no-progress"]
    argv += ["--from", str(data["s1"])] if change.get("start", True) else ["--model", "tiny"]
    if change.get("val", True):
        argv += ["--val", str(pick("val"))]
    with pytest.raises(SystemExit, match=message):
        train_main(argv)
    assert not (tmp_path / "run" / "model.pt").exists()
