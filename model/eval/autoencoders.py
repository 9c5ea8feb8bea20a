"""``python -m model.eval --autoencoders``: what the stage-1 autoencoder draws when it encodes a true dome.

Each dome ``H`` is encoded (``z_sky = E_sky(T(min(H, sky_clip)))``, ``z_sun = E_sun(T(H))``) and decoded at its true
sun as the service draws it (``model``: :meth:`model.facade.LightingModel.decode_dome`, D_sky's whole dome plus one
sub-pixel splat carrying the energy and colour of D_sun's patch) and as stage 1 composes it in training
(``model_patch``: ``H_hat = P_sky (1 - M_sun) + P_sun``, D_sun's patch drawn as decoded). Figures, per sky condition
of the generator ("clear", "partly", "overcast") and over all domes (``autoencoders.global``):

- ``log_mae``: mean over domes of the dome's mean |T(H_hat) - T(H)| (SPEC §2.5's ``T``, both sides clamped);
  ``log_mae_sky``: the same outside the true sun's ``M_sun`` patch (the whole dome of a sunless one), the part of
  the dome SPEC §1 draws from ``z_sky`` alone.
- ``colour_angle_deg``: median over domes of the per-dome median angle between the RGB vectors of H_hat and H.
- ``sun_colour_deg`` (sunny domes): median angle between the RGB sun energies of H_hat and H, each measured as
  :func:`model.eval.metrics.sun_energy` (the 9×9 window's excess over the ring outside it, times the solid angle).
- ``sun_log_ratio``: median |ln(mean-RGB energy of H_hat / of H)|; ``sun_drawn``: share of sunny domes whose decoded
  sun carries at least half the true sun's energy (drawn above the surrounding sky).
- ``rainbow`` (sunny domes): mean share of the window's sun-lit pixels (mean-RGB excess >= :data:`SUNLIT_FRAC` of the
  window's peak excess) whose excess RGB is more than 20° off the window's own colour (its summed excess);
  ``rainbow_truth``: the same on the true domes.
- ``fixed_pattern``: square root of the spatial covariance between the mean T-residual maps of two disjoint halves
  (even and odd domes): a pattern common to every output survives the average, noise does not.
- ``border_rows``: |mean (row0 - row1) of T(H_hat) - that of T(H)|, and the same at the horizon (rows 31, 30), the
  larger; ``seam``: |mean |col0 - col127| - mean |col(j+1) - col(j)|| of T(H_hat): the jump across the seam beside the
  prediction's own jump between neighbouring columns elsewhere (0 when the seam is like any other column pair).

Beside the model, three baselines go through the same figures: ``mean_lighting`` (the per-pixel mean linear dome
of a set of training domes, the same for every input), ``pca61`` (the 61-component PCA of T-space training domes,
16 + 45 numbers like the codes; each dome projected on it) and ``pca16`` (16 components, as many as ``z_sky``: its
``log_mae_sky`` is the linear bound for the sky the decoder draws outside ``M_sun``).

``autoencoders.local`` (:func:`evaluate_local`, a sample dataset with local panoramas): each probe's panorama is
encoded (``E_local`` on ``T`` of the panorama with its local content clipped to ``local_clip``, stage 2's input) and
decoded with the true global codes and sun: ``M_sil = D_sil(z_local)``, ``P_app = R_app(z_local, z_sky, z_sun,
M_cos)``, composed with the decoded dome, its sun weighted by the probe's sun visibility
(:func:`model.lighting.compose.compose_local_sun`). Figures: ``log_mae`` (outside the 3×3 sun window, as the main
evaluation), ``silhouette_iou`` (``M_sil > 0.5`` against ``local_{i}_mask.png``), ``fixed_pattern``, ``border_rows``
and ``seam`` (as above; both edges of a local panorama are poles), each beside ``mean_panorama``, the mean linear
panorama of the evaluated probes.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from model.eval import metrics as M
from model.lighting.sun import sun_mask, sun_radiance
from model.lighting.tonemap import inverse_tonemap, tonemap

__all__ = ["evaluate_local", "load_local_probes", "local_reconstruct", "local_figures", "mean_panorama_figures", "CONDITIONS", "SUNLIT_FRAC", "PCABaseline", "global_figures", "load_domes", "mean_dome", "reconstruct",
           "evaluate_autoencoders", "write_dome_sheet"]

CONDITIONS = ("clear", "partly", "overcast")
"""The generator's sky conditions (``model.synth.sky.CONDITIONS``; the dome shards' ``condition`` indexes it)."""
SUNLIT_FRAC = 0.05
"""A window pixel is sun-lit when its mean-RGB excess over the ring is at least this share of the window's peak."""
RAINBOW_DEG = 20.0
PCA_COMPONENTS = 61
"""``pca61``: as many numbers as ``z_sky`` and ``z_sun`` together (16 + 45)."""
PCA_SKY_COMPONENTS = 16
"""``pca16``: as many numbers as ``z_sky``, the only code SPEC §1 lets draw the dome outside ``M_sun``."""


