"""The three training stages (paper §7.2) as loss modules, plus code extraction between them.

Each stage is an ``nn.Module`` whose ``forward(batch)`` returns a dict of weighted loss terms with the sum under
"total" (so ``torch.nn.parallel.DistributedDataParallel`` can wrap it); the loop lives in ``model.train.loop``.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.eval.metrics import sun_energy as measured_energy
from model.facade import LightingModel
from model.lighting.panorama import PANO_W, roll_azimuth
from model.lighting.sun import (N_CELLS, NO_SUN, cell_directions, cos_mask, mean_sun_direction, sun_class,
                               sun_mask, sun_patch_target, sun_radiance, sun_rgb_irradiance)
from model.lighting.tonemap import clip_local, inverse_tonemap, tonemap
from model.data.augment import TRAIN_JPEG_QUALITY, camera_shift, maybe_distort, rotate_dir_z
from model.train.config import Stage1Config, Stage2Config, Stage3Config, Stage3GlobalConfig
from model.data.samples import PackedDataset
from model.train.losses import code_l2, log_energy_loss, masked_l1, masked_l2, sun_energy, sun_position_ce

__all__ = ["Stage1", "Stage1SunDecoder", "measured_energy_loss", "energy_log_ratio_loss", "sun_energy_batch", "Stage2", "Stage3", "Stage3Global", "Stage3Vis", "stage3g_batch", "stage3v_batch", "Stage3Irradiance", "stage3i_batch", "init_irradiance_head", "sun_irradiance_targets", "soft_sun_targets", "expected_direction_loss", "extract_global_codes", "extract_local_codes"]


class Stage1(nn.Module):
    """Global autoencoder: E_sky, E_sun, D_sky, D_sun and the info encoders E'_sky, E'_sun."""

    def __init__(self, m: LightingModel, info: dict[str, nn.Module], cfg: Stage1Config):
        super().__init__()
        self.cfg = cfg
        self.sky_encoder, self.sun_encoder = m.sky_encoder, m.sun_encoder
        self.sky_decoder, self.sun_decoder = m.sky_decoder, m.sun_decoder
        self.sky_info, self.sun_info = info["sky_info_encoder"], info["sun_info_encoder"]
        self.sun_norm = m.cfg.global_ae.sun_solid_angle_norm
        self.sky_clip = m.cfg.global_ae.sky_clip

    def forward(self, H: Tensor, sun_dir: Tensor, sunny: Tensor) -> dict[str, Tensor]:
        c = self.cfg
        M = sun_mask(sun_dir, present=sunny)
        T = tonemap(H)
        T_sky = tonemap(H.clamp_max(self.sky_clip))
        z_sky, z_sun = self.sky_encoder(T_sky), self.sun_encoder(T)
        s, u = self.sky_decoder(z_sky, sun_dir, sunny), self.sun_decoder(z_sun, M)
        P_sky, P_sun = inverse_tonemap(s), sun_radiance(u, sun_dir, self.sun_norm).to(s.dtype)
        H_hat = P_sky * (1 - M) + P_sun
        w = sunny.float()
        E_true = sun_energy(H, M, background=None)
        E_pred = sun_energy(P_sun, M)
        losses = {
            "sky": c.w_sky * masked_l1(s, T_sky, 1 - M),
            "sun": c.w_sun * masked_l1(u, tonemap(sun_patch_target(H, sun_dir, self.sun_norm)), M),
            "hdr": c.w_hdr * masked_l1(tonemap(H_hat), T),
            "energy": c.w_energy * log_energy_loss(E_pred, E_true, w),
            "sun_out": c.w_sun_out * masked_l2(u, torch.zeros_like(u), 1 - M),
            "info_sky": c.w_info * ((z_sky - self.sky_info(s.detach().clamp_min(0))) ** 2).mean(),
            "info_sun": c.w_info * ((z_sun - self.sun_info(u.detach().clamp_min(0))) ** 2).mean(),
        }
        losses["total"] = sum(losses.values())
        return losses


def stage1_batch(batch: dict, cfg: Stage1Config, g: torch.Generator) -> tuple[Tensor, Tensor, Tensor]:
    H = batch["dome"].clamp_min(0)
    (H,) = maybe_distort([H], cfg.distort_p, g)
    return H, batch["sun_dir"], batch["sunny"]


def measured_energy_loss(H_hat: Tensor, H: Tensor, sun_dir: Tensor, sunny: Tensor, eps: float,
                         pred_dir: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Mean over sunny items of |ln((E_pred + eps) / (E_true + eps))| per channel, E the sun's energy in a dome as
    the evaluation measures it (:func:`model.eval.metrics.sun_energy` at the true sun: the 9x9 window's excess over
    the median of the ring outside it, times the solid angle), of the composed prediction ``H_hat`` and the true
    dome ``H``. With ``pred_dir``, ``H_hat``'s sun is measured there instead (a prediction decoded at the sun the
    model reports, as the evaluation measures it). Returns (loss, E_pred (B, 3) float64, E_true)."""
    E_pred = measured_energy(H_hat, sun_dir if pred_dir is None else pred_dir, sunny).double()
    E_true = measured_energy(H, sun_dir, sunny).double()
    return energy_log_ratio_loss(E_pred, E_true, sunny, eps), E_pred, E_true


