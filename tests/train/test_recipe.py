"""The training CLI's shape (at most five stages, the recipe, export, calibrate), the recipe's bookkeeping, the
trunk-sun preset's wiring, and ``recipe --tiny`` end to end (render, every step, export, eval, one HTTP request)."""

from __future__ import annotations

import json
import sys
import types

import pytest
import torch

from model import LightingModel
from model.train import recipe as R
from model.train.cli import build_parser, main as train_main
from model.train.config import STAGE_PRESETS, STAGES, get_preset, stage_config
from tests.train.fake_data import make_fake_dataset


def _commands() -> list[str]:
    ap = build_parser()
    sub = next(a for a in ap._actions if a.dest == "cmd")
    return list(sub.choices)


def test_help_lists_at_most_five_stages_and_recipe_export_calibrate_progress(capsys):
    cmds = _commands()
    assert set(cmds) - set(STAGES) == {"recipe", "export", "calibrate", "progress"} and len(STAGES) <= 5
    with pytest.raises(SystemExit):
        train_main(["--help"])
    out = capsys.readouterr().out
    for gone in ("stage1d", "stage3g", "stage3t", "stage3h", "stage3s", "stage3e", "stage3v", "stage3i"):
        assert gone not in out and gone not in cmds
    with pytest.raises(SystemExit):
        train_main(["stage3g", "--run", "x"])  # the old names are gone, not aliased


def test_every_preset_has_a_config_and_the_recipe_steps_exist():
    for stage, presets in STAGE_PRESETS.items():
        for name, p in presets.items():
            assert p.stage == stage and p.name == name and p.trains and p.reads
            if not isinstance(p.config, str):
                stage_config(stage, name)
    with pytest.raises(ValueError, match="needs --preset"):
        get_preset("finetune")
    with pytest.raises(ValueError, match="unknown preset 'stage3v'"):
        get_preset("finetune", "stage3v")
    for recipe in R.RECIPES.values():
        names = [s.name for s in recipe.steps]
        assert len(set(names)) == len(names)
        for step in recipe.steps:
            if step.stage == R.RECIPE_STAGE:  # carried out by the recipe itself
                assert step.preset == "warm-start" and set(step.settings["parts"]) <= set(R.WARM_PARTS)
                assert R.step_settings(step, tiny=True) == step.settings
                continue
            cfg = stage_config(step.stage, step.preset, **R.step_settings(step, tiny=False))
            assert all(getattr(cfg, k) == v for k, v in step.settings.items())
            tiny = stage_config(step.stage, step.preset, **R.step_settings(step, tiny=True))
            assert tiny.steps == 2 and tiny.steps < cfg.steps


def test_recipe_argv_reads_the_right_inputs(tmp_path):
    ins = {"samples": tmp_path / "s", "photos": tmp_path / "p", "domes": tmp_path / "d"}
    steps = {s.name: s for s in R.RECIPES["urbanlight-small"].steps}
    a = R.step_argv(steps["sun-energy"], tmp_path / "run", ins, {"steps": 3})
    assert a[:2] == ["stage1", "--run"] and a[a.index("--domes") + 1] == str(ins["domes"])
    assert a[a.index("--data") + 1] == str(ins["samples"]) and a[-2:] == ["--set", "steps=3"]
    a = R.step_argv(steps["visibility"], tmp_path / "run", ins, {})
    assert a[a.index("--data") + 1] == str(ins["photos"]) and "--domes" not in a
    assert a[a.index("--as") + 1] == "visibility" and a[a.index("--preset") + 1] == "visibility"


def test_recipe_refuses_bad_inputs(tmp_path):
    full = make_fake_dataset(tmp_path / "full", scenes=1, lightings=1, probes=4)
    with pytest.raises(SystemExit, match="--domes"):
        train_main(["recipe", "urbanlight-small", "--run", str(tmp_path / "r"), "--data", str(full)])
    with pytest.raises(SystemExit, match="one directory of full samples"):
        train_main(["recipe", "urbanlight-small", "--run", str(tmp_path / "r"), "--data", str(full), "--data",
                    str(full), "--domes", str(tmp_path)])
    with pytest.raises(SystemExit, match="not a step"):
        train_main(["recipe", "urbanlight-small", "--run", str(tmp_path / "r"), "--data", str(full), "--domes",
                    str(tmp_path), "--val", str(full), "--from-shipped", "stage3v"])