# ------------------------------------------------------------------------------------------------ data
def load_domes(path: Path, limit: int | None = None) -> dict[str, Tensor]:
    """Domes of a shard directory (``python -m model.synth domes``: ``*.npz``) or of a sample dataset (SPEC §3:
    ``*/sky.exr`` and ``meta.json``), the first ``limit`` in name order.

    Returns ``dome`` (N, 3, 32, 128) float32 linear, ``sun_dir`` (N, 3), ``sunny`` (N,) bool, ``condition`` (N,)
    int64 (index into :data:`CONDITIONS`, -1 unknown).

    Raises:
        FileNotFoundError: no domes there.
    """
    path = Path(path).expanduser()
    shards = sorted(path.glob("*.npz")) if path.is_dir() else []
    out: dict[str, list] = {"dome": [], "sun_dir": [], "sunny": [], "condition": []}
    n = 0
    if shards:
        for f in shards:
            if limit is not None and n >= limit:
                break
            z = np.load(f)
            k = len(z["sunny"]) if limit is None else min(len(z["sunny"]), limit - n)
            out["dome"].append(z["dome"][:k].astype(np.float32))
            out["sun_dir"].append(z["sun_dir"][:k].astype(np.float32))
            out["sunny"].append(z["sunny"][:k].astype(bool))
            cond = z["condition"][:k].astype(np.int64) if "condition" in z.files else np.full(k, -1, np.int64)
            out["condition"].append(cond)
            n += k
    else:
        from model.exr import read_exr
        from model.data.samples import list_samples, read_meta, sun_dir_from_meta

        for d in list_samples(path) if path.is_dir() else []:
            if limit is not None and n >= limit:
                break
            meta = read_meta(d)
            a = read_exr(d / "sky.exr")
            out["dome"].append(np.ascontiguousarray(a.transpose(2, 0, 1))[None].astype(np.float32))
            out["sun_dir"].append(sun_dir_from_meta(meta)[None].astype(np.float32))
            out["sunny"].append(np.array([bool(meta["sunny"])]))
            c = meta.get("condition")
            out["condition"].append(np.array([CONDITIONS.index(c) if c in CONDITIONS else -1], np.int64))
            n += 1
    if not n:
        raise FileNotFoundError(f"{path}: no dome shards (*.npz) and no samples with a sky.exr")
    return {k: torch.from_numpy(np.concatenate(v)) for k, v in out.items()}


