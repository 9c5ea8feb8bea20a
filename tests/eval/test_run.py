"""``python -m model.eval`` end to end on a fake dataset with a random tiny model, and the scorer on an oracle."""

from __future__ import annotations

import json
import math
import shutil

import pytest
import torch
from PIL import Image

from model.eval.baselines import mean_lighting
from model.eval.run import Scorer, collate, load_sample, main, resolve_model
from model.data.samples import list_samples
from tests.train.fake_data import make_fake_dataset

PREDICTORS = ("model", "model_camera_shift", "baseline")
METRIC_KEYS = {
    "sun_direction": {"E_ang": {"mean", "median", "n"}, "E_az": {"mean", "median", "n"},
                      "E_el": {"mean", "median", "n"}, "E_az_bias": None, "E_el_bias": None},
    "no_sun": {"accuracy": None, "no_sun_recall": None, "sun_recall": None, "n": None},
    **{p: {t: {"mae", "rmse"} for t in ("linear", "linear_without_sun", "log")} | {"n": None}
       for p in ("dome", "local")},
    "sun_energy": {"log_ratio": {"mean", "median", "n"}, "abs_log_ratio": {"mean", "median", "n"},
                   "n_sun_missed": None},
    "probe_visibility": {k: None for k in ("accuracy", "accuracy_uncertain_as_lit", "accuracy_strict", "accuracy_confident",
                                           "uncertain_fraction", "lit_recall", "shadowed_recall", "n")},
    "relighting": {"diffuse": {"mae", "rmse"}, "glossy": {"mae", "rmse"}, "n": None},
    "visibility_map": {"accuracy": None, "iou_lit": None, "n": None},
    "silhouette": {"iou": None, "n": None},
}


def _check_keys(d, spec, where):
    assert isinstance(d, dict), where
    assert set(d) == set(spec), f"{where}: {sorted(d)} != {sorted(spec)}"
    for k, sub in spec.items():
        if isinstance(sub, dict):
            _check_keys(d[k], sub, f"{where}.{k}")
        elif isinstance(sub, set):
            assert set(d[k]) == sub, f"{where}.{k}"


def _numbers(d, where=""):
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _numbers(v, f"{where}.{k}")
    else:
        yield where, d


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaldata")
    ev = make_fake_dataset(root / "heldout", scenes=2, lightings=2, probes=2, seed=11)
    tr = make_fake_dataset(root / "train", scenes=2, lightings=2, probes=4, seed=12)
    dirs = list_samples(ev)
    # sample 0 has only 1 probe (the batch pads); sample 1 has only the required files (SPEC §3)
    meta = json.loads((dirs[0] / "meta.json").read_text())
    meta["pixels"], meta["pixel_sun_visible"] = meta["pixels"][:1], meta["pixel_sun_visible"][:1]
    (dirs[0] / "meta.json").write_text(json.dumps(meta))
    (dirs[0] / "local_1.exr").unlink()
    (dirs[0] / "local_1_mask.png").unlink()
    for p in list(dirs[1].glob("*_mask.png")) + [dirs[1] / "visibility.png"]:
        p.unlink()
    meta = json.loads((dirs[1] / "meta.json").read_text())
    meta = {k: meta[k] for k in ("sunny", "sun", "pixels", "pixel_sun_visible", "exposure_k")}
    (dirs[1] / "meta.json").write_text(json.dumps(meta))
    return ev, tr