def test_trunk_sun_preset_calls_the_coordinators_function(tmp_path, monkeypatch, home):
    """finetune --preset trunk-sun imports model.train.trunk_sun when used and records what it returns (a stand-in
    module here: the wiring, not the training)."""
    from dataclasses import dataclass

    calls = {}

    @dataclass(frozen=True)
    class TrunkSunConfig:  # no log_every
        steps: int = 10
        batch: int = 16

    def train_trunk_sun(m, data_dirs, run_dir, cfg, *, val_dirs=None, max_minutes=None, log=print):
        calls.update(data=data_dirs, run=run_dir, cfg=cfg, val=val_dirs, max_minutes=max_minutes)
        return {"steps": cfg.steps, "wall_s": 1.5, "photos_per_s": 2.0}

    stand_in = types.ModuleType("model.train.trunk_sun")
    stand_in.TrunkSunConfig, stand_in.train_trunk_sun = TrunkSunConfig, train_trunk_sun
    monkeypatch.setitem(sys.modules, "model.train.trunk_sun", stand_in)
    import model.train as pkg

    monkeypatch.setattr(pkg, "trunk_sun", stand_in, raising=False)
    run = tmp_path / "run"
    run.mkdir()
    m = LightingModel.build("tiny", seed=0)
    m.meta = {"stages": {"stage1": {"done": True}, "stage2": {"done": True}}}
    m.save(run / "model.pt")
    photos = make_fake_dataset(tmp_path / "photos", scenes=1, lightings=1, probes=4)
    assert train_main(["finetune", "--preset", "trunk-sun", "--run", str(run), "--data", str(photos), "--data",
                       str(photos), "--val", str(photos), "--dry-run", "--set", "steps=3", "--max-minutes", "7"]) == 0
    assert calls["data"] == [photos, photos] and calls["val"] == [photos] and calls["max_minutes"] == 7
    assert calls["cfg"] == TrunkSunConfig(steps=3, batch=4)  # --dry-run's settings only where the config has them
    rec = LightingModel.load(run / "model.pt").meta["stages"]["trunk-sun"]
    assert rec["done"] and rec["steps"] == 3 and rec["photos_per_s"] == 2.0 and rec["config"]["steps"] == 3
    with pytest.raises(SystemExit, match="unknown settings"):
        train_main(["finetune", "--preset", "trunk-sun", "--run", str(run), "--data", str(photos), "--set", "x=1"])


def test_trunk_sun_preset_says_when_the_module_is_missing(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "model.train.trunk_sun", None)  # import fails
    with pytest.raises(SystemExit, match="trunk_sun"):
        stage_config("finetune", "trunk-sun")


class _Interrupt(Exception):
    pass


def _stub_steps(monkeypatch, fail_at: str | None = None) -> list[str]:
    """run_stage replaced by one that records the step it was given (and stops the recipe at ``fail_at``)."""
    import model.train.cli as cli

    ran: list[str] = []

    def run_stage(args, run, m=None):
        if args.record == fail_at:
            raise _Interrupt(args.record)
        ran.append(args.record)
        m.meta.setdefault("stages", {})[args.record] = {"done": True, "steps": 2}
        return args.record, m

    monkeypatch.setattr(cli, "run_stage", run_stage)
    return ran


def _tiny_recipe(monkeypatch):
    steps = R.RECIPES["urbanlight-small"].steps
    monkeypatch.setitem(R.RECIPES, "urbanlight-small", R.Recipe("urbanlight-small", "tiny", steps, "test"))