# ------------------------------------------------------------------------------------------------ predictors
@torch.no_grad()
def reconstruct(m, H: Tensor, sun_dir: Tensor, sunny: Tensor, sky_clip: float | None = None,
                batch: int = 64, compose: str = "patch") -> Tensor:
    """Encode → decode at the true sun (linear, (N, 3, 32, 128)), composed as stage 1 does (``compose="patch"``:
    ``P_sky (1 - M_sun) + P_sun``, D_sun's patch as decoded) or as the service draws it (``"service"``:
    ``decode_dome``'s ``P_global``, D_sky's whole dome plus the sun's splat). ``m`` is a
    :class:`model.facade.LightingModel`; ``sky_clip`` None = its ``cfg.global_ae.sky_clip``."""
    if compose not in ("patch", "service"):
        raise ValueError(f"compose: 'patch' or 'service', not {compose!r}")
    if sky_clip is None:
        sky_clip = m.cfg.global_ae.sky_clip
    norm = m.cfg.global_ae.sun_solid_angle_norm
    dev = next(m.sky_decoder.parameters()).device
    nets = (m.sky_encoder, m.sun_encoder, m.sky_decoder, m.sun_decoder)
    modes = [n.training for n in nets]
    for n in nets:
        n.eval()
    out = []
    try:
        for i in range(0, len(H), batch):
            h, d, s = H[i:i + batch].to(dev).float(), sun_dir[i:i + batch].to(dev), sunny[i:i + batch].to(dev)
            z_sky, z_sun = m.sky_encoder(tonemap(h.clamp_max(sky_clip))), m.sun_encoder(tonemap(h))
            if compose == "service":
                out.append(m.decode_dome(z_sky, z_sun, d, s).P_global.float().cpu())
                continue
            Ms = sun_mask(d, present=s)
            P_sky = inverse_tonemap(m.sky_decoder(z_sky, d, s).float())
            P_sun = sun_radiance(m.sun_decoder(z_sun, Ms), d, norm)
            out.append((P_sky * (1 - Ms) + P_sun).cpu())
    finally:
        for n, t in zip(nets, modes):
            n.train(t)
    return torch.cat(out)


def mean_dome(H: Tensor) -> Tensor:
    """The mean-lighting baseline's dome: the per-pixel mean of linear domes (N, 3, 32, 128) -> (3, 32, 128)."""
    return H.double().mean(0).float()


class PCABaseline:
    """The ``k``-component PCA of T-space domes: fit on training domes, each dome projected on it."""

    def __init__(self, H_train: Tensor, k: int = PCA_COMPONENTS) -> None:
        X = tonemap(H_train.float()).flatten(1).double()
        if X.shape[0] <= k:
            raise ValueError(f"PCA with {k} components needs more than {k} training domes, got {X.shape[0]}")
        self.k = k
        self.mean = X.mean(0)
        X = X - self.mean
        evals, U = torch.linalg.eigh(X @ X.T)  # the N x N Gram matrix: N domes << 12,288 values per dome
        top = evals.argsort(descending=True)[:k]
        V = U[:, top].T @ X  # (k, D), rows along the principal directions
        self.basis = V / V.norm(dim=1, keepdim=True).clamp_min(1e-12)

    def __call__(self, H: Tensor) -> Tensor:
        X = tonemap(H.float()).flatten(1).double() - self.mean
        T = (X @ self.basis.T @ self.basis + self.mean).float().view_as(H)
        return inverse_tonemap(T)


# ------------------------------------------------------------------------------------------------ figures
def _angle_deg(a: Tensor, b: Tensor, dim: int) -> Tensor:
    a, b = a.double(), b.double()
    cos = (a * b).sum(dim) / (a.norm(dim=dim) * b.norm(dim=dim)).clamp_min(1e-12)
    return torch.rad2deg(torch.arccos(cos.clamp(-1.0, 1.0))).float()


def _rainbow(P: Tensor, sun_dir: Tensor) -> Tensor:
    """Per dome, the share of sun-lit pixels of the 9×9 window more than 20° off the window's colour (B,)."""
    B, _, Hh, W = P.shape
    dr, dc = M._window_offsets(sun_dir, Hh)
    cheb = torch.maximum(dr.abs().expand(B, Hh, W), dc.abs().expand(B, Hh, W))
    r = M.ENERGY_RADIUS
    win, ring = (cheb <= r)[:, None], (cheb == r + 1)[:, None]
    Pd = P.double()
    bg = torch.nan_to_num(torch.where(ring, Pd, torch.full_like(Pd, float("nan"))).flatten(2).nanmedian(2).values)
    x = (Pd - bg[:, :, None, None]).clamp_min(0.0) * win  # (B, 3, H, W)
    colour = x.sum((-2, -1))  # (B, 3)
    lum = x.mean(1)  # (B, H, W)
    peak = lum.flatten(1).amax(1)
    lit = (lum >= SUNLIT_FRAC * peak[:, None, None]) & (lum > 0) & win[:, 0]
    ang = _angle_deg(x, colour[:, :, None, None].expand_as(x), 1)  # (B, H, W)
    off = (ang > RAINBOW_DEG) & lit
    n = lit.flatten(1).sum(1)
    return torch.where(n > 0, off.flatten(1).sum(1).double() / n.clamp_min(1), torch.ones_like(peak)).float()


