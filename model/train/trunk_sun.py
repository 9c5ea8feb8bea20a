"""Fine-tuning preset ``trunk-sun``: the upper trunk learns the sun from photo-only samples.

What trains: the EfficientNet-Lite0 stages at stride 32 (:data:`TRAINED_STAGES`), the trunk fusion, and every head
that reads F_global — sun position (257 classes with no-sun), sky code, sun code, sun irradiance and the visibility
map. What it reads: cached outputs of the frozen early stages (:mod:`model.train.trunk_cache`: the stride-8 and
stride-16 features of every photo variant, clean or camera-shifted, each also mirrored), so a step costs only the
stride-32 stages, the fusion and the heads. BatchNorm keeps its ImageNet statistics.

The local branch (hourglass and local-code head) reads F_global too but has no labels in photo-only samples: it
stays frozen, and a distillation term keeps its codes at random pixels where they were — the student's F_global
through the frozen local branch against the starting model's (its fusion over the cached, unchanged stride-32
features). The decoders are frozen; code labels are those of the model's own stage-1 encoders.

Validation (``val_dirs``: full or photo-only samples, clean photos): sun angular error over sunny photos, no-sun
accuracy and recall, every ``eval_every`` steps; the best score (:func:`val_score`) is kept as the run's
``model.pt``. Resumable from ``{run}/trunk_sun.state.pt`` (written every ``ckpt_minutes``).

    python -m model.train finetune --preset trunk-sun --run RUN --from shipped --data DIR [--data DIR] \
        --val DIR [--val DIR]
"""

from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from model.data.samples import PackedDataset, pack
from model.facade import LightingModel
from model.lighting.sun import NO_SUN, mean_sun_direction, sun_class, sun_mask, sun_patch_target
from model.lighting.tonemap import tonemap
from model.train.loop import _save_atomic
from model.train.losses import code_l2, masked_l1
from model.train.stages import (expected_direction_loss, extract_global_codes, irradiance_usable, soft_sun_targets,
                                sun_irradiance_targets)
from model.train.trunk_cache import TrunkCache, Variant, build_trunk_cache, default_variants, mirror_dir, mirror_dome

__all__ = ["TRAINED_STAGES", "TrunkSunConfig", "TrunkSun", "train_trunk_sun", "val_score", "evaluate",
           "data_record"]

TRAINED_STAGES = (5, 6)
"""EfficientNet-Lite0 stages that train (192 and 320 channels at stride 32); they read the cached stage-4 output."""


@dataclass(frozen=True)
class TrunkSunConfig:
    """Settings of the ``trunk-sun`` fine-tuning preset (steps are cut to ``max_minutes`` when given)."""

    steps: int = 4000
    batch: int = 16
    sub_batch: int = 4
    """Photos per step for the pixel-level terms (visibility map, local distillation) and the decoded domes."""
    pixel_every: int = 2
    """Steps between two steps that compute the pixel-level terms (they cost most of a step)."""
    lr: float = 3e-4
    trunk_lr_mult: float = 0.3
    """The trained trunk stages' learning rate, relative to ``lr`` (pretrained weights move less)."""
    weight_decay: float = 1e-4
    warmup: int = 100
    n_shift: int = 1
    """Camera-shifted variants per photo in the cache (plus the clean one; all also mirrored)."""
    sun_sigma_deg: float = 10.0
    w_pos: float = 1.0
    w_sun_cos: float = 1.0
    w_nosun: float = 2.0
    """Weight of a sunless photo in the sun-position loss, relative to a sunny one."""
    w_sky_code: float = 1.0
    w_sun_code: float = 2.0
    w_pano_sky: float = 0.5
    w_pano_sun: float = 0.5
    w_irradiance: float = 0.5
    w_vis: float = 1.0
    w_local: float = 1.0
    local_pixels: int = 16
    irradiance_eps: float = 1e-3
    min_irradiance: float = 1e-2
    eval_every: int = 200
    ckpt_minutes: float = 5.0
    seed: int = 0


def val_score(r: dict) -> float:
    """Model choice on validation photos (lower is better): the sun's mean angular error over sunny photos plus 30°
    for each unit of missed no-sun balanced accuracy."""
    bal = 0.5 * (r["sunny_recall"] + r["nosun_recall"])
    return r["e_ang_mean"] + 30.0 * (1.0 - bal)