def energy_log_ratio_loss(E_pred: Tensor, E_true: Tensor, sunny: Tensor, eps: float) -> Tensor:
    """Mean over sunny items of |ln((E_pred + eps) / (E_true + eps))| per channel (E (B, 3)); sunless items count
    nothing (their log 0 - log 0)."""
    d = (torch.log(E_pred + eps) - torch.log(E_true + eps)).abs().mean(-1).float()
    return torch.where(sunny.bool(), d, 0.0).sum() / sunny.float().sum().clamp_min(1.0)


class Stage1SunDecoder(nn.Module):
    """Stage 1 ``sun-energy``: D_sun refitted with the sun energy measured as the evaluation measures it; E_sky, E_sun, D_sky frozen.

    The decoded dome is composed as stage 1 composes it (P_sky (1 - M_sun) + P_sun, D_sun's patch drawn; inference
    draws a sub-pixel splat of the patch's energy instead), the sun's energy taken from it with
    :func:`model.eval.metrics.sun_energy` (the 9x9 window's excess over the median of the ring outside it, times the
    solid angle) at the true sun, and compared in log ratio per channel with the same estimator on the true dome.
    Stage 1's L1 terms keep the patch's shape and D_sun's output outside the mask at zero.
    """

    def __init__(self, m: LightingModel, cfg):
        super().__init__()
        self.cfg = cfg
        self.sun_decoder = m.sun_decoder
        self.sun_norm = m.cfg.global_ae.sun_solid_angle_norm
        self.sky_clip = m.cfg.global_ae.sky_clip
        self._frozen = {"sky_encoder": m.sky_encoder, "sun_encoder": m.sun_encoder, "sky_decoder": m.sky_decoder}

    def forward(self, H: Tensor, sun_dir: Tensor, sunny: Tensor) -> dict[str, Tensor]:
        c, fz = self.cfg, self._frozen
        M = sun_mask(sun_dir, present=sunny)
        T = tonemap(H)
        with torch.no_grad():
            z_sky = fz["sky_encoder"](tonemap(H.clamp_max(self.sky_clip)))
            z_sun = fz["sun_encoder"](T)
            P_sky = inverse_tonemap(fz["sky_decoder"](z_sky, sun_dir, sunny).float())
        u = self.sun_decoder(z_sun, M)
        P_sun = sun_radiance(u, sun_dir, self.sun_norm)
        H_hat = P_sky * (1 - M) + P_sun
        if c.energy_measure == "splat":  # the energy the service's splat carries: the patch's excess over D_sky
            E_pred = sun_rgb_irradiance(P_sun, P_sky, M).double()
            E_true = measured_energy(H, sun_dir, sunny).double()
            energy = energy_log_ratio_loss(E_pred, E_true, sunny, c.energy_eps)
        elif c.energy_measure == "window":
            energy, E_pred, E_true = measured_energy_loss(H_hat, H, sun_dir, sunny, c.energy_eps)
        else:
            raise ValueError(f"energy_measure: 'window' or 'splat', not {c.energy_measure!r}")
        losses = {
            "energy": c.w_energy * energy,
            "sun": c.w_sun * masked_l1(u, tonemap(sun_patch_target(H, sun_dir, self.sun_norm)), M),
            "hdr": c.w_hdr * masked_l1(tonemap(H_hat), T),
            "sun_out": c.w_sun_out * masked_l2(u, torch.zeros_like(u), 1 - M),
        }
        losses["total"] = sum(losses.values())
        with torch.no_grad():  # logged: the evaluation's |log ratio| of the mean-RGB energy, median over the batch
            lr = torch.log((E_pred.mean(-1) + 1e-6) / (E_true.mean(-1) + 1e-6))[sunny.bool()]
            losses["abs_log_ratio_median"] = lr.abs().median().float() if lr.numel() else torch.zeros(())
        return losses


