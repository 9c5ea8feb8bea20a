"""Train the ``Ours_SH`` add-on head (model/nets/sh_head.py) alone, on the frozen estimator's local features.

Targets are the order-5 SH projections of each probe's ground-truth local panorama in the head's log domain
(``tonemap(min(clip_local(L, M_sil, 4), 50))``, see :mod:`model.nets.sh_head`); inputs are the 3×3 F_local patches
at the probes' pixels, exactly what the local-code MLP sees. The estimator is frozen, so its patches are computed
once per sample (and cached under ``$URBANLIGHT_HOME/cache``) and a step costs only the small MLP. The result is
written as an add-on file beside the main weights (``NAME-sh.pt`` + ``NAME-sh.json``), never into them.

It is the ``finetune --preset sh-head`` of a run (about 20 min of feature extraction on one core for 15,000
samples, then minutes)::

    python -m model.train finetune --preset sh-head --run R --data ~/.cache/urbanlight/data/train
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from model.addons import features_digest, local_patch_features
from model.facade import LightingModel
from model.lighting.sh_order import project_sh_order
from model.lighting.tonemap import tonemap
from model.nets.estimator_net import gather_patches
from model.nets.sh_head import LOCAL_CLIP, SH_ORDER, SKY_CLIP, SHHead
from model.data.samples import PackedDataset
from model.train.config import SHHeadConfig
from model.lighting.tonemap import clip_local

__all__ = ["sh_targets", "extract_sh_data", "train_sh_head"]


def sh_targets(L: Tensor, S: Tensor, order: int = SH_ORDER) -> Tensor:
    """Order-``order`` SH of local panoramas in the head's log domain.

    Args:
        L: (N, 3, 64, 128) linear HDR.  S: (N, 1, 64, 128) silhouette (1 = local geometry).
    Returns:
        (N, (order+1)^2, 3) float32.
    """
    T = tonemap(clip_local(L.float(), S.float(), LOCAL_CLIP).clamp_max(SKY_CLIP))
    return project_sh_order(T, order).float()


@torch.no_grad()
def extract_sh_data(m: LightingModel, data: PackedDataset, batch: int = 8, progress: bool = True,
                    cache: Path | None = None) -> dict[str, Tensor]:
    """Frozen F_local patches at every probe and their SH targets.

    Returns:
        {"x": (N·P, 9·C') float32, "y": (N·P, 36, 3), "scene": (N·P,) scene ids}.
    """
    if cache is not None and Path(cache).is_file():
        d = torch.load(cache, weights_only=True)
        if d.get("n") == len(data) and d.get("features_sha256") == features_digest(m):
            return d
    est = m.estimator
    xs, ys, sc = [], [], []
    it = range(0, len(data), batch)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(data), desc="sh-head features", unit="sample")
    for i in it:
        idx = np.arange(i, min(len(data), i + batch))
        b = data.batch(idx)
        F_local = est.local_features(est.forward_features(b["image"].to(m.device)))
        xy = b["pixels"].float().to(m.device)
        B, P = xy.shape[:2]
        xs.append(gather_patches(F_local, xy).reshape(B * P, -1).float().cpu())
        ys.append(sh_targets(b["local"].flatten(0, 1), b["mask"].flatten(0, 1)))
        sc.append(torch.from_numpy(np.repeat(data.scene_id[idx], P)))
        if bar is not None:
            bar.update(len(idx))
    if bar is not None:
        bar.close()
    out = {"x": torch.cat(xs), "y": torch.cat(ys), "scene": torch.cat(sc), "n": len(data),
           "features_sha256": features_digest(m)}
    if cache is not None:
        Path(cache).parent.mkdir(parents=True, exist_ok=True)
        torch.save(out, cache)
    return out


def _split(scene: Tensor, val_frac: float, seed: int) -> tuple[Tensor, Tensor]:
    ids = torch.unique(scene)
    g = torch.Generator().manual_seed(seed)
    perm = ids[torch.randperm(len(ids), generator=g)]
    n_val = max(1, int(round(len(ids) * val_frac))) if len(ids) > 1 and val_frac > 0 else 0
    val_ids = perm[:n_val]
    is_val = torch.isin(scene, val_ids)
    return (~is_val).nonzero().flatten(), is_val.nonzero().flatten()


def train_sh_head(m: LightingModel, sh_data: dict[str, Tensor], cfg: SHHeadConfig = SHHeadConfig(),
                  progress: bool = True) -> tuple[SHHead, dict]:
    """Train a fresh :class:`SHHead` on extracted data; returns the head (input standardisation folded into its
    first layer; the step with the best validation MSE) and a history {"train": [(step, loss)], "val": [(step,
    mse)], "val_first" (the mean-target start), "val_last" (the returned head), "best_step", "wall_s", ...}."""
    torch.manual_seed(cfg.seed)
    x, y = sh_data["x"].float(), sh_data["y"].float()
    tr, va = _split(sh_data["scene"], cfg.val_frac, cfg.seed)
    if len(tr) == 0:
        raise ValueError("no training probes")
    mu, sd = x[tr].mean(0), x[tr].std(0).clamp_min(1e-4)
    head = SHHead(local_patch_features(m), hidden=cfg.hidden)
    last = head.layers[-1]
    with torch.no_grad():  # start at the mean target, small weights
        last.weight.mul_(0.1)
        last.bias.copy_(y[tr].mean(0).reshape(-1))
    opt = torch.optim.Adam(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: cfg.lr_final_frac + (1 - cfg.lr_final_frac) * 0.5 * (
        1 + math.cos(math.pi * min(s, cfg.steps) / max(1, cfg.steps))))
    g = torch.Generator().manual_seed(cfg.seed)

    def loss_of(idx: Tensor) -> Tensor:
        return ((head((x[idx] - mu) / sd) - y[idx]) ** 2).mean()

    @torch.no_grad()
    def val() -> float | None:
        if len(va) == 0:
            return None
        head.eval()
        v = float(torch.cat([((head((x[i] - mu) / sd) - y[i]) ** 2).mean((1, 2)) for i in va.split(4096)]).mean())
        head.train()
        return v

    hist: dict = {"train": [], "val_first": val()}
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, desc="sh-head", unit="step")
    head.train()
    best: tuple[float, int, dict] | None = None
    for step in range(1, cfg.steps + 1):
        idx = tr[torch.randint(len(tr), (min(cfg.batch, len(tr)),), generator=g)]
        loss = loss_of(idx)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step == 1 or step % cfg.log_every == 0 or step == cfg.steps:
            hist["train"].append((step, loss.item()))
            v = val()
            if v is not None:
                hist.setdefault("val", []).append((step, v))
                if best is None or v < best[0]:
                    best = (v, step, {k: t.detach().clone() for k, t in head.state_dict().items()})
            if bar is not None:
                bar.set_postfix(loss=f"{loss.item():.4f}", val=f"{v:.4f}" if v is not None else "-")
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    hist["val_final_step"] = val()
    if best is not None and hist["val_first"] is not None and best[0] < hist["val_first"]:
        head.load_state_dict(best[2])
        hist["best_step"] = best[1]
    hist["val_last"] = val()
    hist["wall_s"] = time.perf_counter() - t0
    hist["n_train"], hist["n_val"] = int(len(tr)), int(len(va))
    # fold the input standardisation into the first layer: W (x - mu)/sd + b = (W/sd) x + (b - (W/sd) mu)
    first = head.layers[0]
    with torch.no_grad():
        W = first.weight / sd
        first.bias.sub_(W @ mu)
        first.weight.copy_(W)
    head.eval().requires_grad_(False)
    return head, hist

