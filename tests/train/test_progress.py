"""``python -m model.train progress``: a run's progress saved small enough for git and restored on a new machine,
and the recipe restoring a saved run by itself."""

from __future__ import annotations

import json

import pytest
import torch

from model import LightingModel
from model.train import progress as P
from model.train import recipe as R
from model.train.cli import main as train_main
from tests.train.fake_data import make_fake_dataset


def _run(tmp_path, name="r", seed=0):
    """A run of the tiny preset in which one network was trained and a stage is in progress."""
    run = tmp_path / "runs" / name
    run.mkdir(parents=True)
    m = LightingModel.build("tiny", seed=seed)
    m.meta = {"seed": seed, "stages": {"stage1": {"steps": 7, "best_val_log_mae": 0.5,
                                                  "dome_dir": "/root/.cache/urbanlight/data/domes"}},
              "recipe": {"name": "urbanlight-small", "steps": {"stage1": {"status": "done"}},
                         "finished_at": "2000-01-01T00:00:00Z"}}
    with torch.no_grad():
        for p in m.sky_decoder.parameters():
            p.add_(0.25)
    m.save(run / "model.pt")
    torch.save({"step": 3, "opt": {"x": torch.ones(3)}}, run / "stage2p.state.pt")
    (run / "stage2p.jsonl").write_text(json.dumps({"step": 3, "val": 0.2}) + "\n")
    return run, m


def test_save_keeps_only_the_trained_networks_and_restore_brings_the_run_back(tmp_path):
    run, m = _run(tmp_path)
    out = tmp_path / "progress" / run.name
    man = P.save_progress(run, out)
    assert man["networks"] == ["sky_decoder"]  # every other network equals a fresh build of the same seed
    assert set(man["files"]) == {"networks.pt", "stage2p.state.pt", "stage2p.jsonl"}
    assert (out / "networks.pt").stat().st_size < (run / "model.pt").stat().st_size / 10
    new = tmp_path / "runs" / "new"
    P.restore_progress(out, new)
    back = LightingModel.load(new / "model.pt")
    for name, sd in m.state_dicts().items():
        for k, v in sd.items():
            assert torch.equal(back.state_dicts()[name][k], v), (name, k)
    assert back.meta["stages"]["stage1"]["steps"] == 7 and back.meta["recipe"]["name"] == "urbanlight-small"
    assert back.meta["stages"]["stage1"]["dome_dir"] == "data/domes"  # committed without the machine's paths
    assert torch.load(new / "stage2p.state.pt", weights_only=True)["step"] == 3
    assert (new / "stage2p.jsonl").read_text() == (run / "stage2p.jsonl").read_text()


def test_another_seed_is_rebuilt_from_its_own_seed(tmp_path):
    run, m = _run(tmp_path, seed=3)
    out = tmp_path / "p"
    assert P.save_progress(run, out)["networks"] == ["sky_decoder"]
    P.restore_progress(out, tmp_path / "back")
    back = LightingModel.load(tmp_path / "back" / "model.pt")
    assert torch.equal(back.sun_decoder.state_dict()[next(iter(m.sun_decoder.state_dict()))],
                       m.sun_decoder.state_dict()[next(iter(m.sun_decoder.state_dict()))])


def test_states_of_finished_steps_are_left_out(tmp_path):
    run, _ = _run(tmp_path)
    import os
    import time

    old = run / "stage1p.state.pt"
    torch.save({"step": 9}, old)
    t = time.mktime((1999, 1, 1, 0, 0, 0, 0, 0, 0))
    os.utime(old, (t, t))  # written before the recipe's last finished step
    assert "stage1p.state.pt" not in P.save_progress(run, tmp_path / "p")["files"]


def test_the_size_limit_splits_the_networks_and_leaves_out_a_large_state(tmp_path, monkeypatch):
    run, m = _run(tmp_path)
    with torch.no_grad():
        for p in m.appearance_renderer.parameters():
            p.mul_(1.5)
    m.save(run / "model.pt")
    sizes = {n: sum(t.numel() * t.element_size() for t in sd.values()) for n, sd in m.state_dicts().items()}
    largest = max(sizes["sky_decoder"], sizes["appearance_renderer"])
    limit_mb = (largest + 1e6) / 1e6 + 0.01  # room for either network alone, not for both
    assert sizes["sky_decoder"] + sizes["appearance_renderer"] > (limit_mb - 1.0) * 1e6
    torch.save({"big": torch.zeros(int(limit_mb * 1e6 / 4) + 1000)}, run / "stage3.state.pt")
    monkeypatch.setattr(P, "MAX_FILE_MB", limit_mb)
    man = P.save_progress(run, tmp_path / "p")
    assert man["network_files"] == ["networks.pt", "networks-1.pt"]
    assert man["skipped"] == {"stage3.state.pt": pytest.approx((run / "stage3.state.pt").stat().st_size / 1e6, abs=0.1)}
    assert all(f["bytes"] <= limit_mb * 1e6 for f in man["files"].values())
    P.restore_progress(tmp_path / "p", tmp_path / "back")
    back = LightingModel.load(tmp_path / "back" / "model.pt")
    for name in ("sky_decoder", "appearance_renderer"):
        for k, v in m.state_dicts()[name].items():
            assert torch.equal(back.state_dicts()[name][k], v), (name, k)
    assert not (tmp_path / "back" / "stage3.state.pt").exists()
    monkeypatch.setattr(P, "MAX_FILE_MB", 1.0 + (largest / 2) / 1e6)  # one network alone is over the limit
    with pytest.raises(SystemExit, match="a network over"):
        P.save_progress(run, tmp_path / "p2")
    assert not (tmp_path / "p2").exists()