def _fixed_pattern(res: Tensor) -> float:
    """sqrt(max(0, spatial covariance of the mean residual maps of the even and the odd items))."""
    if len(res) < 4:
        return float("nan")
    a, b = res[0::2].double().mean(0), res[1::2].double().mean(0)
    a = a - a.mean((-2, -1), keepdim=True)
    b = b - b.mean((-2, -1), keepdim=True)
    return math.sqrt(max(0.0, float((a * b).mean())))


def global_figures(H_hat: Tensor, H: Tensor, sun_dir: Tensor, sunny: Tensor) -> dict:
    """The figures of the module docstring for one set of domes (no split by condition)."""
    T_hat, T = tonemap(H_hat.float()), tonemap(H.float())
    res = T_hat - T
    f: dict = {"n": int(len(H)), "n_sunny": int(sunny.sum())}
    f["log_mae"] = float(res.abs().flatten(1).mean(1).mean())
    outside = 1.0 - sun_mask(sun_dir, present=sunny.bool())  # (B, 1, 32, 128): what D_sky alone draws
    f["log_mae_sky"] = float(((res.abs() * outside).sum((1, 2, 3)) / (3.0 * outside.sum((1, 2, 3)))).mean())
    ang = _angle_deg(H_hat.clamp_min(0) + 1e-9, H.clamp_min(0) + 1e-9, 1).flatten(1)
    f["colour_angle_deg"] = float(ang.median(1).values.median())
    s = sunny.bool()
    if s.any():
        E_hat = M.sun_energy(H_hat[s], sun_dir[s])
        E = M.sun_energy(H[s], sun_dir[s])
        f["sun_colour_deg"] = float(_angle_deg(E_hat + 1e-12, E + 1e-12, 1).median())
        lr = M.sun_energy_log_ratio(E_hat, E)
        f["sun_log_ratio"] = float(lr.abs().median())
        f["sun_drawn"] = float((lr > math.log(0.5)).float().mean())
        f["rainbow"] = float(_rainbow(H_hat[s], sun_dir[s]).mean())
        f["rainbow_truth"] = float(_rainbow(H[s], sun_dir[s]).mean())
    else:
        f.update(sun_colour_deg=None, sun_log_ratio=None, sun_drawn=None, rainbow=None, rainbow_truth=None)
    f["fixed_pattern"] = _fixed_pattern(res)
    f.update(_borders(T_hat, T))
    return f


def _borders(T_hat: Tensor, T: Tensor) -> dict:
    """``border_rows`` and ``seam`` of tone-mapped predictions ``T_hat`` against the truth ``T`` (module docstring)."""
    top = ((T_hat[..., 0, :] - T_hat[..., 1, :]).mean() - (T[..., 0, :] - T[..., 1, :]).mean()).abs()
    bottom = ((T_hat[..., -1, :] - T_hat[..., -2, :]).mean() - (T[..., -1, :] - T[..., -2, :]).mean()).abs()
    jump = (T_hat[..., 1:] - T_hat[..., :-1]).abs().mean()
    return {"border_rows": float(torch.maximum(top, bottom)),
            "seam": float(((T_hat[..., 0] - T_hat[..., -1]).abs().mean() - jump).abs())}


def by_condition(H_hat: Tensor, H: Tensor, sun_dir: Tensor, sunny: Tensor, condition: Tensor) -> dict:
    """:func:`global_figures` over all domes ("all") and per condition present."""
    out = {"all": global_figures(H_hat, H, sun_dir, sunny)}
    for i, name in enumerate(CONDITIONS):
        sel = condition == i
        if sel.any():
            out[name] = global_figures(H_hat[sel], H[sel], sun_dir[sel], sunny[sel])
    return out