def sun_energy_batch(domes, cfg, g: torch.Generator) -> tuple[Tensor, Tensor, Tensor]:
    """Domes for stage 1 ``sun-energy``: ``scene_fraction`` of the batch from the scene samples' sky domes (those after
    ``domes.n_generator``), the rest from the generator's shards (all from whichever kind is there alone); then as
    stage 1 (:func:`stage1_batch`)."""
    n_gen = domes.n_generator
    n_scene = len(domes) - n_gen
    k = cfg.batch if not n_gen else int(round(cfg.batch * cfg.scene_fraction)) if n_scene else 0

    def draw(start: int, n: int, size: int) -> Tensor:
        return start + torch.randint(n, (size,), generator=g) if size else torch.zeros(0, dtype=torch.long)

    idx = torch.cat([draw(0, n_gen, cfg.batch - k), draw(n_gen, n_scene, k)])
    return stage1_batch(domes.batch(idx.numpy()), cfg, g)


class Stage2(nn.Module):
    """Local autoencoder: E_local, D_sil, R_app, with frozen E_sky, E_sun."""

    def __init__(self, m: LightingModel, cfg: Stage2Config):
        super().__init__()
        self.cfg, self.sky_clip, self.local_clip = cfg, m.cfg.global_ae.sky_clip, m.cfg.local_ae.local_clip
        self.local_encoder, self.silhouette_decoder, self.appearance_renderer = (
            m.local_encoder, m.silhouette_decoder, m.appearance_renderer)
        self._frozen = [m.sky_encoder, m.sun_encoder]  # a list: not registered as submodules (not trained, not synced)

    def forward(self, G: Tensor, L: Tensor, S: Tensor, sun_dir: Tensor, sunny: Tensor) -> dict[str, Tensor]:
        """G (B,3,32,128), L (B,3,64,128), S (B,1,64,128), sun_dir (B,3), sunny (B,); items 2i, 2i+1 are a pair."""
        c = self.cfg
        with torch.no_grad():
            z_sky = self._frozen[0](tonemap(G.clamp_max(self.sky_clip)))
            z_sun = self._frozen[1](tonemap(G))
        M_cos = cos_mask(sun_dir, present=sunny)
        T_L = tonemap(clip_local(L, S, self.local_clip))
        z_l = self.local_encoder(T_L)
        A = self.appearance_renderer(z_l, z_sky, z_sun, M_cos)
        S_hat = self.silhouette_decoder(z_l)
        z_swap = z_l.view(-1, 2, z_l.shape[-1]).flip(1).reshape_as(z_l)
        A_x = self.appearance_renderer(z_swap, z_sky, z_sun, M_cos)
        losses = {
            "app": c.w_app * masked_l1(A, T_L, S) + c.w_app_l2 * masked_l2(A, T_L, S),
            "sil": c.w_sil * masked_l1(S_hat, S) + c.w_sil_l2 * masked_l2(S_hat, S),
            "id": c.w_id * ((z_l[0::2] - z_l[1::2]) ** 2).mean(),
            "cross": c.w_cross * masked_l1(A_x, T_L, S) + c.w_cross_l2 * masked_l2(A_x, T_L, S),
        }
        losses["total"] = sum(losses.values())
        return losses