class TestCommand:
    def test_end_to_end(self, datasets, tiny_checkpoint, home, tmp_path, capsys):
        ev, tr = datasets
        out, sheet = tmp_path / "res.json", tmp_path / "sheet.png"
        rc = main(["--data", str(ev), "--weights", str(tiny_checkpoint), "--baseline-data", str(tr), "--camera-shift",
                   "--out", str(out), "--contact-sheet", str(sheet), "--batch", "3", "--no-progress"])
        assert rc == 0
        res = json.loads(out.read_text())
        text = capsys.readouterr().out
        assert "local MAE log" in text and "baseline" in text and "model_camera_shift" in text
        # identity, data, baseline
        assert res["format"] == "urbanlight-eval" and res["model"]["name"] == "urbanlight-tiny-test"
        assert res["model"]["sha256"] and res["model"]["preset"] == "tiny"
        assert res["data"]["n_samples"] == 4 and res["data"]["n_probes"] == 7 and res["data"]["n_sunny"] == 3
        assert res["data"]["seeds"] == [[0, 1]]
        assert res["baseline"]["n_samples"] == 4 and res["baseline"]["source"] == str(tr.resolve())
        assert res["settings"]["camera_shift"] is True
        assert list(res["metrics"]) == list(PREDICTORS)
        # every key, all finite
        for p in PREDICTORS:
            spec = dict(METRIC_KEYS)
            if p == "baseline":  # no visibility map or silhouettes to score
                assert res["metrics"][p]["visibility_map"] is None and res["metrics"][p]["silhouette"] is None
                spec = {k: v for k, v in spec.items() if k not in ("visibility_map", "silhouette")}
                got = {k: v for k, v in res["metrics"][p].items() if k not in ("visibility_map", "silhouette")}
            else:
                got = res["metrics"][p]
            _check_keys(got, spec, p)
            unc = got["probe_visibility"]["uncertain_fraction"]
            for where, v in _numbers(got, p):
                if v is None and where.endswith("accuracy_confident") and unc == 1.0:
                    continue  # a random model is uncertain everywhere: no confident verdicts to score
                assert isinstance(v, (int, float)) and math.isfinite(v), f"{where} = {v}"
        m = res["metrics"]["model"]
        assert m["local"]["n"] == 7 and m["relighting"]["n"] == 7 and m["sun_direction"]["E_ang"]["n"] == 3
        assert m["visibility_map"]["n"] == 3 and m["silhouette"]["n"] == 5  # sample 1 has neither file (probes: 1 + 2 + 2)
        assert res["metrics"]["model_camera_shift"] != m  # the perturbed photos change the predictions
        assert set(res["targets"]) >= {"sun_E_ang_mean_le_20deg", "local_log_mae_le_0.7x_baseline"}
        assert "timing" in res and res["command"][:3] == ["python", "-m", "model.eval"]
        with Image.open(sheet) as im:
            assert im.width > 320 and im.height > 240

    def test_scenes_a_stage_trained_on_are_flagged(self, datasets, tiny_model, tmp_path, capsys):
        ev, _ = datasets  # scene ids 0, (none: sample 1 keeps only the required keys), 1, 1
        stages = {"stage3s": {"data": {"n": 2, "first": "0000001_0", "last": "0000001_1", "scenes": [[1, 1]]}},
                  "stage3e": {"data": {"n": 2, "first": "0000007_0", "last": "0000007_1", "scenes": [[7, 7]]}},
                  "stage3v": {"data": {"n": 6, "first": "0000000_0", "last": "0000002_1"}}}
        ck = tmp_path / "seen.pt"
        tiny_model.save(ck, meta={"name": "urbanlight-tiny-seen", "stages": stages})
        out = tmp_path / "seen.json"
        assert main(["--data", str(ev), "--weights", str(ck), "--no-baseline", "--out", str(out), "--no-progress"]) == 0
        res = json.loads(out.read_text())
        assert res["training_overlap"] == {"n_samples": 3, "stages": {"stage3s": 2}, "unknown": {"stage3v": [0, 2]}}
        assert any("stage3s on 2 of 3 samples" in w for w in res["warnings"])
        assert any("stage3v (scenes 0..2)" in w for w in res["warnings"])
        assert "warning: the model trained on scenes of this data" in capsys.readouterr().out  # in the table too
        ck2 = tmp_path / "unseen.pt"
        tiny_model.save(ck2, meta={"name": "urbanlight-tiny-unseen", "stages": {"stage3e": stages["stage3e"]}})
        assert main(["--data", str(ev), "--weights", str(ck2), "--no-baseline", "--out", str(out), "--no-progress"]) == 0
        res = json.loads(out.read_text())
        assert res["training_overlap"]["stages"] == {} and "warnings" not in res

    def test_unseen_camera_reports_how_far_the_sun_moves(self, datasets, tiny_checkpoint, home, tmp_path):
        ev, _ = datasets
        out = tmp_path / "unseen.json"
        rc = main(["--data", str(ev), "--weights", str(tiny_checkpoint), "--no-baseline", "--unseen-camera",
                   "--out", str(out), "--batch", "2", "--no-progress"])
        assert rc == 0
        res = json.loads(out.read_text())
        assert list(res["metrics"]) == ["model", "model_unseen_camera"] and res["settings"]["unseen_camera"] is True
        a, b = res["metrics"]["model"], res["metrics"]["model_unseen_camera"]
        assert b != a  # the perturbed photos change the predictions
        inv = res["invariance"]["unseen_camera"]
        assert inv["E_ang_mean_change"] == pytest.approx(b["sun_direction"]["E_ang"]["mean"]
                                                         - a["sun_direction"]["E_ang"]["mean"])
        assert inv["no_sun_recall_change"] == pytest.approx(b["no_sun"]["no_sun_recall"]
                                                                   - a["no_sun"]["no_sun_recall"])

    def test_resolve_random(self):
        m = resolve_model("random:tiny:3")
        assert m.identity["random_weights"] and m.preset == "tiny"