def evaluate_autoencoders(model, data: Path, baseline_domes: Path | None = None, limit: int | None = None,
                          baseline_limit: int = 4000, sky_clip: float | None = None) -> dict:
    """``autoencoders.global`` for the domes of ``data`` (see :func:`load_domes`), beside the baselines fitted on
    ``baseline_domes`` (None: fitted on the evaluated domes themselves, flagged in ``baselines_fit_on``)."""
    d = load_domes(data, limit)
    if sky_clip is None:
        sky_clip = model.cfg.global_ae.sky_clip
    H, sd, sunny, cond = d["dome"].clamp_min(0), d["sun_dir"], d["sunny"], d["condition"]
    H_hat = reconstruct(model, H, sd, sunny, sky_clip, compose="service")
    res = {"model": by_condition(H_hat, H, sd, sunny, cond),
           "model_patch": by_condition(reconstruct(model, H, sd, sunny, sky_clip, compose="patch"), H, sd, sunny, cond)}
    fit_on = "the evaluated domes (no --baseline-domes)"
    train = H
    if baseline_domes is not None:
        train = load_domes(baseline_domes, baseline_limit)["dome"].clamp_min(0)
        fit_on = f"{baseline_domes} (first {len(train)} domes)"
    res["mean_lighting"] = by_condition(mean_dome(train).expand_as(H), H, sd, sunny, cond)
    for k in (PCA_SKY_COMPONENTS, PCA_COMPONENTS):
        if len(train) > k:
            res[f"pca{k}"] = by_condition(PCABaseline(train, k)(H), H, sd, sunny, cond)
    return {"global": res, "data": str(data), "n": int(len(H)), "sky_clip": sky_clip, "baselines_fit_on": fit_on,
            "composition": {"model": "decode_dome at the true sun: P_sky + the sun's splat (the service's)",
                            "model_patch": "P_sky (1 - M_sun) + P_sun at the true sun (stage 1's)"},
            "_pred": H_hat, "_domes": d}


def write_dome_sheet(path: Path, H: Tensor, H_hat: Tensor, rows: int = 12) -> None:
    """A PNG contact sheet: truth | reconstruction, one dome (or local panorama) per row, rows spread evenly over
    the set (display tone map of both)."""
    from PIL import Image

    from model.lighting.tonemap import display_tonemap

    n = min(rows, len(H))
    idx = np.linspace(0, len(H) - 1, n).round().astype(int).tolist() if n else []
    h = H.shape[-2]
    pairs = [torch.cat([display_tonemap(H[i]), torch.ones(3, h, 4), display_tonemap(H_hat[i])], -1) for i in idx]
    img = torch.cat([torch.cat([p, torch.ones(3, 4, p.shape[-1])], -2) for p in pairs], -2)
    a = (img.clamp(0, 1) * 255).round().byte().permute(1, 2, 0).numpy()
    Image.fromarray(a).resize((a.shape[1] * 2, a.shape[0] * 2), Image.NEAREST).save(path)


def format_autoencoders(res: dict) -> str:
    """A table of the main figures: one row per predictor and condition."""
    keys = ("log_mae", "log_mae_sky", "colour_angle_deg", "sun_colour_deg", "rainbow", "fixed_pattern", "border_rows", "seam")
    lines = [f"{'predictor':14s} {'condition':9s} {'n':>5s} " + " ".join(f"{k[:12]:>12s}" for k in keys)]
    for pred, by in res["global"].items():
        for cond, f in by.items():
            vals = " ".join(f"{f[k]:12.4f}" if isinstance(f.get(k), float) and math.isfinite(f[k]) else f"{'-':>12s}"
                            for k in keys)
            lines.append(f"{pred:14s} {cond:9s} {f['n']:5d} {vals}")
    return "\n".join(lines)


def dumps(res: dict) -> str:
    return json.dumps({k: v for k, v in res.items() if not k.startswith("_")}, indent=2)