class _Pool:
    """Training photos of several packed datasets and their trunk caches, addressed by one flat index."""

    def __init__(self, sets: list[tuple[PackedDataset, TrunkCache, dict]]):
        self.sets = sets
        self.offsets = np.cumsum([0] + [len(d) for d, *_ in sets])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def split(self, flat: np.ndarray) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """(set index, positions in the batch, indices in that set) for each set the flat indices touch."""
        out = []
        for k in range(len(self.sets)):
            pos = np.flatnonzero((flat >= self.offsets[k]) & (flat < self.offsets[k + 1]))
            if len(pos):
                out.append((k, pos, flat[pos] - self.offsets[k]))
        return out


def _labels(m: LightingModel, data: PackedDataset, cfg: TrunkSunConfig, sky_clip: float) -> dict:
    """Per-sample labels that need the frozen encoders or the measured sun: codes and ln irradiance."""
    codes = extract_global_codes(m, data, sky_clip=sky_clip)
    t = sun_irradiance_targets(data, cfg.irradiance_eps)
    return {"z_sky": codes["z_sky"], "z_sun": codes["z_sun"], "log_irr": t,
            "irr_ok": irradiance_usable(data, t, cfg.min_irradiance, cfg.irradiance_eps)}


def _batch(pool: _Pool, idx: np.ndarray, vidx: np.ndarray, variants: list[Variant], sub: int) -> dict:
    """Cached features and labels of (sample, variant) pairs, mirrored where the variant is; the first ``sub`` items
    also carry the visibility map."""
    B = len(idx)
    f8 = torch.zeros(B, 40, 30, 40)
    f16 = torch.zeros(B, 112, 15, 20)
    f32 = torch.zeros(B, 320, 8, 10)
    sky = torch.zeros(B, 3, 32, 128)
    sun_dir = torch.zeros(B, 3)
    sunny = torch.zeros(B, dtype=torch.bool)
    z_sky, z_sun = torch.zeros(B, 16), torch.zeros(B, 45)
    log_irr, irr_ok = torch.zeros(B), torch.zeros(B, dtype=torch.bool)
    vis = torch.zeros(min(sub, B), 1, 240, 320)
    flip = torch.tensor([variants[v].flip for v in vidx])
    for k, pos, ii in pool.split(idx):
        data, cache, lab = pool.sets[k]
        a, b_, c = cache.take(ii, vidx[pos])
        p = torch.from_numpy(pos)
        f8[p], f16[p], f32[p] = a, b_, c
        sky[p] = torch.from_numpy(np.ascontiguousarray(data.sky[ii])).float().permute(0, 3, 1, 2)
        sun_dir[p] = torch.from_numpy(np.ascontiguousarray(data.sun_dir[ii])).float()
        sunny[p] = torch.from_numpy(np.ascontiguousarray(data.sunny[ii])).bool()
        t = torch.from_numpy(ii)
        fl = flip[p][:, None]
        z_sky[p] = torch.where(fl, cache.z_sky_flip[t], lab["z_sky"][t])
        z_sun[p] = torch.where(fl, cache.z_sun_flip[t], lab["z_sun"][t])
        log_irr[p], irr_ok[p] = lab["log_irr"][t], lab["irr_ok"][t]
        for q, i in zip(pos.tolist(), ii.tolist()):
            if q < len(vis):
                vis[q, 0] = torch.from_numpy(np.asarray(data.vis[i], dtype=np.float32))
    f = flip[:, None, None, None]
    vis = torch.where(f[:len(vis)], torch.flip(vis, dims=[-1]), vis)
    return {"f8": f8, "f16": f16, "f32": f32, "sky": torch.where(f, mirror_dome(sky), sky),
            "sun_dir": torch.where(flip[:, None], mirror_dir(sun_dir), sun_dir), "sunny": sunny,
            "z_sky": z_sky, "z_sun": z_sun, "log_irr": log_irr, "irr_ok": irr_ok, "vis": vis}