def test_recipe_resumes_after_the_steps_it_finished(tmp_path, monkeypatch):
    _tiny_recipe(monkeypatch)
    full = make_fake_dataset(tmp_path / "full", scenes=1, lightings=1, probes=4)
    (tmp_path / "domes").mkdir()
    argv = ["recipe", "urbanlight-small", "--run", str(tmp_path / "r"), "--data", str(full), "--domes",
            str(tmp_path / "domes"), "--val", str(full)]
    ran = _stub_steps(monkeypatch, fail_at="heads")
    with pytest.raises(_Interrupt):
        train_main(argv)
    names = [s.name for s in R.RECIPES["urbanlight-small"].steps]
    assert ran == names[:names.index("heads")]
    rec = LightingModel.load(tmp_path / "r" / "model.pt").meta["recipe"]
    assert [n for n in names if rec["steps"].get(n, {}).get("status") == "done"] == ran
    ran2 = _stub_steps(monkeypatch)
    assert train_main(argv) == 0
    assert ran2 == names[names.index("heads"):]  # the finished steps were skipped
    rec = LightingModel.load(tmp_path / "r" / "model.pt").meta["recipe"]
    assert all(rec["steps"][n]["status"] == "done" for n in names)
    assert rec["steps"]["stage2"]["settings"] == {"steps": 4000, "batch": 8, "lr": 5e-4}


def test_recipe_from_shipped_starts_at_a_step(tmp_path, monkeypatch):
    full = make_fake_dataset(tmp_path / "full", scenes=1, lightings=1, probes=4)
    (tmp_path / "domes").mkdir()
    ran = _stub_steps(monkeypatch)
    assert train_main(["recipe", "urbanlight-small", "--run", str(tmp_path / "r"), "--data", str(full), "--domes",
                       str(tmp_path / "domes"), "--val", str(full), "--from-shipped", "visibility"]) == 0
    assert ran == ["visibility", "trunk-sun", "sh-head"]
    m = LightingModel.load(tmp_path / "r" / "model.pt")
    rec = m.meta["recipe"]
    assert rec["from_shipped"] == "visibility" and rec["steps"]["stage3"]["status"] == "from shipped"
    assert m.meta["started_from"] == "the shipped weights" and "stage3v" in m.meta["stages"]  # the shipped records
    with pytest.raises(SystemExit, match="new run only"):
        train_main(["recipe", "urbanlight-small", "--run", str(tmp_path / "r"), "--data", str(full), "--domes",
                    str(tmp_path / "domes"), "--val", str(full), "--from-shipped", "heads"])


def test_trunk_sun_step_reads_both_photo_sets_and_the_validation_sets(tmp_path):
    step = next(s for s in R.RECIPES["urbanlight-small"].steps if s.name == "trunk-sun")
    ins = {"samples": tmp_path / "full", "photos": tmp_path / "photos", "domes": tmp_path / "d",
           "val": [tmp_path / "v1", tmp_path / "v2"]}
    argv = R.step_argv(step, tmp_path / "r", ins, {"steps": 3})
    data = [argv[i + 1] for i, a in enumerate(argv) if a == "--data"]
    val = [argv[i + 1] for i, a in enumerate(argv) if a == "--val"]
    assert data == [str(tmp_path / "photos"), str(tmp_path / "full")]
    assert val == [str(tmp_path / "v1"), str(tmp_path / "v2")]
    sh = next(s for s in R.RECIPES["urbanlight-small"].steps if s.name == "sh-head")
    assert "--val" not in R.step_argv(sh, tmp_path / "r", ins, {})  # only the validated steps choose on it
    names = [s.name for s in R.RECIPES["urbanlight-small"].steps]
    assert names.index("trunk-sun") < names.index("sh-head")  # the add-on reads the features trunk-sun changes


