"""Stage 1d: the sun decoder alone, refitted for the sun energy as the evaluation measures it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from model import LightingModel
from model.eval import metrics as M
from model.lighting.frame import elaz_to_dir
from model.lighting.panorama import dir_to_pixel, solid_angle
from model.lighting.tonemap import tonemap
from model.train import stages as S
from model.train.cli import main as train_main
from model.train.config import stage_config
from model.data.samples import DomeSource, pack
from tests.train.fake_data import make_fake_dataset


def _domes(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Smooth skies with a one-pixel sun of known irradiance (all sunny), like the generator's splat."""
    g = torch.Generator().manual_seed(seed)
    el = torch.rand(n, generator=g) * 1.2 + 0.1
    az = torch.rand(n, generator=g) * 6.2 - 3.1
    d = elaz_to_dir(el, az).float()
    H = 0.5 + torch.rand(n, 3, 1, 1, generator=g) * torch.linspace(1.0, 0.3, 32).view(1, 1, 32, 1).expand(n, 3, 32, 128)
    row, col = dir_to_pixel(d, 32)
    om = solid_angle(32)[row, col]
    E = 2.0 + 20.0 * torch.rand(n, generator=g)
    H = H.clone()
    H[torch.arange(n), :, row, col] += (E / om)[:, None]
    return H, d, torch.ones(n, dtype=torch.bool)


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    return make_fake_dataset(tmp_path_factory.mktemp("fake1d"), scenes=2, lightings=2, probes=4)