class TrunkSun(nn.Module):
    """The trained parts (upper trunk stages, fusion, global heads) and the frozen ones the losses read."""

    def __init__(self, m: LightingModel, cfg: TrunkSunConfig, sky_clip: float):
        super().__init__()
        est = m.estimator
        bb = est.backbone
        self.cfg, self.sky_clip = cfg, sky_clip
        self.upper = nn.ModuleList(bb.trunk.stages[i] for i in TRAINED_STAGES)
        self.fusion = bb.fusion
        self.sky_code_head, self.sun_code_head = est.sky_code_head, est.sun_code_head
        self.sun_position_head, self.visibility_head = est.sun_position_head, est.visibility_head
        self.sun_irradiance_head = getattr(est, "sun_irradiance_head", None)
        self._ref = {"estimator": est}  # a plain dict: not a submodule (its .train() would refreeze the trunk)
        for mod in [*self.upper, self.fusion, self.sky_code_head, self.sun_code_head, self.sun_position_head,
                    self.visibility_head, self.sun_irradiance_head]:
            if mod is not None:
                mod.requires_grad_(True)
        frozen = {"teacher_fusion": copy.deepcopy(bb.fusion).eval().requires_grad_(False),
                  "local_feature": est.local_feature, "local_code_head": est.local_code_head,
                  "sky": m.sky_decoder, "sun": m.sun_decoder}
        for mod in frozen.values():
            mod.requires_grad_(False)
        self._frozen = frozen
        self.sun_norm = m.cfg.global_ae.sun_solid_angle_norm

    def trained_parameters(self) -> tuple[list, list]:
        """(trunk stage parameters, the others)."""
        trunk = [p for s in self.upper for p in s.parameters()]
        ids = {id(p) for p in trunk}
        rest = [p for p in self.parameters() if id(p) not in ids and p.requires_grad]
        return trunk, rest

    def train(self, mode: bool = True) -> TrunkSun:
        super().train(mode)
        self.upper.eval()  # BatchNorm keeps the pretrained statistics
        for mod in self._frozen.values():
            mod.eval()
        return self

    def features(self, f8: Tensor, f16: Tensor) -> Tensor:
        x = f16
        for s in self.upper:
            x = s(x)
        return self.fusion([f8, f16, x])

    def forward(self, b: dict, g: torch.Generator, pixels: bool = True) -> dict[str, Tensor]:
        c, fz, est = self.cfg, self._frozen, self._ref["estimator"]
        F_global = self.features(b["f8"], b["f16"])
        sunny, sun_dir = b["sunny"], b["sun_dir"]
        logits = self.sun_position_head(F_global).float()
        target = soft_sun_targets(sun_dir, sunny, c.sun_sigma_deg)
        w = torch.where(sunny, 1.0, c.w_nosun)
        losses = {"pos": c.w_pos * (-(target * torch.log_softmax(logits, 1)).sum(1) * w).sum() / w.sum()}
        if c.w_sun_cos:
            losses["sun_cos"] = c.w_sun_cos * expected_direction_loss(logits, sun_dir, sunny)
        z_sky, z_sun = self.sky_code_head(F_global), self.sun_code_head(F_global)
        losses["sky_code"] = c.w_sky_code * code_l2(z_sky, b["z_sky"])
        losses["sun_code"] = c.w_sun_code * code_l2(z_sun, b["z_sun"], sunny.float())
        n = b["vis"].shape[0]
        if c.w_pano_sky or c.w_pano_sun:
            G = b["sky"][:n]
            M = sun_mask(sun_dir[:n], present=sunny[:n])
            if c.w_pano_sky:
                target_sky = tonemap(G.clamp_max(self.sky_clip))
                losses["pano_sky"] = c.w_pano_sky * masked_l1(fz["sky"](z_sky[:n], sun_dir[:n], sunny[:n]),
                                                              target_sky, 1 - M)
            if c.w_pano_sun:
                t_sun = tonemap(sun_patch_target(G, sun_dir[:n], self.sun_norm))
                losses["pano_sun"] = c.w_pano_sun * masked_l1(fz["sun"](z_sun[:n], M), t_sun, M)
        if self.sun_irradiance_head is not None and c.w_irradiance:
            ok = b["irr_ok"]
            if bool(ok.any()):
                err = self.sun_irradiance_head(F_global)[:, 0].float() - b["log_irr"]
                losses["irradiance"] = c.w_irradiance * (err.abs() * ok).sum() / ok.sum()
        if c.w_vis and pixels:
            M_vis = self.visibility_head(F_global[:n]).float()
            losses["vis"] = c.w_vis * ((M_vis - b["vis"]) ** 2).mean()
        if c.w_local and pixels:
            with torch.no_grad():
                F_t = fz["teacher_fusion"]([b["f8"][:n], b["f16"][:n], b["f32"][:n]])
                xy = torch.stack([torch.randint(0, 320, (n, c.local_pixels), generator=g),
                                  torch.randint(0, 240, (n, c.local_pixels), generator=g)], -1).float()
                z_t = est.local_codes(fz["local_feature"](F_t), xy)
            z_s = est.local_codes(fz["local_feature"](F_global[:n]), xy)
            losses["local"] = c.w_local * code_l2(z_s, z_t)
        losses["total"] = sum(losses.values())
        with torch.no_grad():
            losses["acc_top1"] = (logits.argmax(1) == sun_class(sun_dir, sunny)).float().mean()
        return losses