def test_v2_recipe_validates_both_autoencoders_and_warm_starts_only_what_the_issue_allows(tmp_path):
    r = R.RECIPES["urbanlight-small-v2"]
    steps = {s.name: s for s in r.steps}
    names = [s.name for s in r.steps]
    assert r.model == "small-v2" and steps["stage1"].preset == "plateau" and steps["stage2"].preset == "plateau"
    assert names.index("stage2") < names.index("warm") < names.index("global-heads") < names.index("stage3")
    assert set(steps["warm"].settings["parts"]) == {"backbone", "local_feature", "visibility_head",
                                                    "sun_position_head"}  # no code head: they are refitted
    ins = {"samples": tmp_path / "s", "photos": tmp_path / "p", "domes": tmp_path / "d", "val": [tmp_path / "v"],
           "val_domes": tmp_path / "vd", "val_probes": tmp_path / "vp"}
    val = lambda a: [a[i + 1] for i, x in enumerate(a) if x == "--val"]  # noqa: E731
    assert val(R.step_argv(steps["stage1"], tmp_path / "r", ins, {})) == [str(tmp_path / "vd")]
    assert val(R.step_argv(steps["stage2"], tmp_path / "r", ins, {})) == [str(tmp_path / "vp")]
    assert val(R.step_argv(steps["trunk-sun"], tmp_path / "r", ins, {})) == [str(tmp_path / "v")]
    with pytest.raises(SystemExit, match="--val-domes"):
        R.step_argv(steps["stage1"], tmp_path / "r", {k: v for k, v in ins.items() if k != "val_domes"}, {})


def test_v2_recipe_needs_its_validation_sets(tmp_path):
    full = make_fake_dataset(tmp_path / "full", scenes=1, lightings=1, probes=4)
    (tmp_path / "domes").mkdir()
    with pytest.raises(SystemExit, match="--val-domes"):
        train_main(["recipe", "urbanlight-small-v2", "--run", str(tmp_path / "r"), "--data", str(full), "--domes",
                    str(tmp_path / "domes"), "--val-probes", str(full)])
    with pytest.raises(SystemExit, match="trunk-sun chooses on validation samples: give --val"):
        train_main(["recipe", "urbanlight-small-v2", "--run", str(tmp_path / "r"), "--data", str(full), "--domes",
                    str(tmp_path / "domes"), "--val-domes", str(tmp_path / "domes"), "--val-probes", str(full)])
    assert not (tmp_path / "r" / "model.pt").exists()  # refused before anything was built


def test_warm_start_copies_the_named_estimator_networks_only():
    m, src = LightingModel.build("small-v2", seed=0), LightingModel.build("urbanlight-small", seed=1)
    before = {k: v.clone() for k, v in m.state_dicts()["sky_code_head"].items()}
    rec = R.warm_start(m, src, ["backbone", "visibility_head"], "src")
    got, want = m.state_dicts(), src.state_dicts()
    for part in ("backbone", "visibility_head"):
        assert all(torch.equal(got[part][k], want[part][k]) for k in want[part])
    assert all(torch.equal(got["sky_code_head"][k], before[k]) for k in before)  # not named: kept
    assert rec["parts"] == ["backbone", "visibility_head"] and rec["from"] == "src" and rec["done"]
    with pytest.raises(SystemExit, match="not estimator networks"):
        R.warm_start(m, src, ["sky_decoder"], "src")
    with pytest.raises(SystemExit, match="another estimator"):
        R.warm_start(m, LightingModel.build("tiny", seed=0), ["backbone"], "tiny")


def test_v2_recipe_from_weights_runs_the_warm_start_itself(tmp_path, monkeypatch, capsys):
    """A v2 run started at sun-energy from a stage-1 checkpoint: the earlier step is recorded as taken from that
    file, the stage steps run in order, and the warm-start step copies the shipped weights' networks."""
    full = make_fake_dataset(tmp_path / "full", scenes=1, lightings=1, probes=4)
    (tmp_path / "domes").mkdir()
    s1 = LightingModel.build("small-v2", seed=3)
    s1.meta = {"stages": {"stage1": {"done": True}}}
    s1.save(tmp_path / "s1.pt")
    ran = _stub_steps(monkeypatch)
    argv = ["recipe", "urbanlight-small-v2", "--run", str(tmp_path / "r"), "--data", str(full), "--domes",
            str(tmp_path / "domes"), "--val-domes", str(tmp_path / "domes"), "--val-probes", str(full),
            "--val", str(full), "--from-shipped", "sun-energy", "--from-weights", str(tmp_path / "s1.pt")]
    assert train_main(argv) == 0
    assert f"stage1 from shipped ({(tmp_path / 's1.pt').resolve()}), skipped" in capsys.readouterr().out
    names = [s.name for s in R.RECIPES["urbanlight-small-v2"].steps]
    assert ran == [n for n in names if n not in ("stage1", "warm")]
    m = LightingModel.load(tmp_path / "r" / "model.pt")
    rec = m.meta["recipe"]
    assert rec["steps"]["stage1"]["status"] == "from shipped" and rec["from_weights"] == str((tmp_path / "s1.pt").resolve())
    assert rec["steps"]["warm"]["status"] == "done" and m.meta["stages"]["warm"]["from"] == "the shipped weights"
    shipped = LightingModel.load(None).state_dicts()["visibility_head"]
    assert all(torch.equal(m.state_dicts()["visibility_head"][k], v.float()) for k, v in shipped.items())
    assert all(torch.equal(m.state_dicts()["sky_decoder"][k], v) for k, v in s1.state_dicts()["sky_decoder"].items())
    with pytest.raises(SystemExit, match="new run only"):  # the same run, another source
        train_main(argv[:-1] + [str(tmp_path / "other.pt")])