def load_local_probes(data: Path, limit: int | None = None, max_probes: int | None = None) -> dict:
    """The probes of a sample dataset (SPEC §3) for :func:`local_figures`, read once: the first ``limit`` sample
    directories in name order, of those with local panoramas and their ``local_{i}_mask.png`` every probe, cut to the
    first ``max_probes`` (in sample, then probe order).

    Returns ``local`` (N, 3, 64, 128) linear (clamped at 0), ``mask`` (N, 1, 64, 128) float 0/1, ``sample`` (N,)
    index of each probe's sample in the per-sample ``sky`` (K, 3, 32, 128) linear, ``sun_dir`` (K, 3) and
    ``sunny`` (K,) bool; ``weight`` (N,): the probe's sun weight (``pixel_sun_visible`` of a sunny sample);
    ``names`` (K,), ``scene_ids`` (K,) (None where unknown) and ``n_dirs``, the sample directories read.

    Raises:
        FileNotFoundError: no sample directories, or none with local panoramas and masks.
    """
    from model.data.samples import list_samples, read_meta
    from model.eval.run import load_sample

    dirs = list_samples(Path(data).expanduser())[:limit]
    if not dirs:
        raise FileNotFoundError(f"{data}: no samples (directories with a meta.json)")
    out: dict[str, list] = {k: [] for k in ("local", "mask", "sample", "weight", "sky", "sun_dir", "sunny", "names",
                                            "scene_ids")}
    n, read = 0, 0
    for d in dirs:
        if max_probes is not None and n >= max_probes:
            break
        read += 1
        s = load_sample(d)
        k = s["local"].shape[0] if max_probes is None else min(s["local"].shape[0], max_probes - n)
        if k == 0 or s["masks"] is None:
            continue
        out["local"].append(s["local"][:k].clamp_min(0))
        out["mask"].append(s["masks"][:k, None].float())
        out["sample"].append(torch.full((k,), len(out["sky"]), dtype=torch.long))
        out["weight"].append(s["pixel_vis"][:k].float() * float(s["sunny"]))
        out["sky"].append(s["sky"][None].clamp_min(0))
        out["sun_dir"].append(s["sun_dir"][None].float())
        out["sunny"].append(torch.tensor([s["sunny"]]))
        out["names"].append(d.name)
        sid = read_meta(d).get("scene_id")
        out["scene_ids"].append(int(sid) if sid is not None else None)
        n += k
    if not n:
        raise FileNotFoundError(f"{data}: no sample with local panoramas and their local_{{i}}_mask.png")
    res = {k: torch.cat(v) for k, v in out.items() if k not in ("names", "scene_ids")}
    return {**res, "names": out["names"], "scene_ids": out["scene_ids"], "n_dirs": read}


@torch.no_grad()
def local_reconstruct(model, probes: dict, sky_clip: float | None = None, local_clip: float | None = None,
                      batch: int = 64) -> tuple[Tensor, Tensor]:
    """Encode → decode every probe of ``probes`` (:func:`load_local_probes`), ``batch`` probes per forward pass, in
    eval mode (each network's mode restored): ``M_sil = D_sil(z_local)``, ``P_app = R_app(z_local, z_sky, z_sun,
    M_cos)`` from the true dome's codes and the true sun, composed with the dome the service decodes at the true sun
    (:meth:`model.facade.LightingModel.decode_dome`: D_sky's dome and the sun's splat) by
    :func:`model.lighting.compose.compose_local_sun`, the sun weighted by the probe's ``weight``.

    Returns (P_hat (N, 3, 64, 128) linear, M_sil (N, 1, 64, 128)), on the CPU."""
    from model.lighting.compose import compose_local_sun
    from model.lighting.sun import cos_mask
    from model.lighting.tonemap import clip_local

    sky_clip = sky_clip or model.cfg.global_ae.sky_clip
    local_clip = local_clip or model.cfg.local_ae.local_clip
    dev = next(model.local_encoder.parameters()).device
    nets = [model.sky_encoder, model.sun_encoder, model.local_encoder, model.sky_decoder, model.sun_decoder,
            model.silhouette_decoder, model.appearance_renderer]
    modes = [n.training for n in nets]
    for n in nets:
        n.eval()
    z_sky, z_sun, P_sky, P_sun = [], [], [], []
    preds, sils = [], []
    try:
        for i in range(0, len(probes["sky"]), batch):  # the samples' domes: codes and the decoded dome
            G = probes["sky"][i:i + batch].to(dev)
            sd, sunny = probes["sun_dir"][i:i + batch].to(dev), probes["sunny"][i:i + batch].to(dev)
            zs, zu = model.sky_encoder(tonemap(G.clamp_max(sky_clip))), model.sun_encoder(tonemap(G))
            z_sky.append(zs)
            z_sun.append(zu)
            dome = model.decode_dome(zs, zu, sd, sunny)
            P_sky.append(dome.P_sky.float())
            P_sun.append(dome.P_sun.float())
        z_sky, z_sun, P_sky, P_sun = (torch.cat(t) for t in (z_sky, z_sun, P_sky, P_sun))
        for i in range(0, len(probes["local"]), batch):
            j = probes["sample"][i:i + batch].to(dev)
            L, S = probes["local"][i:i + batch].to(dev), probes["mask"][i:i + batch].to(dev)
            z_l = model.local_encoder(tonemap(clip_local(L, S, local_clip)))
            M_sil = model.silhouette_decoder(z_l)
            Mc = cos_mask(probes["sun_dir"][j.cpu()].to(dev), present=probes["sunny"][j.cpu()].to(dev))
            P_app = inverse_tonemap(model.appearance_renderer(z_l, z_sky[j], z_sun[j], Mc).float())
            preds.append(compose_local_sun(P_sky[j], P_sun[j], P_app, M_sil,
                                           probes["weight"][i:i + batch].to(dev)).cpu())
            sils.append(M_sil.float().cpu())
    finally:
        for net, t in zip(nets, modes):
            net.train(t)
    return torch.cat(preds), torch.cat(sils)