class TestStage1SunDecoder:
    def test_only_the_sun_decoder_learns_and_energy_falls(self):
        torch.manual_seed(0)
        m = LightingModel.build("tiny", seed=0)
        m.eval()
        for p in m.parameters():
            p.requires_grad_(False)
        cfg = stage_config("stage1", "sun-energy", batch=8, lr=2e-3, w_sun=0.0, w_hdr=0.0, w_sun_out=0.0)
        mod = S.Stage1SunDecoder(m, cfg)
        mod.sun_decoder.requires_grad_(True)
        mod.train()
        before = {k: v.clone() for k, v in m.state_dict().items()}
        H, d, s = _domes(8)
        opt = torch.optim.Adam(mod.sun_decoder.parameters(), lr=cfg.lr)
        first = None
        for _ in range(25):
            loss = mod(H, d, s)
            first = float(loss["energy"].detach()) if first is None else first
            opt.zero_grad()
            loss["total"].backward()
            opt.step()
        last = float(mod(H, d, s)["energy"])
        assert last < 0.5 * first, (first, last)
        after = m.state_dict()
        changed = {k.split(".")[0] for k in after if not torch.equal(after[k], before[k])}
        assert changed == {"sun_decoder"}  # encoders, sky decoder, estimator untouched
        # the logged median is the evaluation's estimator on stage 1's composition of the decoded dome
        with torch.no_grad():
            M_ = S.sun_mask(d, present=s)
            P_sky = S.inverse_tonemap(m.sky_decoder(m.sky_encoder(tonemap(H.clamp_max(50.0)))))
            u = m.sun_decoder(m.sun_encoder(tonemap(H)), M_)
            dome = P_sky * (1 - M_) + S.sun_radiance(u, d, m.cfg.global_ae.sun_solid_angle_norm)
            lr = M.sun_energy_log_ratio(M.sun_energy(dome, d), M.sun_energy(H, d))
            assert float(mod(H, d, s)["abs_log_ratio_median"]) == pytest.approx(float(lr.abs().median()), rel=1e-3, abs=1e-4)

    def test_energy_term_zero_for_a_perfect_decoder_and_ignores_sunless(self):
        m = LightingModel.build("tiny", seed=0).eval()
        cfg = stage_config("stage1", "sun-energy", w_sun=0.0, w_hdr=0.0, w_sun_out=0.0)
        mod = S.Stage1SunDecoder(m, cfg)
        H, d, s = _domes(4)
        out_sunny = float(mod(H, d, s)["energy"])
        out_none = float(mod(H, d, torch.zeros(4, dtype=torch.bool))["energy"])
        assert out_sunny > 0 and out_none == 0.0

    def test_splat_measure_is_the_services_energy_and_it_falls(self):
        """``energy_measure="splat"``: the term compares the energy the service's splat carries (the patch's excess
        over D_sky's whole dome) with the true dome's measured energy, and D_sun alone learns it down."""
        torch.manual_seed(0)
        m = LightingModel.build("tiny", seed=0, global_ae={"decoder": "sphere"}).eval()  # D_sky takes the sun
        for p in m.parameters():
            p.requires_grad_(False)
        cfg = stage_config("stage1", "sun-energy", batch=8, lr=2e-3, energy_measure="splat")  # the patch terms
        # keep the patch above the sky, where the splat's excess (clamped at 0) has a gradient
        mod = S.Stage1SunDecoder(m, cfg)
        mod.sun_decoder.requires_grad_(True)
        H, d, s = _domes(8)
        with torch.no_grad():  # the term by hand: the facade's splat energy against the measured truth
            z_sky, z_sun = m.sky_encoder(tonemap(H.clamp_max(m.cfg.global_ae.sky_clip))), m.sun_encoder(tonemap(H))
            Ms = S.sun_mask(d, present=s)
            P_sky = S.inverse_tonemap(m.sky_decoder(z_sky, d, s).float())
            E = S.sun_rgb_irradiance(S.sun_radiance(m.sun_decoder(z_sun, Ms), d, m.cfg.global_ae.sun_solid_angle_norm), P_sky, Ms).double()
            want = (torch.log(E + 1e-2) - torch.log(M.sun_energy(H, d, s).double() + 1e-2)).abs().mean()
            assert float(mod(H, d, s)["energy"]) == pytest.approx(float(want), rel=1e-4)
        opt = torch.optim.Adam(mod.sun_decoder.parameters(), lr=cfg.lr)
        first = float(mod(H, d, s)["energy"].detach())
        for _ in range(25):
            loss = mod(H, d, s)
            opt.zero_grad()
            loss["total"].backward()
            opt.step()
        assert float(mod(H, d, s)["energy"]) < 0.7 * first
        with pytest.raises(ValueError, match="energy_measure"):
            S.Stage1SunDecoder(m, stage_config("stage1", "sun-energy", energy_measure="patch"))(H, d, s)

    def test_batch_mix(self, fake, tmp_path):
        packed = pack(fake, cache=tmp_path / "c", progress=False)
        shards = tmp_path / "shards"
        shards.mkdir()
        H, d, s = _domes(10)
        np.savez(shards / "domes_0_10.npz", dome=H.numpy(), sun_dir=d.numpy(), sunny=s.numpy())
        domes = DomeSource(shards, packed)
        assert domes.n_generator == 10 and len(domes) == 10 + len(packed)
        cfg = stage_config("stage1", "sun-energy", batch=8, scene_fraction=0.25, distort_p=0.0)
        Hb, db, sb = S.sun_energy_batch(domes, cfg, torch.Generator().manual_seed(0))
        # 6 generator domes (the one-pixel suns above), 2 scene domes
        gen = torch.from_numpy(domes.dome[:10].astype(np.float32))
        is_gen = [(Hb[i][None] == gen).flatten(1).all(1).any().item() for i in range(8)]
        assert is_gen == [True] * 6 + [False] * 2
        only_scene = DomeSource(None, packed)
        Hs, _, _ = S.sun_energy_batch(only_scene, cfg, torch.Generator().manual_seed(0))
        assert only_scene.n_generator == 0 and Hs.shape[0] == 8


class TestSunEnergyCli:
    def test_needs_stage1(self, fake, home):
        with pytest.raises(SystemExit, match="stage1"):
            train_main(["stage1", "--preset", "sun-energy", "--run", "x1d", "--model", "tiny", "--data", str(fake),
                        "--dry-run"])

    def test_runs_after_stage1_and_keeps_codes(self, fake, home):
        common = ["--run", "t1d", "--data", str(fake), "--batch", "2", "--steps", "2"]
        assert train_main(["stage1", "--model", "tiny", *common]) == 0
        run = home / "runs" / "t1d"
        m0 = LightingModel.load(run / "model.pt")
        assert train_main(["stage1", "--preset", "sun-energy", *common]) == 0
        m1 = LightingModel.load(run / "model.pt")
        st = m1.meta["stages"]["sun-energy"]
        assert st["done"] and st["steps"] == 2 and st["generator_domes"] == 0 and st["data"]["n"] == 4
        assert st["data"]["scenes"] == [[0, 1]]  # the scene ids it trained on, for model.eval's overlap check
        sd0, sd1 = m0.state_dict(), m1.state_dict()
        diff = {k.split(".")[0] for k in sd1 if not torch.equal(sd0[k], sd1[k])}
        assert diff == {"sun_decoder"}
        log = [json.loads(x) for x in (run / "sun-energy.jsonl").read_text().splitlines()]
        assert log[-1]["step"] == 2 and np.isfinite(log[-1]["loss/energy"])
        assert m1.cfg == m0.cfg  # the architecture stays the built one