@pytest.mark.slow
@pytest.mark.parametrize("name", list(R.RECIPES))
def test_recipe_tiny_end_to_end(tmp_path, monkeypatch, name):
    """recipe --tiny: renders its data, runs every step of the recipe, exports (the recipe and each step's wall time
    in the checkpoint's meta and card), evaluates and answers one HTTP request to a service on the result."""
    pytest.importorskip("mitsuba")
    monkeypatch.setenv("URBANLIGHT_HOME", str(tmp_path / "home"))
    run = tmp_path / "run"
    recipe = R.RECIPES[name]
    assert train_main(["recipe", name, "--tiny", "--run", str(run), "--threads", "2"]) == 0
    res = json.loads((run / "recipe_result.json").read_text())
    names = [s.name for s in recipe.steps]
    assert list(res["steps"]) == names and all(res["steps"][n] > 0 for n in names)
    assert res["http"]["status"] == 200 and {"global", "pixels"} <= set(res["http"]["keys"])
    ev = json.loads((run / "export" / "eval.json").read_text())
    assert ev["data"]["n_samples"] == 1 and ev["model"]["preset"] == recipe.model and ev["metrics"]["model"]
    out = run / "export" / f"{name}.pt"
    m = LightingModel.load(out)
    rec = m.meta["recipe"]
    assert rec["name"] == name and rec["tiny"] and rec["order"] == names
    assert all(rec["steps"][n]["status"] == "done" and rec["steps"][n]["wall_s"] > 0 for n in names)
    assert rec["steps"]["stage3"]["settings"]["steps"] == 2 and rec["steps"]["stage2"]["settings"]["batch"] == 2
    assert set(names) <= set(m.meta["stages"]) and m.meta["random_weights"] is False
    card = json.loads(out.with_suffix(".json").read_text())
    assert card["recipe"]["steps"][names[-2]]["wall_s"] == rec["steps"][names[-2]]["wall_s"]
    assert (run / "export" / f"{name}-sh.pt").is_file()
    built = LightingModel.build(recipe.model)
    assert m.cfg.estimator == built.cfg.estimator and m.cfg.global_ae == built.cfg.global_ae
    trained = {k: v for k, v in m.state_dict().items() if k.startswith("estimator.sun_code_head")}
    assert any(not torch.equal(v, built.state_dict()[k]) for k, v in trained.items())


@pytest.mark.parametrize("name", list(R.RECIPES))
def test_recipe_export_fits_the_file_limit(tmp_path, name):
    """A checkpoint of the recipe's model saved with the recipe's float16 list is at most 25 MB (SPEC §6's limit)."""
    r = R.RECIPES[name]
    m = LightingModel.build(r.model, seed=0)
    m.save(tmp_path / "m.pt", fp16_parts=r.fp16)
    assert (tmp_path / "m.pt").stat().st_size <= 25_000_000
    m.save(tmp_path / "full.pt")
    assert (tmp_path / "full.pt").stat().st_size > (tmp_path / "m.pt").stat().st_size or not r.fp16