def _local_scores(P_hat: Tensor, probes: dict) -> dict:
    """``log_mae`` (outside the 3×3 sun window), ``fixed_pattern``, ``border_rows``, ``seam`` and ``n`` of panoramas
    ``P_hat`` of the probes."""
    L = probes["local"]
    j = probes["sample"]
    ex = M.sun_window_mask(probes["sun_dir"][j], probes["sunny"][j], 64)
    mae, _ = M.log_pano_errors(P_hat, L, ex)
    T_hat, T = tonemap(P_hat), tonemap(L)
    return {"log_mae": float(mae.mean()), "fixed_pattern": _fixed_pattern(T_hat - T), **_borders(T_hat, T),
            "n": int(len(L))}


def local_figures(model, probes: dict, sky_clip: float | None = None, local_clip: float | None = None,
                  batch: int = 64) -> dict:
    """The model's ``autoencoders.local`` figures on preloaded ``probes`` (:func:`load_local_probes`): those of
    :func:`_local_scores` and ``silhouette_iou`` (mean over probes of the IoU of ``M_sil > 0.5`` with the mask) of
    :func:`local_reconstruct`'s panoramas."""
    return _local_eval(model, probes, sky_clip, local_clip, batch)[0]


def _local_eval(model, probes: dict, sky_clip, local_clip, batch) -> tuple[dict, Tensor]:
    """:func:`local_figures` and the reconstructed panoramas they score."""
    P_hat, M_sil = local_reconstruct(model, probes, sky_clip, local_clip, batch)
    return {**_local_scores(P_hat, probes),
            "silhouette_iou": float(M.mask_iou(M_sil[:, 0], probes["mask"][:, 0]).mean())}, P_hat


def mean_panorama_figures(probes: dict) -> dict:
    """The ``mean_panorama`` baseline's figures: the mean linear panorama of the probes, the same for each."""
    L = probes["local"]
    return _local_scores(L.double().mean(0, keepdim=True).float().expand_as(L), probes)


def evaluate_local(model, data: Path, limit: int | None = None, sky_clip: float | None = None,
                   local_clip: float | None = None, batch: int = 64) -> dict:
    """``autoencoders.local`` for the probes of a sample dataset (SPEC §3), see the module docstring: the first
    ``limit`` samples read by :func:`load_local_probes`, scored by :func:`local_figures` beside
    :func:`mean_panorama_figures`."""
    probes = load_local_probes(data, limit)
    local_clip = local_clip or model.cfg.local_ae.local_clip
    model_f, P_hat = _local_eval(model, probes, sky_clip, local_clip, batch)
    base = mean_panorama_figures(probes)
    model_f["log_mae_ratio_to_mean_panorama"] = model_f["log_mae"] / max(base["log_mae"], 1e-12)
    return {"model": model_f, "mean_panorama": base, "data": str(data), "n_samples": probes["n_dirs"],
            "local_clip": local_clip, "composition": "compose_local_sun with the decoded dome at the true sun, "
            "the sun weighted by pixel_sun_visible", "_pred": P_hat, "_truth": probes["local"]}
