"""The command line (generate -> layout, pairs, resume, check, contact sheet) and the dome sampler."""

from __future__ import annotations

import json
import math

import numpy as np
import torch

from model.lighting.panorama import dir_to_pixel


def test_generate_pairs_resume_check(renderer, tmp_path, capsys):
    from model.synth.cli import main

    out = tmp_path / "ds"
    args = ["generate", "--out", str(out), "--seeds", "2000020:2000021", "--lightings", "2", "--quality", "test",
            "--size", "40x30", "--threads", "2", "--contact-sheet", str(tmp_path / "sheet.png")]
    assert main(args) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["2000020_0", "2000020_1", "manifest.json"]
    a, b = (json.loads((out / n / "meta.json").read_text()) for n in ("2000020_0", "2000020_1"))
    assert a["scene_id"] == b["scene_id"] == 2000020 and a["lighting_id"] == 0 and b["lighting_id"] == 1
    assert a["pixels"] == b["pixels"] and a["pixel_normal"] == b["pixel_normal"]
    expect = {"image.png", "sky.exr", "visibility.png", "meta.json"} | {f"local_{i}.exr" for i in range(4)} | \
        {f"local_{i}_mask.png" for i in range(4)}
    assert {p.name for p in (out / "2000020_0").iterdir()} == expect
    man = json.loads((out / "manifest.json").read_text())
    assert man["config"]["lightings"] == 2 and man["runs"][-1]["seeds"] == [2000020, 2000021]
    assert (tmp_path / "sheet.png").stat().st_size > 1000
    capsys.readouterr()
    mtime = (out / "2000020_1" / "meta.json").stat().st_mtime_ns
    assert main(args[:-2]) == 0  # resume: nothing left to render
    assert "0 to render" in capsys.readouterr().out
    assert (out / "2000020_1" / "meta.json").stat().st_mtime_ns == mtime
    assert main(["check", str(out)]) == 0
    text = capsys.readouterr().out
    assert "2 samples from 1 scenes" in text and "errors: 0" in text


def test_generate_skips_reserved_scenes_in_a_training_set(renderer, tmp_path, capsys):
    from model.splits import VALIDATION_SCENES
    from model.synth.cli import main

    last = VALIDATION_SCENES[1] - 1  # the last validation scene, then the first free one after it
    args = ["generate", "--seeds", f"{last}:{last + 2}", "--lightings", "1", "--quality", "test", "--size", "40x30",
            "--threads", "2"]
    assert main([*args, "--out", str(tmp_path / "train_x")]) == 0
    assert "1 scenes reserved for evaluation" in capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "train_x").iterdir() if p.is_dir()) == [f"{last + 1:07d}_0"]
    assert main([*args[:2], f"{last}:{last + 1}", *args[3:], "--out", str(tmp_path / "val_x")]) == 0  # asked for
    assert "reserved for evaluation" not in capsys.readouterr().out and (tmp_path / "val_x" / f"{last:07d}_0" / "meta.json").is_file()
    # a validation scene rendered into the training directory (as val_s9 was): check counts it apart, and the
    # target is the training scenes'
    import shutil

    shutil.copytree(tmp_path / "val_x" / f"{last:07d}_0", tmp_path / "train_x" / f"{last:07d}_0")
    assert main(["check", str(tmp_path / "train_x"), "--json", str(tmp_path / "c.json")]) == 0
    text = capsys.readouterr().out
    assert "2 samples from 2 scenes" in text
    assert "training (scenes not reserved for evaluation): 1 samples (target 1: 100.0%, 0 to go)" in text
    assert "{'validation': 1}" in text
    rep = json.loads((tmp_path / "c.json").read_text())
    assert rep["count"] == 2 and rep["counted"] == 1 and rep["target"] == 1 and rep["reserved"] == {"validation": 1}
    assert main(["check", str(tmp_path / "val_x")]) == 0  # evaluation scenes only: counted whole
    assert "1 samples from 1 scenes (target 1: 100.0%" in capsys.readouterr().out


def test_check_reports_missing_files(tmp_path, capsys):
    from model.synth.cli import main

    d = tmp_path / "bad" / "0000001_0"
    d.mkdir(parents=True)
    (d / "meta.json").write_text(json.dumps({"sunny": False, "sun": None, "pixels": [[1, 1]] * 4}))
    assert main(["check", str(tmp_path / "bad")]) == 1
    assert "missing image.png" in capsys.readouterr().out


def test_domes(renderer):
    from model.synth.domes import sample_domes

    d = sample_domes(range(40, 46), env_res=(32, 64))
    assert d["dome"].shape == (6, 3, 32, 128) and d["dome"].dtype == np.float32
    assert np.isfinite(d["dome"]).all() and d["dome"].min() >= 0
    again = sample_domes([42], env_res=(32, 64))
    np.testing.assert_array_equal(again["dome"][0], d["dome"][2])
    for i in range(6):
        dome = d["dome"][i].mean(0)
        if d["sunny"][i]:
            r, c = (int(v) for v in dir_to_pixel(torch.from_numpy(d["sun_dir"][i:i + 1]).double(), 32))
            assert np.unravel_index(dome.argmax(), dome.shape) == (r, c)
        else:
            assert dome.max() < 200 * np.median(dome)  # a hidden sun glows through cloud, but no splat (~1e3-1e4x)
            assert not d["sun_irradiance"][i].any()
    assert d["sunny"].any()
    assert math.isfinite(float(d["exposure_k"].sum()))


def test_variant_falls_back_to_scalar(monkeypatch):
    import pytest

    from model.synth import render

    monkeypatch.delenv("URBANLIGHT_MI_VARIANT", raising=False)
    monkeypatch.setattr(render, "llvm_path", lambda: None)
    with pytest.warns(RuntimeWarning, match="scalar_rgb"):
        assert render.select_variant() == "scalar_rgb"
    monkeypatch.setattr(render, "llvm_path", lambda: "/nonexistent/libLLVM.so.19")
    with pytest.warns(RuntimeWarning, match="falling back"):
        assert render.select_variant() == "scalar_rgb"  # the subprocess render fails: no crash here