@torch.no_grad()
def evaluate(net: TrunkSun, sets: list[tuple[PackedDataset, TrunkCache]], batch: int = 32) -> dict:
    """Sun angular error (sunny photos) and the no-sun verdict (P(no sun) ≥ 0.5) on clean validation photos."""
    net.eval()
    errs, nosun_p, sunny_all = [], [], []
    for data, cache in sets:
        for s in range(0, len(data), batch):
            idx = np.arange(s, min(len(data), s + batch))
            f8, f16, _ = cache.take(idx, np.zeros(len(idx), dtype=np.int64))
            probs = torch.softmax(net.sun_position_head(net.features(f8, f16)).float(), 1)
            d = mean_sun_direction(probs)
            true = torch.from_numpy(np.asarray(data.sun_dir[idx], dtype=np.float32))
            sunny = torch.from_numpy(np.asarray(data.sunny[idx], dtype=bool))
            cos = (d * true).sum(1).clamp(-1, 1)
            errs.append(torch.rad2deg(torch.acos(cos))[sunny])
            nosun_p.append(probs[:, NO_SUN])
            sunny_all.append(sunny)
    net.train()
    e = torch.cat(errs)
    p = torch.cat(nosun_p)
    sunny = torch.cat(sunny_all)
    called_sunless = p >= 0.5
    r = {"n": int(len(p)), "n_sunny": int(sunny.sum()),
         "e_ang_mean": float(e.mean()) if len(e) else float("nan"),
         "e_ang_median": float(e.median()) if len(e) else float("nan"),
         "sunny_recall": float((~called_sunless[sunny]).float().mean()) if bool(sunny.any()) else 1.0,
         "nosun_recall": float(called_sunless[~sunny].float().mean()) if bool((~sunny).any()) else 1.0,
         "nosun_accuracy": float((called_sunless == ~sunny).float().mean())}
    r["score"] = val_score(r)
    return r


def data_record(sets: list[PackedDataset]) -> dict:
    """The record of the photos a run trained on, as the other stages write it (``scenes``: the scene ids as
    ranges, which ``python -m model.eval`` checks an evaluation's scenes against)."""
    from model.provenance import scene_ranges

    names = [n for d in sets for n in d.names]
    return {"dir": str(sets[0].root) if sets else None, "dirs": [str(d.root) for d in sets], "n": len(names),
            "per_dir": [len(d) for d in sets],
            "first": names[0] if names else None, "last": names[-1] if names else None,
            "scenes": scene_ranges([int(s) for d in sets for s in d.scene_id.tolist()])}


def _sky_clip(m: LightingModel) -> float:
    """The sky code's clip: the autoencoder config's, else stage 1's recorded setting."""
    v = getattr(m.cfg.global_ae, "sky_clip", None)
    if v is None:
        v = m.meta.get("stages", {}).get("stage1", {}).get("config", {}).get("sky_clip")
    if v is None:
        raise ValueError("the model records no sky clip (global_ae.sky_clip)")
    return float(v)


def _lr_at(step: int, total: int, cfg: TrunkSunConfig) -> float:
    if step < cfg.warmup:
        return (step + 1) / cfg.warmup
    t = (step - cfg.warmup) / max(1, total - cfg.warmup)
    return 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, t)))


