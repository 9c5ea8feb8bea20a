"""Visibility calibration (model.train.calibrate): the bias shifts the head's logit everywhere, the sweep scores
it as the evaluation does, the choice and the CLI record it."""

import json

import pytest
import torch

from model.facade import LightingModel
from model.train.calibrate import apply_visibility_bias, calibrate_visibility, choose, sweep
from model.train.cli import main as train_main
from tests.train.fake_data import make_fake_dataset


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    return make_fake_dataset(tmp_path_factory.mktemp("fakecal"), scenes=2, lightings=2, probes=4)


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return LightingModel.build("tiny", seed=0).eval()


def _logit(p):
    p = p.clamp(1e-6, 1 - 1e-6)
    return torch.log(p) - torch.log1p(-p)


class TestApply:
    def test_logit_shift_in_map_and_pixels(self, tiny):
        m = LightingModel.build("tiny", seed=0).eval()
        img = torch.rand(2, 3, 240, 320, generator=torch.Generator().manual_seed(1))
        xy = torch.tensor([[[40.0, 30.0], [200.0, 100.0]], [[10.0, 200.0], [300.0, 5.0]]])
        with torch.no_grad():
            before = m.visibility(m.encode(img))
            apply_visibility_bias(m, 1.25)
            f = m.encode(img)
            after = m.visibility(f)
            loc = m.local_lighting(f, xy)
            g = m.global_lighting(f)
        torch.testing.assert_close(_logit(after), _logit(before) + 1.25, atol=2e-3, rtol=1e-3)
        assert not torch.allclose(after, before)
        # the per-pixel path reads the same calibrated map: patch mean x P(sun)
        from model.facade import map_patches

        want = (map_patches(after, xy).flatten(2).mean(-1) * (1 - g.no_sun_prob)[:, None]).clamp(0, 1)
        torch.testing.assert_close(loc.sun_visibility.float(), want, atol=1e-4, rtol=1e-3)


def _synthetic(lit_logit=-0.5, shadow_logit=-3.0):
    """4 photos, 4 probes each; probes alternate lit / shadowed; the map holds one logit per probe's patch."""
    P, N = 4, 4
    logit = torch.full((P, 1, 240, 320), shadow_logit)
    xy = torch.tensor([[[20.0 + 60 * n, 30.0 + 40 * n] for n in range(N)]] * P)
    gt = torch.tensor([[n % 2 == 0 for n in range(N)]] * P)
    for p in range(P):
        for n in range(N):
            if gt[p, n]:
                x, y = int(xy[p, n, 0]), int(xy[p, n, 1])
                logit[p, 0, y - 3:y + 4, x - 3:x + 4] = lit_logit
    return {"logit": logit.half(), "p_sun": torch.ones(P), "has_sun": torch.ones(P, dtype=torch.bool), "xy": xy,
            "pixel_vis": gt, "valid": torch.ones(P, N, dtype=torch.bool), "vis": torch.full((P, 240, 320), -1.0)}


