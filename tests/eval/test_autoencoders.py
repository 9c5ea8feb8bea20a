"""The autoencoder report (model.eval.autoencoders, ``python -m model.eval --autoencoders``)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from model.eval.autoencoders import (CONDITIONS, PCABaseline, _fixed_pattern, _rainbow, global_figures, load_domes,
                                     mean_dome)
from model.eval.run import main
from model.lighting.sun import sun_mask
from model.lighting.tonemap import inverse_tonemap, tonemap


def _domes(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    el = torch.rand(n, generator=g) * 1.2 + 0.15
    az = torch.rand(n, generator=g) * 6.2 - 3.1
    sd = torch.stack([el.cos() * az.sin(), el.cos() * az.cos(), el.sin()], -1)
    H = torch.rand(n, 3, 32, 128, generator=g) * 0.5 + torch.tensor([0.3, 0.5, 1.0]).view(1, 3, 1, 1)
    H = H + sun_mask(sd) * torch.tensor([800.0, 700.0, 600.0]).view(1, 3, 1, 1)  # a white-ish sun patch
    return H, sd, torch.ones(n, dtype=torch.bool)


def _write(d, n, seed=0):
    d.mkdir(parents=True)
    H, sd, sunny = _domes(n, seed)
    np.savez(d / "domes_0000000_0000010.npz", dome=H.numpy(), sun_dir=sd.numpy(), sunny=sunny.numpy(),
             condition=(np.arange(n) % 3).astype(np.int8))
    return d


def test_perfect_reconstruction_scores_zero():
    H, sd, sunny = _domes(8)
    f = global_figures(H, H, sd, sunny)
    assert f["log_mae"] == 0 and f["colour_angle_deg"] < 0.05 and f["sun_colour_deg"] < 0.05
    assert f["fixed_pattern"] == 0 and f["border_rows"] == 0 and f["seam"] < 0.05  # a noisy truth: its own seam
    assert f["sun_drawn"] == 1.0 and f["rainbow"] == f["rainbow_truth"] == 0.0


def test_colour_shift_and_lost_sun_are_seen():
    H, sd, sunny = _domes(8)
    M = sun_mask(sd)
    tinted = H * torch.tensor([1.0, 1.0, 0.6]).view(1, 3, 1, 1)
    f = global_figures(tinted * (1 - M) + H * M, H, sd, sunny)
    assert f["colour_angle_deg"] > 5 and f["sun_colour_deg"] < 0.5 and f["log_mae"] > 0.01
    f = global_figures(H * (1 - M) + 0.3 * M, H, sd, sunny)  # no sun drawn
    assert f["sun_drawn"] == 0.0


def test_log_mae_sky_leaves_the_sun_patch_out():
    H, sd, sunny = _domes(6)
    M = sun_mask(sd)
    f = global_figures(H * (1 - M) + 2.0 * H * M, H, sd, sunny)  # wrong inside the sun's patch only
    assert f["log_mae"] > 0.001 and f["log_mae_sky"] == 0.0
    f = global_figures(H * (1 - M) * 1.5 + H * M, H, sd, sunny)  # wrong outside it only
    assert f["log_mae_sky"] > f["log_mae"] > 0.01
    none = torch.zeros_like(sunny)  # sunless: the whole dome counts
    f = global_figures(H * 1.5, H, sd, none)
    assert f["log_mae_sky"] == pytest.approx(f["log_mae"], rel=1e-6)


def test_seam_sees_a_discontinuity_at_the_wrap_only():
    x = (torch.arange(128) / 128).view(1, 1, 1, 128)
    smooth = inverse_tonemap((1 + 0.2 * torch.sin(2 * math.pi * x)).expand(4, 3, 32, 128))  # periodic
    ramp = inverse_tonemap((1 + 0.5 * x).expand(4, 3, 32, 128))  # jumps by 0.5 at the seam
    H, sd, sunny = _domes(4)
    assert global_figures(smooth, H, sd, sunny)["seam"] < 0.01
    assert global_figures(ramp, H, sd, sunny)["seam"] > 0.4


def test_rainbow_counts_pixels_off_the_windows_colour():
    H, sd, sunny = _domes(4)
    M = sun_mask(sd)
    cols = torch.arange(128).view(1, 1, 1, 128) % 3
    rgb = torch.stack([(cols == c).float() for c in range(3)], 1)[:, :, 0]  # alternating pure R, G, B columns
    P = H * (1 - M) + 800.0 * M * rgb
    assert (_rainbow(P, sd) > 0.9).all() and (_rainbow(H, sd) == 0).all()


def test_fixed_pattern_sees_a_common_texture_not_noise():
    g = torch.Generator().manual_seed(1)
    pattern = 0.05 * torch.randn(3, 32, 128, generator=g)
    noise = 0.05 * torch.randn(64, 3, 32, 128, generator=g)
    assert _fixed_pattern(noise) < 0.01
    assert abs(_fixed_pattern(noise + pattern) - 0.05) < 0.01
    assert _fixed_pattern(torch.full((64, 3, 32, 128), 0.3)) == 0  # a level is no pattern


def test_pca_reconstructs_its_span_and_mean_dome():
    g = torch.Generator().manual_seed(2)
    basis = torch.randn(3, 3 * 32 * 128, generator=g) * 0.1
    T = 1.0 + torch.randn(80, 3, generator=g) @ basis  # T-space domes in a 3-dimensional affine span
    H = inverse_tonemap(T.view(80, 3, 32, 128))
    pca = PCABaseline(H, k=61)
    new = inverse_tonemap((1.0 + torch.randn(4, 3, generator=g) @ basis).view(4, 3, 32, 128))
    assert torch.allclose(tonemap(pca(new)), tonemap(new), atol=1e-4)
    assert pca.k == 61 and torch.allclose(mean_dome(H), H.double().mean(0).float())
    with pytest.raises(ValueError, match="more than 61"):
        PCABaseline(H[:10])


def test_load_domes_limit_and_missing(tmp_path):
    d = load_domes(_write(tmp_path / "d", 10), limit=7)
    assert d["dome"].shape == (7, 3, 32, 128) and d["condition"].tolist() == [0, 1, 2, 0, 1, 2, 0]
    with pytest.raises(FileNotFoundError):
        load_domes(tmp_path / "nothing")


@pytest.mark.parametrize("weights", ["random:small-v2", "random:tiny"])
def test_cli_writes_per_condition_figures(tmp_path, weights, capsys):
    data, base = _write(tmp_path / "val", 10, 0), _write(tmp_path / "train", 10, 1)
    out, sheet = tmp_path / "ae.json", tmp_path / "sheet.png"
    rc = main(["--autoencoders", "--data", str(data), "--baseline-domes", str(base), "--weights", weights,
               "--out", str(out), "--contact-sheet", str(sheet), "--sheet-rows", "3", "--no-progress"])
    assert rc == 0 and sheet.is_file()
    res = json.loads(out.read_text())["autoencoders"]["global"]
    assert set(res) == {"model", "model_patch", "mean_lighting"}  # 10 training domes: too few for either PCA
    for pred in res.values():
        assert set(pred) == {"all", *CONDITIONS}
        for key in ("log_mae", "colour_angle_deg", "sun_colour_deg", "rainbow", "fixed_pattern"):
            assert isinstance(pred["all"][key], float) and math.isfinite(pred["all"][key]), key
    assert res["model"]["all"]["log_mae"] != res["mean_lighting"]["all"]["log_mae"]
    assert "log_mae" in capsys.readouterr().out


def test_pca_baselines_with_enough_training_domes(tmp_path):
    from model.eval.autoencoders import evaluate_autoencoders
    from model.eval.run import resolve_model

    data, base = _write(tmp_path / "val", 8, 0), _write(tmp_path / "train", 70, 1)
    res = evaluate_autoencoders(resolve_model("random:tiny"), data, baseline_domes=base)["global"]
    assert {"pca16", "pca61"} <= set(res)
    for k in ("pca16", "pca61"):
        f = res[k]["all"]
        assert math.isfinite(f["log_mae_sky"]) and f["log_mae_sky"] < res["mean_lighting"]["all"]["log_mae_sky"]


def test_cli_missing_data_is_a_clear_error(tmp_path, capsys):
    assert main(["--autoencoders", "--data", str(tmp_path / "none"), "--weights", "random:tiny"]) == 2
    assert "no dome shards" in capsys.readouterr().err
    assert main(["--autoencoders", "--data", str(tmp_path / "none"), "--weights", "random:tiny", "--local-sheet",
                 str(tmp_path / "x.png")]) == 2
    assert "--local-data" in capsys.readouterr().err


@pytest.mark.parametrize("weights", ["random:small-v2", "random:tiny"])
def test_cli_local_figures(tmp_path, weights):
    from tests.train.fake_data import make_fake_dataset

    data, samples = _write(tmp_path / "val", 10, 0), make_fake_dataset(tmp_path / "samples", scenes=2, lightings=1)
    out, sheet = tmp_path / "ae.json", tmp_path / "local.png"
    rc = main(["--autoencoders", "--data", str(data), "--local-data", str(samples), "--weights", weights,
               "--out", str(out), "--local-sheet", str(sheet), "--no-progress"])
    assert rc == 0
    from PIL import Image

    w, h = Image.open(sheet).size
    assert (w, h) == (2 * (2 * 128 + 4), 2 * 8 * (64 + 4))  # 8 probes (< 12), truth | reconstruction, drawn 2x
    loc = json.loads(out.read_text())["autoencoders"]["local"]
    assert loc["model"]["n"] == 8 and 0 <= loc["model"]["silhouette_iou"] <= 1
    for key in ("log_mae", "fixed_pattern", "border_rows", "seam"):
        assert math.isfinite(loc["model"][key]) and math.isfinite(loc["mean_panorama"][key])
    assert loc["model"]["log_mae"] != loc["mean_panorama"]["log_mae"]


def test_service_composition_is_the_facades_dome():
    """``compose="service"`` is what ``decode_dome`` draws (D_sky's whole dome plus the splat); ``"patch"`` is
    stage 1's ``P_sky (1 - M_sun) + P_sun``: the two agree outside the sun patch and differ inside it."""
    from model.eval.autoencoders import reconstruct
    from model.facade import LightingModel

    m = LightingModel.build("small-v2", seed=0)
    H, sd, sunny = _domes(4)
    sunny[1] = False
    svc = reconstruct(m, H, sd, sunny, compose="service")
    patch = reconstruct(m, H, sd, sunny, compose="patch")
    with torch.no_grad():
        z_sky = m.sky_encoder(tonemap(H.clamp_max(m.cfg.global_ae.sky_clip)))
        want = m.decode_dome(z_sky, m.sun_encoder(tonemap(H)), sd, sunny).P_global
    assert torch.allclose(svc, want.float(), rtol=1e-5, atol=1e-6)
    out = (1 - sun_mask(sd, present=sunny)).bool().expand_as(H)
    assert torch.allclose(svc[out], patch[out], rtol=1e-5, atol=1e-6)
    assert not torch.allclose(svc[0][~out[0]], patch[0][~out[0]])
    assert torch.equal(svc[1], patch[1])  # no sun: both are D_sky's dome
    with pytest.raises(ValueError, match="compose"):
        reconstruct(m, H, sd, sunny, compose="splat")


def test_local_scores_see_a_seam_in_a_local_panorama():
    """The local figures' ``seam``: a 64-row panorama continuous across azimuth scores ~0, one with a jump at the
    wrap scores the jump."""
    from model.eval.autoencoders import _local_scores

    n = 3
    x = torch.linspace(0, 1, 128).view(1, 1, 1, 128)
    truth = inverse_tonemap((1 + 0.3 * torch.sin(2 * math.pi * x)).expand(n, 3, 64, 128).contiguous())
    ramp = inverse_tonemap((1 + 0.5 * x).expand(n, 3, 64, 128).contiguous())
    probes = {"local": truth, "sample": torch.zeros(n, dtype=torch.long), "sun_dir": torch.tensor([[0.0, 0.6, 0.8]]),
              "sunny": torch.tensor([False])}
    assert _local_scores(truth, probes)["seam"] < 0.01 and _local_scores(truth, probes)["border_rows"] == 0
    assert _local_scores(ramp, probes)["seam"] > 0.4