class TestScorer:
    def test_oracle_is_perfect(self, datasets):
        """The ground truth scored as a prediction gives zero errors and perfect accuracies."""
        ev, _ = datasets
        b = collate([load_sample(d) for d in list_samples(ev)])
        pred = {"dome": b["sky"], "sun_dir": b["sun_dir"], "has_sun": b["sunny"], "P_local": b["local"],
                "vis_class": b["pixel_vis"].long()}
        s = Scorer()
        s.add(pred, b)
        r = s.result()
        assert r["sun_direction"]["E_ang"]["mean"] < 1e-3 and r["no_sun"]["accuracy"] == 1.0
        for p in ("dome", "local"):
            for t in ("linear", "linear_without_sun", "log"):
                assert r[p][t]["mae"] == 0 and r[p][t]["rmse"] == 0
        assert r["sun_energy"]["abs_log_ratio"]["median"] == 0 and r["sun_energy"]["log_ratio"]["n"] == 3
        assert r["probe_visibility"]["accuracy"] == 1.0 and r["probe_visibility"]["accuracy_strict"] == 1.0
        assert r["relighting"]["diffuse"]["rmse"] == 0 and r["relighting"]["glossy"]["mae"] == 0

    def test_baseline_through_scorer(self, datasets):
        ev, tr = datasets
        b = collate([load_sample(d) for d in list_samples(ev)[:2]])
        s = Scorer()
        s.add(mean_lighting(tr, progress=False).predict(*b["valid"].shape), b)
        r = s.result()
        assert r["local"]["n"] == 3 and r["visibility_map"] is None


class TestLoadSample:
    def test_required_file_missing(self, datasets, tmp_path):
        ev, _ = datasets
        d = tmp_path / "s"
        shutil.copytree(list_samples(ev)[2], d)
        s = load_sample(d)
        assert s["image"].shape == (3, 240, 320) and s["local"].shape == (2, 3, 64, 128)
        assert torch.equal(s["xy_net"], torch.tensor(json.loads((d / "meta.json").read_text())["pixels"]).float())
        (d / "local_1.exr").unlink()
        with pytest.raises(FileNotFoundError, match="local_1.exr"):
            load_sample(d)

    def test_pixels_follow_image_size(self, datasets, tmp_path):
        ev, _ = datasets
        d = tmp_path / "s"
        shutil.copytree(list_samples(ev)[2], d)
        Image.open(d / "image.png").resize((640, 480)).save(d / "image.png")
        meta = json.loads((d / "meta.json").read_text())
        meta["pixels"][0] = [639, 0]
        (d / "meta.json").write_text(json.dumps(meta))
        s = load_sample(d)
        assert torch.allclose(s["xy_net"][0], torch.tensor([319.25, -0.25]))


class TestHeldoutCheck:
    """The command refuses a missing or empty dataset with the command that renders the held-out set, and warns
    when the held-out set of SPEC §4 is incomplete (figures then not comparable with a model card's)."""

    def test_missing_and_empty_data_are_refused_with_the_command(self, tmp_path, tiny_checkpoint, capsys):
        from model.eval.run import heldout_check

        for d in (tmp_path / "nowhere", tmp_path):
            err, warn = heldout_check(d)
            assert warn is None and "--seeds 1000000:1000500 --lightings 1 --quality standard" in err
            assert str(d) in err
        rc = main(["--data", str(tmp_path / "nowhere"), "--weights", str(tiny_checkpoint), "--no-baseline"])
        assert rc == 2 and "python -m model.synth generate --out" in capsys.readouterr().err

    def test_incomplete_heldout_set_warns(self, tmp_path):
        from model.eval.run import heldout_check

        d = make_fake_dataset(tmp_path / "heldout", scenes=3, lightings=1)
        assert heldout_check(d) == (None, None)  # no manifest: any dataset, nothing to compare with
        (d / "manifest.json").write_text(json.dumps({"runs": [{"seeds": [1000000, 1000500]}]}))
        err, warn = heldout_check(d)
        assert err is None and "only 3 of the 500 held-out samples" in warn
        assert heldout_check(d, limit=2) == (None, None)  # a --limit within what is there: as asked
        (d / "manifest.json").write_text(json.dumps({"runs": [{"seeds": [0, 3]}]}))
        assert heldout_check(d) == (None, None)  # another dataset, complete as far as anyone knows