class TestSweep:
    def test_under_confident_lit_probes_are_recovered(self):
        rows = sweep(_synthetic(), biases=(-1.0, 0.0, 1.0, 2.0))
        by = {r["bias"]: r for r in rows}
        assert by[0.0]["lit_recall"] == 0.0 and by[0.0]["shadowed_recall"] == 1.0 and by[0.0]["probe_accuracy"] == 0.5
        assert by[1.0]["probe_accuracy"] == 1.0  # lit 0.62 (uncertain, soft >= 0.5), shadowed 0.12
        assert by[2.0]["probe_accuracy"] == 1.0 and by[2.0]["n_probes"] == 16
        assert choose(rows)["bias"] == 1.0  # the smaller of the tied best

    def test_no_sun_means_shadowed(self):
        d = _synthetic(lit_logit=3.0)
        d["has_sun"][:] = False
        d["p_sun"][:] = 0.0
        rows = sweep(d, biases=(0.0, 2.0))
        assert all(r["lit_recall"] == 0.0 and r["shadowed_recall"] == 1.0 for r in rows)

    def test_map_accuracy_where_maps_exist(self):
        d = _synthetic()
        d["vis"][0] = (d["logit"][0, 0].float() > -1).float()  # lit exactly in the lit patches
        r = {r["bias"]: r for r in sweep(d, biases=(0.0, 1.0))}
        assert r[0.0]["map_accuracy"] < 1.0 and r[1.0]["map_accuracy"] == 1.0

    def test_choose_ties_and_empty(self):
        rows = [{"bias": b, "probe_accuracy": a} for b, a in ((-1.0, 0.8), (0.5, 0.9), (-0.5, 0.9), (2.0, 0.7))]
        assert choose(rows)["bias"] in (0.5, -0.5) and abs(choose(rows)["bias"]) == 0.5
        with pytest.raises(ValueError):
            choose([{"bias": 0.0, "probe_accuracy": float("nan")}])

    def test_min_gain_keeps_the_trained_weights(self):
        rows = [{"bias": 0.0, "probe_accuracy": 0.884}, {"bias": 0.5, "probe_accuracy": 0.886},
                {"bias": 2.0, "probe_accuracy": 0.880}]
        assert choose(rows)["bias"] == 0.5
        assert choose(rows, min_gain=0.005)["bias"] == 0.0
        assert choose(rows, min_gain=0.001)["bias"] == 0.5
        assert choose([r for r in rows if r["bias"]], min_gain=0.5)["bias"] == 0.5  # no bias 0 swept: the best


class TestCalibrate:
    def test_records_and_accumulates(self, fake):
        m = LightingModel.build("tiny", seed=0).eval()
        b0 = m.estimator.visibility_head.layers.out.conv.bias.detach().clone()
        r1 = calibrate_visibility(m, [fake], biases=(0.0, 3.0), progress=False, min_gain=0.0)
        r2 = calibrate_visibility(m, [fake], biases=(-3.0, 1.0), progress=False)
        b1 = m.estimator.visibility_head.layers.out.conv.bias.detach()
        total = r1["visibility_logit_bias"] + r2["visibility_logit_bias"]
        torch.testing.assert_close(b1, b0 + total)
        assert m.meta["calibration"]["visibility_logit_bias_total"] == pytest.approx(total)
        assert len(m.meta["calibration"]["history"]) == 1 and len(r2["sweep"]) == 2

    def test_cli(self, fake, tmp_path):
        src, out, js = tmp_path / "w.pt", tmp_path / "cal.pt", tmp_path / "cal.json"
        LightingModel.build("tiny", seed=0).save(src, fp16_parts=("visibility_head",))
        assert train_main(["calibrate", "--weights", str(src), "--data", str(fake), "--out", str(out),
                           "--biases", "0,1.5", "--min-gain", "0", "--camera-shift", "--json", str(js), "--no-progress"]) == 0
        a, b = LightingModel.load(src), LightingModel.load(out)
        rec = json.loads(js.read_text())
        assert rec["camera_shift"] and [r["bias"] for r in rec["sweep"]] == [0.0, 1.5]
        assert rec["sweep"][0]["n_probes"] == 2 * 4 * 4  # 4 photos x 4 probes, clean and shifted
        assert b.meta["calibration"]["visibility_logit_bias"] == rec["visibility_logit_bias"]
        assert b.meta["stored_fp16"] == ["visibility_head"]
        d = (b.estimator.visibility_head.layers.out.conv.bias - a.estimator.visibility_head.layers.out.conv.bias)
        assert float(d) == pytest.approx(rec["visibility_logit_bias"], abs=2e-3)

    def test_cli_no_data(self, tmp_path):
        with pytest.raises(FileNotFoundError):
            train_main(["calibrate", "--weights", "shipped", "--data", str(tmp_path), "--out", str(tmp_path / "x.pt"),
                        "--no-progress"])