def stage2_batch(data: PackedDataset, groups: list[list[int]], cfg: Stage2Config, g: torch.Generator):
    """batch/2 pairs: two lightings of the same scene, the same probe; rotation and distortion applied."""
    n_pairs = max(1, cfg.batch // 2)
    gi = torch.randint(len(groups), (n_pairs,), generator=g).tolist()
    idx, probes = [], []
    for k in gi:
        grp = groups[k]
        perm = torch.randperm(len(grp), generator=g)[:2].tolist()
        j = int(torch.randint(data.local.shape[1], (1,), generator=g))
        idx += [grp[perm[0]], grp[perm[1]]]
        probes += [j, j]
    b = data.batch(idx)
    ar = torch.arange(len(idx))
    G, L, S = b["sky"], b["local"][ar, probes], b["mask"][ar, probes]
    sun_dir, sunny = b["sun_dir"], b["sunny"]
    if torch.rand((), generator=g).item() < cfg.rotate_p:
        k = int(torch.randint(-63, 64, (1,), generator=g))
        G, L, S = roll_azimuth(G, k), roll_azimuth(L, k), roll_azimuth(S, k)
        sun_dir = rotate_dir_z(sun_dir, k * 2 * math.pi / PANO_W)
    G, L = maybe_distort([G, L], cfg.distort_p, g)
    return G, L, S, sun_dir, sunny


class Stage3(nn.Module):
    """The estimator: backbone and heads, trained on code labels and through the frozen decoders."""

    def __init__(self, m: LightingModel, cfg: Stage3Config):
        super().__init__()
        self.cfg, self.sky_clip, self.local_clip = cfg, m.cfg.global_ae.sky_clip, m.cfg.local_ae.local_clip
        self.estimator = m.estimator
        self._frozen = {"sky": m.sky_decoder, "sun": m.sun_decoder, "app": m.appearance_renderer,
                        "sil": m.silhouette_decoder}
        self.sun_norm = m.cfg.global_ae.sun_solid_angle_norm

    def forward(self, b: dict[str, Tensor], g_pred_mask: Tensor) -> dict[str, Tensor]:
        c, est, fz = self.cfg, self.estimator, self._frozen
        image, sunny, sun_dir = b["image"], b["sunny"], b["sun_dir"]
        B, P = b["pixels"].shape[:2]
        F_global = est.forward_features(image)
        M_vis = est.visibility(F_global)
        z_sky, z_sun, logits = est.global_codes(F_global)
        z_local = est.local_codes(est.local_features(F_global), b["pixels"].float())
        target_cls = sun_class(sun_dir, sunny)
        w = sunny.float()
        losses = {
            "vis": c.w_vis * ((M_vis.float() - b["vis"]) ** 2).mean(),
            "pos": c.w_pos * (sun_position_ce(logits, target_cls) if c.sun_sigma_deg <= 0 else
                              -(soft_sun_targets(sun_dir, sunny, c.sun_sigma_deg)
                                * torch.log_softmax(logits.float(), 1)).sum(1).mean()),
            "sky_code": c.w_sky_code * code_l2(z_sky, b["z_sky"]),
            "sun_code": c.w_sun_code * code_l2(z_sun, b["z_sun"], w),
            "local_code": c.w_local_code * code_l2(z_local, b["z_local"]),
        }
        if c.w_sun_cos:
            losses["sun_cos"] = c.w_sun_cos * expected_direction_loss(logits, sun_dir, sunny)
        if c.w_irradiance and "log_irradiance" in b and est.cfg.sun_irradiance_head:
            ok = b["irradiance_ok"].float()
            err = (est.sun_log_irradiance(F_global).float() - b["log_irradiance"]).abs()
            losses["irradiance"] = c.w_irradiance * (err * ok).sum() / ok.sum().clamp_min(1)
        # L_pano through the frozen decoders (gradients reach the codes, not the decoders)
        G = b["sky"]
        M = sun_mask(sun_dir, present=sunny)
        losses["pano_sky"] = c.w_pano_sky * masked_l1(fz["sky"](z_sky, sun_dir, sunny),
                                                      tonemap(G.clamp_max(self.sky_clip)), 1 - M)
        losses["pano_sun"] = c.w_pano_sun * masked_l1(fz["sun"](z_sun, M),
                                                      tonemap(sun_patch_target(G, sun_dir, self.sun_norm)), M)
        n = min(c.pano_probes, P)
        zl = z_local[:, :n].reshape(B * n, -1)
        rep = lambda t: t.repeat_interleave(n, dim=0)  # noqa: E731
        # exposure bias: part of the batch renders with its own predicted global codes and predicted sun
        use_pred = rep(g_pred_mask.to(image.device))
        with torch.no_grad():
            probs = torch.softmax(logits.float(), 1)
            d_pred = mean_sun_direction(probs)
            has_pred = probs[:, NO_SUN] < 0.5
        zs = torch.where(use_pred[:, None], rep(z_sky), rep(b["z_sky"]))
        zu = torch.where(use_pred[:, None], rep(z_sun), rep(b["z_sun"]))
        Mc = torch.where(use_pred[:, None, None, None], cos_mask(rep(d_pred), rep(has_pred)),
                         cos_mask(rep(sun_dir), rep(sunny)))
        L = b["local"][:, :n].reshape(B * n, 3, 64, 128)
        S = b["mask"][:, :n].reshape(B * n, 1, 64, 128)
        T_L = tonemap(clip_local(L, S, self.local_clip))
        losses["pano_app"] = c.w_pano_app * masked_l1(fz["app"](zl, zs, zu, Mc), T_L, S)
        losses["pano_sil"] = c.w_pano_sil * ((fz["sil"](zl) - S) ** 2).mean()
        losses["total"] = sum(losses.values())
        return losses


def stage3_batch(data: PackedDataset, codes: dict[str, Tensor], cfg: Stage3Config, g: torch.Generator,
                 irradiance: tuple[Tensor, Tensor] | None = None):
    """Random samples with their code labels and the exposure-bias mask; with ``irradiance`` = (ln E targets (N,),
    usable (N,) bool) from :func:`sun_irradiance_targets`, those of the batch too."""
    idx = torch.randint(len(data), (cfg.batch,), generator=g).numpy()
    b = data.batch(idx)
    if cfg.photo_aug_p > 0:
        flip = torch.rand(len(idx), generator=g) < cfg.photo_aug_p
        if flip.any():
            b["image"][flip] = camera_shift(b["image"][flip], g, exposure=0.0, jpeg_quality=TRAIN_JPEG_QUALITY)
    ii = torch.from_numpy(idx)
    b["z_sky"], b["z_sun"], b["z_local"] = codes["z_sky"][ii], codes["z_sun"][ii], codes["z_local"][ii]
    if irradiance is not None:
        b["log_irradiance"], b["irradiance_ok"] = irradiance[0][ii], irradiance[1][ii]
    g_pred_mask = torch.rand(len(idx), generator=g) < cfg.predicted_codes_p
    return b, g_pred_mask


def soft_sun_targets(sun_dir: Tensor, sunny: Tensor, sigma_deg: float) -> Tensor:
    """Target distributions (B, 257) over the sun classes: a von Mises-Fisher-like bump of angular width
    ``sigma_deg`` around the true sun over the 256 cell centres (one-hot when sigma_deg = 0), one-hot no-sun
    for sunless samples."""
    B = sun_dir.shape[0]
    target = torch.zeros(B, N_CELLS + 1, dtype=torch.float32, device=sun_dir.device)
    hard = sun_class(sun_dir, sunny)
    if sigma_deg <= 0:
        return target.scatter_(1, hard[:, None], 1.0)
    cos = (sun_dir.float() @ cell_directions(sun_dir.device).T).clamp(-1, 1)
    w = torch.exp((cos - 1) / math.radians(sigma_deg) ** 2)  # ≈ exp(-θ²/2σ²)
    w = w / w.sum(1, keepdim=True)
    target[:, :N_CELLS] = w
    no = ~sunny.bool()
    target[no] = 0.0
    target[no, NO_SUN] = 1.0
    return target


def expected_direction_loss(logits: Tensor, sun_dir: Tensor, sunny: Tensor) -> Tensor:
    """Mean over sunny items of 1 − cos(angle) between ``sun_dir`` and the direction of the mean of the 256 cell
    centres under the softmax of the cell logits (the mean's length is ignored: only where it points counts)."""
    mean = torch.softmax(logits[:, :N_CELLS].float(), 1) @ cell_directions(logits.device)
    cos = F.cosine_similarity(mean, sun_dir.float(), dim=1)
    w = sunny.float()
    return ((1 - cos) * w).sum() / w.sum().clamp_min(1.0)


class Stage3Global(nn.Module):
    """Finetune ``global-heads`` / ``heads`` / ``sun-position`` / ``sun-code``: the global heads on cached F_global,
    or with the trunk fusion on cached trunk features (see model.train.trunk_cache)."""

    def __init__(self, m: LightingModel, cfg: Stage3GlobalConfig, sun_only: bool = False):
        """``sun_only``: only the sun-position head's losses are computed."""
        super().__init__()
        self.cfg, self.sky_clip, self.sun_only = cfg, m.cfg.global_ae.sky_clip, sun_only
        est = m.estimator
        self.fusion = est.backbone.fusion
        self.sky_code_head, self.sun_code_head = est.sky_code_head, est.sun_code_head
        self.sun_position_head = est.sun_position_head
        self._frozen = {"sky": m.sky_decoder, "sun": m.sun_decoder}
        self.sun_norm = m.cfg.global_ae.sun_solid_angle_norm

    def forward(self, *args) -> dict[str, Tensor]:
        """``(f8, f16, f32, batch)``: trunk features through the fusion, or ``(F_global, batch)``."""
        c, fz = self.cfg, self._frozen
        *feats, b = args
        F_global = feats[0] if len(feats) == 1 else self.fusion(list(feats))
        logits = self.sun_position_head(F_global)
        sunny, sun_dir = b["sunny"], b["sun_dir"]
        target = soft_sun_targets(sun_dir, sunny, c.sun_sigma_deg)
        logp = torch.log_softmax(logits.float(), 1)
        losses = {"pos": c.w_pos * -(target * logp).sum(1).mean()}
        if c.w_sun_cos:
            losses["sun_cos"] = c.w_sun_cos * expected_direction_loss(logits, sun_dir, sunny)
        if not self.sun_only:
            G = b["sky"]
            z_sky, z_sun = self.sky_code_head(F_global), self.sun_code_head(F_global)
            M = sun_mask(sun_dir, present=sunny)
            losses.update({
                "sky_code": c.w_sky_code * code_l2(z_sky, b["z_sky"]),
                "sun_code": c.w_sun_code * code_l2(z_sun, b["z_sun"], sunny.float()),
            })
            s_sky = fz["sky"](z_sky, sun_dir, sunny) if (c.w_pano_sky or c.w_sun_energy) else None
            u_sun = fz["sun"](z_sun, M)
            if c.w_pano_sky:
                losses["pano_sky"] = c.w_pano_sky * masked_l1(s_sky, tonemap(G.clamp_max(self.sky_clip)), 1 - M)
            losses["pano_sun"] = c.w_pano_sun * masked_l1(u_sun, tonemap(sun_patch_target(G, sun_dir, self.sun_norm)), M)
            if c.w_sun_energy:  # decoded and measured where the frozen position head puts the sun
                d_rep = mean_sun_direction(torch.softmax(logits.detach().float(), 1))
                M_rep = sun_mask(d_rep, present=sunny)
                term = self._energy_term(s_sky, fz["sun"](z_sun, M_rep), M_rep, G, sun_dir, sunny, d_rep)
                losses["sun_energy"] = c.w_sun_energy * term
        with torch.no_grad():  # logged, not optimised: top-1 class accuracy of the batch
            acc = (logits.argmax(1) == sun_class(sun_dir, sunny)).float().mean()
        losses["total"] = sum(losses.values())
        losses["acc_top1"] = acc
        return losses


    def _energy_term(self, s_sky: Tensor, u_sun: Tensor, M: Tensor, G: Tensor, sun_dir: Tensor, sunny: Tensor,
                     pred_dir: Tensor | None = None) -> Tensor:
        """|ln((E_pred + eps) / (E_true + eps))| per channel over sunny items: the sun's energy in the dome decoded from
        the predicted codes at the true sun (or at ``pred_dir``, with ``u_sun`` and ``M`` decoded there), measured as
        the evaluation does (model.eval.metrics.sun_energy), against the same estimator on the true dome at the true
        sun. Gradients reach the sun code through the frozen D_sun."""
        d = sun_dir if pred_dir is None else pred_dir
        H_hat = inverse_tonemap(s_sky.detach().float()) * (1 - M) + sun_radiance(u_sun, d, self.sun_norm)
        return measured_energy_loss(H_hat, G, sun_dir, sunny, self.cfg.energy_eps, pred_dir)[0]


class Stage3Vis(nn.Module):
    """Finetune ``visibility``: the visibility head alone on cached F_global (L2 to the true visibility map, as stage 3)."""

    def __init__(self, m: LightingModel, cfg):
        super().__init__()
        self.cfg = cfg
        self.visibility_head = m.estimator.visibility_head

    def forward(self, F_global: Tensor, b: dict[str, Tensor]) -> dict[str, Tensor]:
        M_vis = self.visibility_head(F_global).float()
        losses = {"vis": self.cfg.w_vis * ((M_vis - b["vis"]) ** 2).mean()}
        losses["total"] = losses["vis"]
        with torch.no_grad():  # logged: pixel accuracy of the lit/shadowed verdict over sunny photos
            s = b["sunny"]
            hit = ((M_vis >= 0.5) == (b["vis"] >= 0.5)).float().mean(dim=(1, 2, 3))
            losses["acc_sunny"] = (hit * s).sum() / s.sum().clamp_min(1)
        return losses


def stage3v_batch(data: PackedDataset, cache, cfg, g: torch.Generator):
    """Cached F_global of random (sample, variant) pairs and the visibility maps (mirrored where the variant is)."""
    idx = torch.randint(len(data), (cfg.batch,), generator=g).numpy()
    vidx = torch.randint(len(cache.variants), (cfg.batch,), generator=g).numpy()
    (F_global,) = cache.take(idx, vidx)
    flip = torch.tensor([cache.variants[v].flip for v in vidx])
    vis = torch.from_numpy(np.ascontiguousarray(data.vis[idx])).float()[:, None]
    vis = torch.where(flip[:, None, None, None], torch.flip(vis, dims=[-1]), vis)
    b = {"vis": vis, "sunny": torch.from_numpy(np.ascontiguousarray(data.sunny[idx])).float()}
    return F_global, b


def sun_irradiance_targets(data: PackedDataset, eps: float, batch: int = 256) -> Tensor:
    """ln(E + eps) (N,) per sample, E the sun's mean-RGB irradiance in the true dome at the true sun as the
    evaluation measures it (:func:`model.eval.metrics.sun_energy`; 0 for overcast samples). Mirroring keeps it."""
    out = []
    sun_dir = torch.from_numpy(np.asarray(data.sun_dir, dtype=np.float32))
    sunny = torch.from_numpy(np.asarray(data.sunny, dtype=bool))
    for s in range(0, len(data), batch):
        sky = torch.from_numpy(np.array(data.sky[s:s + batch], dtype=np.float32)).permute(0, 3, 1, 2)
        E = measured_energy(sky, sun_dir[s:s + batch], sunny[s:s + batch]).double().mean(-1)  # >= 0
        out.append(torch.log(E + eps).float())
    return torch.cat(out) if out else torch.zeros(0)


def irradiance_usable(data: PackedDataset, targets: Tensor, min_irradiance: float, eps: float) -> Tensor:
    """(N,) bool: the sunny samples whose measured sun (``targets`` from :func:`sun_irradiance_targets`) is at least
    ``min_irradiance``, those the irradiance loss trains on (a sun at the horizon behind haze is left out)."""
    return torch.from_numpy(np.asarray(data.sunny, dtype=bool)) & (targets > math.log(min_irradiance + eps))


class Stage3Irradiance(nn.Module):
    """Finetune ``irradiance``: the explicit sun-irradiance head alone on cached F_global, L1 on ln(E + eps) (sunny photos)."""

    def __init__(self, m: LightingModel, cfg):
        super().__init__()
        self.cfg = cfg
        self.sun_irradiance_head = m.estimator.sun_irradiance_head

    def forward(self, F_global: Tensor, b: dict[str, Tensor]) -> dict[str, Tensor]:
        err = self.sun_irradiance_head(F_global)[:, 0].float() - b["log_irradiance"]
        losses = {"irradiance": err.abs().mean()}
        losses["total"] = losses["irradiance"]
        with torch.no_grad():  # logged: the evaluation's statistic, median |log ratio| over the batch
            losses["abs_log_median"] = err.abs().median()
        return losses


@torch.no_grad()
def init_irradiance_head(m: LightingModel, mean_log: float) -> None:
    """Start the model's sun-irradiance head from its sun-code head: the same layers copied (they already read the
    sun from F_global), the output layer's weights small and its bias ``mean_log`` (the training set's mean
    target). Weights only: the model's architecture is its config's."""
    est = m.estimator
    if not est.cfg.sun_irradiance_head:
        raise ValueError("this model has no sun-irradiance head (its config's estimator.sun_irradiance_head is False)")
    head = est.sun_irradiance_head
    head.load_state_dict({k: v for k, v in est.sun_code_head.state_dict().items() if not k.startswith("layers.conv6.")},
                         strict=False)
    head.layers.conv6.conv.weight.mul_(0.1)
    head.layers.conv6.conv.bias.fill_(float(mean_log))


def stage3i_batch(pool: np.ndarray, targets: Tensor, cache, cfg, g: torch.Generator):
    """Cached F_global of random (sample from ``pool``, variant) pairs and their ln irradiance targets."""
    idx = pool[torch.randint(len(pool), (cfg.batch,), generator=g).numpy()]
    vidx = torch.randint(len(cache.variants), (cfg.batch,), generator=g).numpy()
    (F_global,) = cache.take(idx, vidx)
    return F_global, {"log_irradiance": targets[torch.from_numpy(idx)]}


def stage3g_batch(data: PackedDataset, cache, codes: dict[str, Tensor], cfg: Stage3GlobalConfig,
                  g: torch.Generator):
    """Cached features (trunk or fused cache) of random (sample, variant) pairs and their global labels (mirrored
    where the variant is)."""
    from model.train.trunk_cache import mirror_dir, mirror_dome

    idx = torch.randint(len(data), (cfg.batch,), generator=g).numpy()
    vidx = torch.randint(len(cache.variants), (cfg.batch,), generator=g).numpy()
    feats = cache.take(idx, vidx)
    flip = torch.tensor([cache.variants[v].flip for v in vidx])
    ii = torch.from_numpy(idx)
    sky = torch.from_numpy(np.ascontiguousarray(data.sky[idx])).float().permute(0, 3, 1, 2)
    sun_dir = torch.from_numpy(np.ascontiguousarray(data.sun_dir[idx])).float()
    fl = flip[:, None]
    b = {
        "sky": torch.where(flip[:, None, None, None], mirror_dome(sky), sky),
        "sun_dir": torch.where(fl, mirror_dir(sun_dir), sun_dir),
        "sunny": torch.from_numpy(np.ascontiguousarray(data.sunny[idx])).bool(),
    }
    if codes is not None:  # (sun-position trains the sun position only and needs no code labels)
        b["z_sky"] = torch.where(fl, cache.z_sky_flip[ii], codes["z_sky"][ii])
        b["z_sun"] = torch.where(fl, cache.z_sun_flip[ii], codes["z_sun"][ii])
    return (*feats, b)


@torch.no_grad()
def extract_global_codes(m: LightingModel, data: PackedDataset, batch: int = 64, sky_clip: float | None = None) -> dict:
    """z_sky, z_sun of every sample's ground-truth dome (no augmentation; the sky clipped at ``sky_clip``, None =
    the model's ``global_ae.sky_clip``)."""
    sky_clip = m.cfg.global_ae.sky_clip if sky_clip is None else sky_clip
    zs, zu = [], []
    for i in range(0, len(data), batch):
        G = data.batch(np.arange(i, min(len(data), i + batch)))["sky"]
        zs.append(m.sky_encoder(tonemap(G.clamp_max(sky_clip))))
        zu.append(m.sun_encoder(tonemap(G)))
    return {"z_sky": torch.cat(zs), "z_sun": torch.cat(zu), "names": list(data.names)}


@torch.no_grad()
def extract_local_codes(m: LightingModel, data: PackedDataset, batch: int = 16) -> Tensor:
    """z_local (N, P, 64) of every probe of every sample (clipped at the model's ``local_ae.local_clip``)."""
    local_clip = m.cfg.local_ae.local_clip
    out = []
    for i in range(0, len(data), batch):
        b = data.batch(np.arange(i, min(len(data), i + batch)))
        L, S = b["local"], b["mask"]
        n, P = L.shape[:2]
        z = m.local_encoder(tonemap(clip_local(L.flatten(0, 1), S.flatten(0, 1), local_clip)))
        out.append(z.view(n, P, -1))
    return torch.cat(out)