def test_restore_refuses_changed_files_and_an_existing_run(tmp_path):
    run, _ = _run(tmp_path)
    P.save_progress(run, tmp_path / "p")
    (tmp_path / "p" / "stage2p.jsonl").write_text("changed\n")
    with pytest.raises(SystemExit, match="differs"):
        P.restore_progress(tmp_path / "p", tmp_path / "new")
    with pytest.raises(SystemExit, match="already has"):
        P.restore_progress(tmp_path / "p", run)


def test_recipe_restores_a_saved_run_and_fresh_starts_anew(tmp_path, monkeypatch, capsys):
    steps = R.RECIPES["urbanlight-small"].steps
    monkeypatch.setitem(R.RECIPES, "urbanlight-small", R.Recipe("urbanlight-small", "tiny", steps, "test"))
    import model.train.cli as cli

    ran: list[str] = []

    def run_stage(args, run, m=None):
        ran.append(args.record)
        return args.record, m

    monkeypatch.setattr(cli, "run_stage", run_stage)
    run, _ = _run(tmp_path, name="recipe-x")
    saved_root = tmp_path / "progress"
    P.save_progress(run, saved_root / "recipe-x")
    monkeypatch.setattr(P, "PROGRESS_DIR", saved_root)
    full = make_fake_dataset(tmp_path / "full", scenes=1, lightings=1, probes=4)
    (tmp_path / "domes").mkdir()
    new = tmp_path / "machine2" / "recipe-x"  # same run name, a machine without the run
    argv = ["recipe", "urbanlight-small", "--run", str(new), "--data", str(full), "--domes", str(tmp_path / "domes"),
            "--val", str(full)]
    assert train_main(argv) == 0
    assert "restored from" in capsys.readouterr().out
    assert "stage1" not in ran and ran[0] == "sun-energy"  # the saved run's finished step was not run again
    assert (new / "stage2p.state.pt").is_file()
    ran.clear()
    other = tmp_path / "machine3" / "recipe-x"
    assert train_main(argv[:3] + [str(other)] + argv[4:] + ["--fresh"]) == 0
    assert ran[0] == "stage1" and not (other / "stage2p.state.pt").exists()


def test_cli_saves_shows_and_restores(tmp_path, capsys):
    run, _ = _run(tmp_path)
    d = tmp_path / "p" / run.name
    assert train_main(["progress", "save", "--run", str(run), "--dir", str(d)]) == 0
    assert "networks sky_decoder" in capsys.readouterr().out
    for where in (d.parent, d):  # a folder of progress directories, or one
        assert train_main(["progress", "show", "--dir", str(where)]) == 0
        shown = json.loads(capsys.readouterr().out)
        assert shown["run"] == run.name and shown["networks"] == ["sky_decoder"]
        assert shown["stages"]["stage1"]["steps"] == 7
    assert train_main(["progress", "show", "--dir", str(tmp_path / "none")]) == 0
    assert "no saved progress" in capsys.readouterr().out
    new = tmp_path / "runs" / "again"
    assert train_main(["progress", "restore", "--run", str(new), "--dir", str(d)]) == 0
    assert LightingModel.load(new / "model.pt").meta["restored_from"]["networks"] == ["sky_decoder"]
    with pytest.raises(SystemExit, match="give --run"):
        train_main(["progress", "save"])


def test_recipe_saves_progress_periodically_and_at_the_end(tmp_path, monkeypatch):
    """--save-progress: the saver runs its command every period and once when the recipe ends, also after a
    failed step (the command replaced by one that appends a line: the real one is `progress save`)."""
    steps = R.RECIPES["urbanlight-small"].steps
    monkeypatch.setitem(R.RECIPES, "urbanlight-small", R.Recipe("urbanlight-small", "tiny", steps, "test"))
    import sys
    import time

    import model.train.cli as cli

    log = tmp_path / "saves.txt"
    monkeypatch.setattr(R.ProgressSaver, "command",
                        lambda self: [sys.executable, "-c", f"open({str(log)!r}, 'a').write('x\\n')"])
    idle = R.ProgressSaver(tmp_path, 1.0)
    assert idle.command()[0] == sys.executable
    idle.stop()
    assert idle.saves == 0  # stopped before its first period, without the final save

    def run_stage(args, run, m=None):
        if args.record == "heads":
            time.sleep(1.5)  # long enough for periodic saves
            raise RuntimeError("step failed")
        return args.record, m

    monkeypatch.setattr(cli, "run_stage", run_stage)
    full = make_fake_dataset(tmp_path / "full", scenes=1, lightings=1, probes=4)
    (tmp_path / "domes").mkdir()
    with pytest.raises(RuntimeError, match="step failed"):
        train_main(["recipe", "urbanlight-small", "--run", str(tmp_path / "r"), "--data", str(full), "--domes",
                    str(tmp_path / "domes"), "--val", str(full), "--save-progress", "0.005"])  # every 0.3 s
    n = len(log.read_text().splitlines())
    assert n >= 2  # at least one periodic save during the 1.5 s step, and the final one
    with pytest.raises(SystemExit, match="minutes > 0"):
        R.ProgressSaver(tmp_path, 0)