def train_trunk_sun(m: LightingModel, data_dirs: list[Path], run_dir: Path, cfg: TrunkSunConfig, *,
                    val_dirs: list[Path] | None = None, max_minutes: float | None = None, log=print) -> dict:
    """Run the preset on ``m`` in place (resumable in ``run_dir``); returns the stage record. With validation sets,
    ``m`` ends holding the best validated weights, which are also ``run_dir/model.pt``."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    sky_clip = _sky_clip(m)
    variants = default_variants(cfg.n_shift)
    sets = []
    for d in data_dirs:
        data = pack(Path(d))
        cache = build_trunk_cache(m, data, variants, sky_clip)
        sets.append((data, cache, _labels(m, data, cfg, sky_clip)))
    pool = _Pool(sets)
    vsets = []
    for d in val_dirs or []:
        data = pack(Path(d), allow_reserved=True)
        vsets.append((data, build_trunk_cache(m, data, [Variant(False, None)], sky_clip)))
    net = TrunkSun(m, cfg, sky_clip).train()
    trunk_p, rest_p = net.trained_parameters()
    opt = torch.optim.AdamW([{"params": trunk_p, "lr": cfg.lr * cfg.trunk_lr_mult, "base": cfg.trunk_lr_mult},
                             {"params": rest_p, "lr": cfg.lr, "base": 1.0}], weight_decay=cfg.weight_decay)
    state_path, log_path = run_dir / "trunk_sun.state.pt", run_dir / "trunk_sun.jsonl"
    step, wall, best, history = 0, 0.0, None, []
    g = torch.Generator().manual_seed(cfg.seed)
    total = cfg.steps
    if state_path.exists():
        st = torch.load(state_path, weights_only=True)
        net.load_state_dict(st["net"], strict=False)
        opt.load_state_dict(st["opt"])
        step, wall, best, history = st["step"], st["wall"], st["best"], st["history"]
        total = max(st["total"], cfg.steps)  # a larger ``steps`` extends the schedule (e.g. after the data grew)
        g.set_state(st["rng"])
        log(f"trunk-sun: resumed at step {step}/{total}")
    t_start = time.time()
    deadline = t_start + 60 * max_minutes if max_minutes is not None else None
    if vsets and best is None:
        r0 = evaluate(net, vsets)
        best = {"step": step, **r0}
        history.append({"step": step, **r0})
        log(f"trunk-sun: start val {json.dumps(r0)}")
        m.save(run_dir / "model.pt", meta=m.meta)
    last_ckpt = time.time()
    while step < total:
        if deadline is not None and time.time() > deadline:
            log(f"trunk-sun: time budget reached at step {step}")
            break
        t0 = time.time()
        for grp in opt.param_groups:
            grp["lr"] = cfg.lr * grp["base"] * _lr_at(step, total, cfg)
        idx = torch.randint(len(pool), (cfg.batch,), generator=g).numpy()
        vidx = torch.randint(len(variants), (cfg.batch,), generator=g).numpy()
        b = _batch(pool, idx, vidx, variants, cfg.sub_batch)
        losses = net(b, g, pixels=step % max(1, cfg.pixel_every) == 0)
        opt.zero_grad(set_to_none=True)
        losses["total"].backward()
        torch.nn.utils.clip_grad_norm_(trunk_p + rest_p, 5.0)
        opt.step()
        step += 1
        wall += time.time() - t0
        if step % 10 == 0:
            rec = {"step": step, "wall_s": round(wall, 1),
                   **{k: round(float(v.detach()), 5) for k, v in losses.items()}}
            with open(log_path, "a") as f:
                f.write(json.dumps(rec) + "\n")
        if vsets and (step % cfg.eval_every == 0 or step == total):
            r = evaluate(net, vsets)
            history.append({"step": step, **r})
            log(f"trunk-sun: step {step} val {json.dumps(r)}")
            if r["score"] < best["score"]:
                best = {"step": step, **r}
                m.save(run_dir / "model.pt", meta=m.meta)
        if time.time() - last_ckpt > 60 * cfg.ckpt_minutes or step == total:
            _save_atomic({"net": {k: v for k, v in net.state_dict().items()}, "opt": opt.state_dict(), "step": step,
                          "wall": wall, "best": best, "history": history, "total": total, "rng": g.get_state(),
                          "cfg": asdict(cfg)}, state_path)
            last_ckpt = time.time()
    if vsets and (run_dir / "model.pt").exists():
        m.estimator.load_state_dict(LightingModel.load(run_dir / "model.pt").estimator.state_dict())
    rec = {"preset": "trunk-sun", "steps": step, "planned_steps": total, "wall_s": round(wall, 1),
           "photos_per_s": round(step * cfg.batch / wall, 3) if wall else None, "batch": cfg.batch,
           "photos": len(pool), "variants": len(variants), "trained_stages": list(TRAINED_STAGES),
           "data": data_record([d for d, _, _ in sets]), "val": [str(d) for d in val_dirs or []], "best": best,
           "history": history, "config": asdict(cfg)}
    return rec