def test_stage3_energy_term_is_the_measured_log_ratio():
    """The sun-code preset's term: 0 when the true dome is the decoded one, ln 2 when the true sun carries twice the energy."""
    from model.lighting.sun import sun_mask
    from model.lighting.tonemap import inverse_tonemap

    m = LightingModel.build("tiny", seed=0, estimator={"backbone": "effnet_lite0"}).eval()
    cfg = stage_config("finetune", "sun-code", energy_eps=0.0)
    mod = S.Stage3Global(m, cfg)
    H, d, s = _domes(4, seed=3)
    with torch.no_grad():
        z_sky, z_sun = m.sky_encoder(tonemap(H.clamp_max(50.0))), m.sun_encoder(tonemap(H))
        M_ = sun_mask(d, present=s)
        s_sky, u = m.sky_decoder(z_sky), m.sun_decoder(z_sun, M_)
        u = u + 3.0 * M_  # a bright patch, so the window's excess is well above the ring
        H_hat = inverse_tonemap(s_sky) * (1 - M_) + inverse_tonemap(u)
        assert float(mod._energy_term(s_sky, u, M_, H_hat, d, s)) == pytest.approx(0.0, abs=1e-5)
        E = M.sun_energy(H_hat, d)
        # a true dome whose sun window holds twice the excess energy (same ring): add E/Omega at the sun pixel
        row, col = dir_to_pixel(d, 32)
        H2 = H_hat.clone()
        H2[torch.arange(4), :, row, col] += E / solid_angle(32)[row, col][:, None]
        assert float(mod._energy_term(s_sky, u, M_, H2, d, s)) == pytest.approx(np.log(2.0), rel=1e-3)
        assert float(mod._energy_term(s_sky, u, M_, H2, d, torch.zeros(4, dtype=torch.bool))) == 0.0


def test_stage3_energy_term_at_the_reported_sun():
    """The predicted dome's sun is measured where the model reports it, the true one at the
    true sun; a sun of the right energy in the wrong place scores 0 only that way."""
    m = LightingModel.build("tiny", seed=0, estimator={"backbone": "effnet_lite0"}).eval()
    H, d, s = _domes(4, seed=5)
    d2 = torch.stack([-d[:, 1], d[:, 0], d[:, 2]], 1)  # the same elevation, 90 degrees of azimuth away
    E = M.sun_energy(H, d)
    r0, c0 = dir_to_pixel(d, 32)
    H_moved = H.clone()  # the true dome with its sun moved to d2 (same energy)
    H_moved[torch.arange(4), :, r0, c0] -= E / solid_angle(32)[r0, c0][:, None]
    row, col = dir_to_pixel(d2, 32)
    H_moved[torch.arange(4), :, row, col] += E / solid_angle(32)[row, col][:, None]
    loss_rep, E_pred, E_true = S.measured_energy_loss(H_moved, H, d, s, 0.0, pred_dir=d2)
    assert torch.allclose(E_pred.float(), E, rtol=2e-3) and float(loss_rep) < 2e-3
    loss_true = S.measured_energy_loss(H_moved, H, d, s, 1e-2)[0]  # measured at the true sun: no sun there
    assert float(loss_true) > 1.0


def test_sun_code_forward_is_finite_and_reaches_the_sun_code_head():
    """The forward with the energy at the reported sun: finite, and the sun-code head gets its gradient."""
    m = LightingModel.build("tiny", seed=0, estimator={"backbone": "effnet_lite0"}).eval()
    H, d, s = _domes(4, seed=7)
    with torch.no_grad():
        F_global = m.encode(torch.rand(4, 3, 240, 320, generator=torch.Generator().manual_seed(1))).F_global
        z_sun = m.sun_encoder(tonemap(H))
    b = {"sky": H, "sun_dir": d, "sunny": s, "z_sky": m.sky_encoder(tonemap(H.clamp_max(50.0))).detach(),
         "z_sun": z_sun}
    for p in m.estimator.sun_code_head.parameters():
        p.requires_grad_(True)
    mod = S.Stage3Global(m, stage_config("finetune", "sun-code"))
    m.zero_grad()
    loss = mod(F_global, b)
    loss["sun_energy"].backward()
    g = sum(float(p.grad.abs().sum()) for p in m.estimator.sun_code_head.parameters() if p.grad is not None)
    assert np.isfinite(float(loss["sun_energy"])) and float(loss["sun_energy"]) > 0 and g > 0
