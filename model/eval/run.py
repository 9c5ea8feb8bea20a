"""``python -m model.eval``: the evaluation protocol of SPEC §4 in one command, written as JSON.

Reads any directory in the sample layout of SPEC §3, needing only the required files (``image.png``, ``meta.json``
with ``sunny``, ``sun``, ``pixels``, ``pixel_sun_visible``; ``sky.exr``; ``local_{i}.exr``); ``visibility.png`` and
``local_{i}_mask.png`` add the visibility-map and silhouette scores where present. Runs the model (and, with
``--camera-shift``, the model again on photos passed through :func:`model.data.augment.camera_shift` with a fixed
seed per sample) and the mean-lighting baseline through the same metrics (:mod:`model.eval.metrics`), prints a
table and writes the JSON. This module alone writes that JSON (STYLE §9).

Example:
    python -m model.eval --data ~/.cache/urbanlight/data/heldout --weights model/weights/urbanlight-small.pt \\
        --baseline-data ~/.cache/urbanlight/data/train --camera-shift --contact-sheet sheet.png
    python -m model.eval --data DIR --weights random:tiny --limit 8      # a random model, to test the command
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch import Tensor

from model.eval import metrics as M
from model.eval.baselines import MeanLighting, load_mean_lighting
from model.eval.sheet import write_contact_sheet
from model.exr import read_exr, read_mask_png
from model.facade import LightingModel
from model.imaging import NET_H, NET_W, load_image_tensor
from model.provenance import scene_ranges, training_overlap
from model.splits import HELDOUT_SCENES
from model.data.augment import camera_shift, unseen_camera
from model.data.samples import list_samples, read_meta, sun_dir_from_meta
from model.data.paths import data_dir, home

__all__ = [
    "CAMERA_SHIFT_SEED",
    "EVAL_FORMAT",
    "camera_shifted",
    "Scorer",
    "build_parser",
    "collate",
    "evaluate",
    "format_table",
    "load_sample",
    "main",
    "predict_model",
    "resolve_model",
]

EVAL_FORMAT = "urbanlight-eval"
EVAL_FORMAT_VERSION = 1
CAMERA_SHIFT_SEED = 20_240_601
"""Sample k of a dataset is perturbed with ``torch.Generator().manual_seed(CAMERA_SHIFT_SEED + k)``."""


UNSEEN_CAMERA_SEED = 20_261_219
"""Sample k of a dataset is perturbed by ``unseen_camera`` with ``torch.Generator().manual_seed(UNSEEN_CAMERA_SEED + k)``."""


def _per_sample(perturb, image: Tensor, seed: int) -> Tensor:
    """``perturb(photo, generator)`` on each photo of a batch, photo i with ``manual_seed(seed + i)``."""
    return torch.cat([perturb(image[i:i + 1], torch.Generator().manual_seed(seed + i)) for i in range(image.shape[0])])


def unseen_camera_photos(image: Tensor, start: int) -> Tensor:
    """Photos (B, 3, H, W) of samples ``start`` .. ``start + B - 1`` through a camera pipeline training never uses
    (:func:`model.data.augment.unseen_camera`: another tone curve, sensor noise, JPEG 30-70), fixed seeds."""
    return _per_sample(unseen_camera, image, UNSEEN_CAMERA_SEED + start)


def invariance(metrics: dict, key: str) -> dict:
    """How far the sun's figures move between the clean photos (``metrics["model"]``) and a perturbed run
    (``metrics[key]``): change in mean / median E_ang and in no-sun accuracy and recall (perturbed − clean)."""
    a, b = metrics["model"], metrics[key]
    out = {}
    for k in ("mean", "median"):
        out[f"E_ang_{k}_change"] = b["sun_direction"]["E_ang"][k] - a["sun_direction"]["E_ang"][k]
    for k, name in (("accuracy", "no_sun_accuracy_change"), ("no_sun_recall", "no_sun_recall_change")):
        x, y = a["no_sun"].get(k), b["no_sun"].get(k)
        out[name] = None if x is None or y is None else y - x
    return out


def camera_shifted(image: Tensor, start: int) -> Tensor:
    """Photos (B, 3, H, W) of samples ``start`` .. ``start + B - 1`` through the evaluation's fixed camera shift."""
    return _per_sample(camera_shift, image, CAMERA_SHIFT_SEED + start)
_VIS_CODE = {"lit": M.LIT, "shadowed": M.SHADOWED, "uncertain": M.UNCERTAIN}


# ---------------------------------------------------------------------------------------------- data
def _read_pano(path: Path, height: int) -> Tensor:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: required file missing (SPEC §3)")
    a = read_exr(path)
    if a.shape != (height, 128, 3):
        raise ValueError(f"{path}: expected a {128}x{height} RGB panorama, got shape {a.shape}")
    return torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1).float()


def load_sample(d: Path) -> dict:
    """One sample's evaluation inputs and ground truth (channels first; pixels mapped to the 320x240 grid)."""
    d = Path(d)
    meta = read_meta(d)
    for key in ("sunny", "pixels"):
        if key not in meta:
            raise ValueError(f"{d / 'meta.json'}: required key {key!r} missing (SPEC §3)")
    img_path = d / "image.png"
    if not img_path.is_file():
        raise FileNotFoundError(f"{img_path}: required file missing (SPEC §3)")
    with Image.open(img_path) as im:
        W, H = im.size
    image = load_image_tensor(img_path)
    px = torch.tensor(meta["pixels"], dtype=torch.float32).reshape(-1, 2)
    xy_net = torch.stack([(px[:, 0] + 0.5) * NET_W / W - 0.5, (px[:, 1] + 0.5) * NET_H / H - 0.5], dim=1)
    N = px.shape[0]
    vis = meta.get("pixel_sun_visible")
    if vis is None or len(vis) < N:
        raise ValueError(f"{d / 'meta.json'}: 'pixel_sun_visible' must have one entry per pixel ({N})")
    sunny = bool(meta["sunny"]) and bool(meta.get("sun"))
    masks = [d / f"local_{i}_mask.png" for i in range(N)]
    vis_png = d / "visibility.png"
    vis_map = None
    if vis_png.is_file():  # optional; another renderer's map may have the photo's size
        with Image.open(vis_png) as im:
            im = im.convert("L")
            if im.size != (NET_W, NET_H):
                im = im.resize((NET_W, NET_H), Image.NEAREST)
            vis_map = torch.from_numpy((np.asarray(im) > 127).astype(np.float32))
    sil = None
    if N and all(p.is_file() for p in masks):
        sil = torch.stack([torch.from_numpy(read_mask_png(p)) for p in masks])
        if sil.shape[1:] != (64, 128):
            sil = None
    return {
        "name": d.name, "image": image, "xy_net": xy_net, "pixel_vis": torch.tensor([bool(v) for v in vis[:N]]),
        "sky": _read_pano(d / "sky.exr", 32), "local": torch.stack([_read_pano(d / f"local_{i}.exr", 64)
                                                                    for i in range(N)]) if N else
        torch.zeros(0, 3, 64, 128),
        "sunny": sunny, "sun_dir": torch.from_numpy(sun_dir_from_meta(meta)),
        "masks": sil, "vis": vis_map,
        "seed": meta.get("seed"), "scene_id": meta.get("scene_id"),
    }


def collate(samples: list[dict]) -> dict:
    """Stack samples; probe lists are padded to the longest by repeating a sample's last probe (``valid`` marks
    the real ones)."""
    B = len(samples)
    Nmax = max(s["xy_net"].shape[0] for s in samples)
    xy = torch.zeros(B, Nmax, 2)
    local = torch.zeros(B, Nmax, 3, 64, 128)
    pv = torch.zeros(B, Nmax, dtype=torch.bool)
    valid = torch.zeros(B, Nmax, dtype=torch.bool)
    for b, s in enumerate(samples):
        n = s["xy_net"].shape[0]
        if n:
            idx = torch.arange(Nmax).clamp_max(n - 1)
            xy[b], local[b], pv[b] = s["xy_net"][idx], s["local"][idx], s["pixel_vis"][idx]
            valid[b, :n] = True
        else:
            xy[b] = torch.tensor([NET_W / 2, NET_H / 2])
    return {"image": torch.stack([s["image"] for s in samples]), "xy_net": xy, "local": local, "pixel_vis": pv,
            "valid": valid, "sky": torch.stack([s["sky"] for s in samples]),
            "sunny": torch.tensor([s["sunny"] for s in samples]), "sun_dir": torch.stack([s["sun_dir"] for s in samples]),
            "masks": [s["masks"] for s in samples], "vis": [s["vis"] for s in samples],
            "names": [s["name"] for s in samples]}


# ---------------------------------------------------------------------------------------------- predictors
def predict_model(m: LightingModel, image: Tensor, xy_net: Tensor) -> dict[str, Tensor]:
    """The model's predictions on CPU: dome (B,3,32,128), sun_dir (B,3), has_sun (B,), P_local (B,N,3,64,128),
    vis_class (B,N) codes of :mod:`model.eval.metrics`, M_vis (B,1,240,320), M_sil (B,N,1,64,128)."""
    B, N = xy_net.shape[:2]
    out = m.estimate(image.to(m.device), xy_net.to(m.device) if N else None)
    g = out["global"]
    res = {"dome": out["dome"].P_global.float().cpu(), "sun_dir": g.sun_dir.float().cpu(), "has_sun": g.has_sun.cpu()}
    if N == 0:
        return res | {"P_local": torch.zeros(B, 0, 3, 64, 128), "vis_class": torch.zeros(B, 0, dtype=torch.long),
                      "vis_soft": torch.zeros(B, 0),
                      "M_vis": m.visibility(out["features"]).float().cpu(), "M_sil": torch.zeros(B, 0, 1, 64, 128)}
    codes = torch.tensor([[_VIS_CODE[c] for c in row] for row in out["local"].visibility_class], dtype=torch.long)
    return res | {"P_local": out["P_local"].float().cpu(), "vis_class": codes.reshape(B, N),
                  "vis_soft": out["local"].sun_visibility.float().cpu().reshape(B, N),
                  "M_vis": out["features"].M_vis.float().cpu(), "M_sil": out["M_sil"].float().cpu()}


class Scorer:
    """Accumulates per-image and per-probe metric values of one predictor; :meth:`result` summarises them."""

    def __init__(self) -> None:
        self.v: dict[str, list[Tensor]] = {}
        self.n_sun_missed = 0

    def _add(self, key: str, x: Tensor) -> None:
        self.v.setdefault(key, []).append(x.detach().float().flatten().cpu())

    def _cat(self, key: str) -> Tensor:
        return torch.cat(self.v[key]) if key in self.v else torch.zeros(0)

    def add(self, pred: dict[str, Tensor], batch: dict) -> None:
        sunny, d_gt = batch["sunny"], batch["sun_dir"]
        has, d_pred = pred["has_sun"].bool(), pred["sun_dir"]
        B, N = batch["valid"].shape
        if sunny.any():
            for k, e in M.sun_direction_errors(d_pred[sunny], d_gt[sunny]).items():
                self._add(k, e)
        self._add("pred_has_sun", has.float())
        self._add("gt_has_sun", sunny.float())
        # sky dome
        ex = M.sun_window_mask(d_gt, sunny, 32) | M.sun_window_mask(d_pred, has, 32)
        self._pano("dome", pred["dome"], batch["sky"], ex)
        both = sunny & has
        E_p = M.sun_energy(pred["dome"], d_pred, has)
        E_g = M.sun_energy(batch["sky"], d_gt, sunny)
        if both.any():
            self._add("energy_log_ratio", M.sun_energy_log_ratio(E_p[both], E_g[both]))
        self.n_sun_missed += int((sunny & ~has).sum())
        # local panoramas at the probes
        valid = batch["valid"]
        if valid.any():
            rep = lambda t: t[:, None].expand(B, N, *t.shape[1:])[valid]
            Pp, Pg = pred["P_local"][valid], batch["local"][valid]
            ex = M.sun_window_mask(rep(d_gt), rep(sunny), 64) | M.sun_window_mask(rep(d_pred), rep(has), 64)
            self._pano("local", Pp, Pg, ex)
            for kind, (mae, rmse) in M.relight_errors(Pp, Pg, R_gt=batch.get("relight_gt")).items():
                self._add(f"relight_{kind}_mae", mae)
                self._add(f"relight_{kind}_rmse", rmse)
            self._add("vis_class", pred["vis_class"][valid].float())
            if "vis_soft" in pred:
                self._add("vis_soft", pred["vis_soft"][valid].float())
            self._add("vis_gt", batch["pixel_vis"][valid].float())
        # optional ground truth: visibility map and silhouettes
        for b in range(B):
            if "M_vis" in pred and batch["vis"][b] is not None:
                self._add("vismap_acc", M.mask_accuracy(pred["M_vis"][b:b + 1, 0], batch["vis"][b][None]))
                self._add("vismap_iou", M.mask_iou(pred["M_vis"][b:b + 1, 0], batch["vis"][b][None]))
            if "M_sil" in pred and batch["masks"][b] is not None:
                n = int(valid[b].sum())
                self._add("sil_iou", M.mask_iou(pred["M_sil"][b, :n, 0], batch["masks"][b][:n]))

    def _pano(self, name: str, P_pred: Tensor, P_gt: Tensor, exclude: Tensor) -> None:
        for tag, (mae, rmse) in (("linear", M.pano_errors(P_pred, P_gt)),
                                 ("linear_without_sun", M.pano_errors(P_pred, P_gt, exclude)),
                                 ("log", M.log_pano_errors(P_pred, P_gt))):
            self._add(f"{name}_{tag}_mae", mae)
            self._add(f"{name}_{tag}_rmse", rmse)

    def result(self) -> dict:
        S = M.summarize
        mean = lambda k: S(self._cat(k))["mean"]
        out: dict = {}
        out["sun_direction"] = {k: S(self._cat(k), absolute=True) for k in ("E_ang", "E_az", "E_el")}
        out["sun_direction"]["E_az_bias"] = mean("E_az")
        out["sun_direction"]["E_el_bias"] = mean("E_el")
        out["no_sun"] = M.no_sun_accuracy(self._cat("pred_has_sun") > 0.5, self._cat("gt_has_sun") > 0.5)
        for name in ("dome", "local"):
            out[name] = {tag: {"mae": mean(f"{name}_{tag}_mae"), "rmse": mean(f"{name}_{tag}_rmse")}
                         for tag in ("linear", "linear_without_sun", "log")}
            out[name]["n"] = int(self._cat(f"{name}_linear_mae").numel())
        lr = self._cat("energy_log_ratio")
        out["sun_energy"] = {"log_ratio": S(lr), "abs_log_ratio": S(lr, absolute=True), "n_sun_missed": self.n_sun_missed}
        out["probe_visibility"] = M.visibility_accuracy(self._cat("vis_class").long(), self._cat("vis_gt") > 0.5,
                                                        self._cat("vis_soft") if "vis_soft" in self.v else None)
        out["relighting"] = {kind: {"mae": mean(f"relight_{kind}_mae"), "rmse": mean(f"relight_{kind}_rmse")}
                             for kind in ("diffuse", "glossy")}
        out["relighting"]["n"] = int(self._cat("relight_diffuse_mae").numel())
        out["visibility_map"] = ({"accuracy": mean("vismap_acc"), "iou_lit": mean("vismap_iou"),
                                  "n": int(self._cat("vismap_acc").numel())} if "vismap_acc" in self.v else None)
        out["silhouette"] = ({"iou": mean("sil_iou"), "n": int(self._cat("sil_iou").numel())}
                             if "sil_iou" in self.v else None)
        return out


# ---------------------------------------------------------------------------------------------- the command
def resolve_model(spec: str | None, device: str = "cpu") -> LightingModel:
    """``None``/"default" = the shipped weights; ``random:PRESET[:SEED]`` = random weights; else a checkpoint path."""
    if spec and spec.startswith("random:"):
        parts = spec.split(":")
        m = LightingModel.build(parts[1] or "tiny", seed=int(parts[2]) if len(parts) > 2 else 0)
        return m.to(device)
    return LightingModel.load(None if spec in (None, "default") else spec, device=device)


def _targets(res: dict) -> dict:
    """The accuracy targets of issue 4 (held-out seeds) checked on this run's numbers."""
    mo, ba = res["metrics"]["model"], res["metrics"].get("baseline")
    t = {
        "sun_E_ang_mean_le_20deg": (mo["sun_direction"]["E_ang"]["mean"], 20.0),
        "no_sun_accuracy_ge_0.9": (mo["no_sun"]["accuracy"], 0.9),
        "median_abs_sun_energy_log_ratio_le_0.3": (mo["sun_energy"]["abs_log_ratio"]["median"], 0.3),
        "probe_lit_shadow_accuracy_ge_0.85": (mo["probe_visibility"]["accuracy"], 0.85),
    }
    if ba:
        t["local_log_mae_le_0.7x_baseline"] = (mo["local"]["log"]["mae"], 0.7 * ba["local"]["log"]["mae"])
        t["diffuse_relight_rmse_le_0.7x_baseline"] = (mo["relighting"]["diffuse"]["rmse"],
                                                      0.7 * ba["relighting"]["diffuse"]["rmse"])
    out = {}
    for k, (v, thr) in t.items():
        ge = "_ge_" in k
        ok = None if not (isinstance(v, float) and math.isfinite(v)) else (v >= thr if ge else v <= thr)
        out[k] = {"value": v, "threshold": thr, "passed": ok}
    return out


def evaluate(data: Path, model: LightingModel, baseline: MeanLighting | None = None, shift: bool = False,
             limit: int | None = None, batch_size: int = 8, sheet_rows: int = 0, progress: bool = True,
             unseen: bool = False) -> dict:
    """Run the protocol; returns the result dict (``metrics`` per predictor) and, under ``_sheet``, contact-sheet
    rows (removed by :func:`main` before the JSON is written)."""
    data = Path(data)
    dirs = list_samples(data)
    if limit:
        dirs = dirs[:limit]
    if not dirs:
        raise FileNotFoundError(f"{data}: no samples (directories with a meta.json) to evaluate")
    n = len(dirs)
    sheet_idx = set(np.linspace(0, n - 1, min(sheet_rows, n)).round().astype(int).tolist()) if sheet_rows else set()
    scorers = {"model": Scorer()}
    if shift:
        scorers["model_camera_shift"] = Scorer()
    if unseen:
        scorers["model_unseen_camera"] = Scorer()
    if baseline is not None:
        scorers["baseline"] = Scorer()
    seeds, scenes, n_probes, n_sunny, sheet = [], [], 0, 0, []
    t_model, t0 = 0.0, time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, desc=f"eval {data.name}", unit="sample")
    for start in range(0, n, batch_size):
        samples = [load_sample(d) for d in dirs[start:start + batch_size]]
        b = collate(samples)
        if b["valid"].any():  # the true spheres, rendered once for all predictors
            b["relight_gt"] = M.render_spheres(b["local"][b["valid"]])
        seeds += [s["seed"] for s in samples]
        scenes += [s["scene_id"] for s in samples]
        n_probes += int(b["valid"].sum())
        n_sunny += int(b["sunny"].sum())
        B, N = b["valid"].shape
        t = time.perf_counter()
        preds = {"model": predict_model(model, b["image"], b["xy_net"])}
        t_model += time.perf_counter() - t
        if shift:
            preds["model_camera_shift"] = predict_model(model, camera_shifted(b["image"], start), b["xy_net"])
        if unseen:
            preds["model_unseen_camera"] = predict_model(model, unseen_camera_photos(b["image"], start), b["xy_net"])
        if baseline is not None:
            preds["baseline"] = baseline.predict(B, N)
        for k, p in preds.items():
            scorers[k].add(p, b)
        for i in range(B):
            if start + i in sheet_idx:
                sheet.append({"name": b["names"][i], "image": b["image"][i], "xy": b["xy_net"][i, 0],
                              "sunny": bool(b["sunny"][i]), "sun_dir": b["sun_dir"][i], "dome_gt": b["sky"][i],
                              "probe_gt": b["local"][i, 0], "probe_vis": bool(b["pixel_vis"][i, 0]),
                              "pred": {k: {"dome": p["dome"][i], "probe": p["P_local"][i, 0],
                                           "has_sun": bool(p["has_sun"][i]), "sun_dir": p["sun_dir"][i]}
                                       for k, p in preds.items()}})
        if bar is not None:
            bar.update(B)
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t0
    res = {
        "format": EVAL_FORMAT, "format_version": EVAL_FORMAT_VERSION,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "model": model.identity,
        "data": {"dir": str(data.resolve()), "n_samples": n, "n_sunny": n_sunny, "n_probes": n_probes,
                 "seeds": scene_ranges(seeds), "scene_ids": scene_ranges(scenes), "limit": limit},
        "baseline": baseline.info if baseline is not None else None,
        "settings": {"camera_shift": shift, "camera_shift_seed": CAMERA_SHIFT_SEED if shift else None,
                     "unseen_camera": unseen, "unseen_camera_seed": UNSEEN_CAMERA_SEED if unseen else None,
                     "batch": batch_size, "device": str(model.device), "sphere_size": M.SPHERE_SIZE,
                     "diffuse_albedo": M.DIFFUSE_ALBEDO, "glossy_exponent": M.GLOSSY_EXPONENT,
                     "exclude_window": 2 * M.EXCLUDE_RADIUS + 1, "energy_window": 2 * M.ENERGY_RADIUS + 1},
        "definitions": DEFINITIONS,
        "metrics": {k: s.result() for k, s in scorers.items()},
        "timing": {"wall_s": wall, "model_s_per_image": t_model / n},
    }
    if unseen:
        res["invariance"] = {"unseen_camera": invariance(res["metrics"], "model_unseen_camera")}
    if baseline is not None and Path(baseline.info.get("source", "")).resolve() == data.resolve():
        res.setdefault("warnings", []).append("the baseline was computed on the evaluation data itself (optimistic)")
    ov = training_overlap(model.meta.get("stages", {}), scenes)
    res["training_overlap"] = ov
    if ov["stages"]:
        res.setdefault("warnings", []).append(
            "the model trained on scenes of this data (optimistic for those stages' networks): "
            + ", ".join(f"{st} on {k} of {ov['n_samples']} samples" for st, k in ov["stages"].items()))
    if ov["unknown"]:
        res.setdefault("warnings", []).append(
            "stages recorded without their scenes may have trained on this data: "
            + ", ".join(f"{st} (scenes {a}..{b})" for st, (a, b) in ov["unknown"].items()))
    res["targets"] = _targets(res)
    res["_sheet"] = sheet
    return res


DEFINITIONS = {
    "sun_direction": "over true-sunny images, predicted direction regardless of the no-sun verdict; E_ang = "
                     "angle between unit vectors, E_az = |az_pred - az_gt| wrapped to (-180, 180], E_el = "
                     "|el_pred - el_gt|, degrees; *_bias = mean signed error",
    "no_sun": "binary sun / no-sun verdict vs meta 'sunny' over all images; recalls per true class",
    "dome/local": "per-panorama MAE and RMSE over all 3xHx128 values, averaged over panoramas; linear = HDR "
                  "as stored (unclamped ground truth); linear_without_sun = excluding the 3x3 pixels around the "
                  "true and the predicted sun (azimuth wraps); log = on tonemap(H) (Eq. 6, clamped to H_MAX)",
    "sun_energy": "on the sky dome, over images sunny in truth and prediction: E = sum over the 9x9 window at "
                  "the sun pixel of max(P - median(ring just outside), 0) * Omega, same estimator for prediction "
                  "and truth; log_ratio = ln(mean_rgb E_pred / mean_rgb E_gt); n_sun_missed = sunny images "
                  "predicted as no sun",
    "probe_visibility": "predicted lit/shadowed/uncertain at each probe pixel vs meta pixel_sun_visible; "
                        "accuracy decides 'uncertain' by the soft visibility >= 0.5 (the sun's weight in the composed "
                        "panorama), accuracy_uncertain_as_lit counts it as lit, "
                        "accuracy_strict counts it wrong, accuracy_confident leaves it out",
    "relighting": "orthographic 64x64 sphere along camera-forward under the predicted vs true local panorama; "
                  "diffuse albedo 0.8 (Lambert, exact sum over the 64x128 pixels), glossy = normalised Phong "
                  "lobe (exponent 32) around the mirrored view direction; MAE/RMSE over sphere pixels and "
                  "channels, per sphere, averaged",
    "visibility_map": "where visibility.png exists: pixel accuracy and lit IoU of M_vis >= 0.5",
    "silhouette": "where local_{i}_mask.png exist: IoU of M_sil >= 0.5",
    "baseline": "mean-lighting: training-set mean dome and mean probe for every input, the sun at the mean "
                "dome's brightest pixel (or no sun when most training images are overcast), majority probe "
                "visibility",
    "training_overlap": "per training stage of the model (meta.stages[stage].data.scenes), how many evaluated "
                        "samples (meta scene_id) are of scenes it trained on; 'unknown': stages recorded without "
                        "their scenes whose first..last names span an evaluated scene (model.provenance)",
}

_ROWS = [
    ("sun E_ang mean (deg)", ("sun_direction", "E_ang", "mean")),
    ("sun E_ang median (deg)", ("sun_direction", "E_ang", "median")),
    ("sun E_az mean (deg)", ("sun_direction", "E_az", "mean")),
    ("sun E_el mean (deg)", ("sun_direction", "E_el", "mean")),
    ("no-sun accuracy", ("no_sun", "accuracy")),
    ("dome MAE linear", ("dome", "linear", "mae")),
    ("dome RMSE linear", ("dome", "linear", "rmse")),
    ("dome RMSE linear w/o sun", ("dome", "linear_without_sun", "rmse")),
    ("dome MAE log", ("dome", "log", "mae")),
    ("local MAE linear", ("local", "linear", "mae")),
    ("local RMSE linear", ("local", "linear", "rmse")),
    ("local MAE linear w/o sun", ("local", "linear_without_sun", "mae")),
    ("local RMSE linear w/o sun", ("local", "linear_without_sun", "rmse")),
    ("local MAE log", ("local", "log", "mae")),
    ("local RMSE log", ("local", "log", "rmse")),
    ("sun energy log ratio median", ("sun_energy", "log_ratio", "median")),
    ("sun energy |log ratio| median", ("sun_energy", "abs_log_ratio", "median")),
    ("probe lit/shadow accuracy", ("probe_visibility", "accuracy")),
    ("probe accuracy (strict)", ("probe_visibility", "accuracy_strict")),
    ("probe uncertain fraction", ("probe_visibility", "uncertain_fraction")),
    ("relight diffuse MAE", ("relighting", "diffuse", "mae")),
    ("relight diffuse RMSE", ("relighting", "diffuse", "rmse")),
    ("relight glossy MAE", ("relighting", "glossy", "mae")),
    ("relight glossy RMSE", ("relighting", "glossy", "rmse")),
    ("visibility map accuracy", ("visibility_map", "accuracy")),
    ("silhouette IoU", ("silhouette", "iou")),
]


def _get(d, path):
    for k in path:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    a = abs(v)
    return f"{v:.3e}" if (a >= 1e4 or (0 < a < 1e-3)) else f"{v:.4f}"


def format_table(res: dict) -> str:
    """A readable table: one row per headline metric, one column per predictor."""
    cols = list(res["metrics"])
    w0 = max(len(r[0]) for r in _ROWS) + 2
    lines = [(f"model {res['model']['name']} ({res['model']['preset']}), data {res['data']['dir']}: "
              f"{res['data']['n_samples']} samples, {res['data']['n_sunny']} sunny, {res['data']['n_probes']} probes"),
             "".ljust(w0) + "".join(c.rjust(20) for c in cols)]
    for label, path in _ROWS:
        lines.append(label.ljust(w0) + "".join(_fmt(_get(res["metrics"][c], path)).rjust(20) for c in cols))
    for k, t in res.get("targets", {}).items():
        mark = {True: "pass", False: "MISS", None: "n/a"}[t["passed"]]
        lines.append(f"target {k}: {_fmt(t['value'])} vs {_fmt(t['threshold'])} {mark}")
    lines += [f"warning: {w}" for w in res.get("warnings", [])]
    return "\n".join(lines)


def _jsonable(x):
    """Plain JSON values: str keys, NaN/inf -> null, numpy scalars -> Python numbers (also used by model.bench)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, (np.floating, np.integer)):
        return _jsonable(x.item())
    return x


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m model.eval", description="Evaluate a model on held-out samples "
                                "(SPEC §4) beside the mean-lighting baseline; prints a table, writes JSON.",
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--data", type=Path, default=None,
                   help="dataset directory in the SPEC §3 layout (default: $URBANLIGHT_HOME/data/heldout)")
    p.add_argument("--weights", default=None,
                   help="checkpoint file; 'default' or omitted = the shipped weights; random:PRESET[:SEED] = random")
    p.add_argument("--baseline-data", type=Path, default=None,
                   help="training directory (or a cached baseline .pt) for the mean-lighting baseline "
                        "(default: $URBANLIGHT_HOME/data/train if it exists)")
    p.add_argument("--baseline-limit", type=int, default=None, help="use only the first N training samples")
    p.add_argument("--no-baseline", action="store_true", help="skip the baseline")
    p.add_argument("--camera-shift", action="store_true",
                   help="also evaluate on photos passed through the camera-pipeline perturbation (fixed seeds)")
    p.add_argument("--unseen-camera", action="store_true",
                   help="also evaluate on photos through a camera pipeline training never uses (fixed seeds) and "
                        "report how far the sun's figures move (JSON 'invariance')")
    p.add_argument("--limit", type=int, default=None, help="evaluate only the first N samples")
    p.add_argument("--out", type=Path, default=None,
                   help="output JSON (default: $URBANLIGHT_HOME/eval/MODEL_DATA.json)")
    p.add_argument("--contact-sheet", type=Path, default=None, help="write a PNG of predictions vs ground truth")
    p.add_argument("--sheet-rows", type=int, default=6, help="samples on the contact sheet")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--autoencoders", action="store_true",
                   help="score the stage-1 autoencoder instead (model.eval.autoencoders): --data is a directory of "
                        "dome shards or of samples (default $URBANLIGHT_HOME/data/domes_val)")
    p.add_argument("--local-data", type=Path, default=None,
                   help="with --autoencoders: a sample dataset (SPEC §3) whose probes score the local autoencoder "
                        "(autoencoders.local)")
    p.add_argument("--local-sheet", type=Path, default=None,
                   help="with --autoencoders --local-data: a PNG of 12 probes, truth | reconstruction")
    p.add_argument("--baseline-domes", type=Path, default=None,
                   help="with --autoencoders: training domes for the mean-lighting and PCA baselines "
                        "(default $URBANLIGHT_HOME/data/domes if it exists, else the evaluated domes)")
    return p


def autoencoders_main(args, argv) -> int:
    """``--autoencoders``: JSON ``{"autoencoders": {"global": ...}}`` (see :mod:`model.eval.autoencoders`)."""
    from model.eval import autoencoders as A

    if args.local_sheet and args.local_data is None:
        print("error: --local-sheet draws the local panoramas of --local-data: give --local-data", file=sys.stderr)
        return 2
    data = Path(args.data or data_dir("domes_val"))
    model = resolve_model(args.weights, args.device)
    base = args.baseline_domes
    if base is None and data_dir("domes").is_dir() and any(data_dir("domes").glob("*.npz")):
        base = data_dir("domes")
    try:
        res = A.evaluate_autoencoders(model, data, base, limit=args.limit,
                                      baseline_limit=args.baseline_limit or 4000)
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    pred, domes = res.pop("_pred"), res.pop("_domes")
    local_pred = None
    if args.local_data is not None:
        try:
            res["local"] = A.evaluate_local(model, args.local_data, limit=args.limit)
        except FileNotFoundError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        local_pred = (res["local"].pop("_truth"), res["local"].pop("_pred"))
    res = {"format": EVAL_FORMAT, "format_version": EVAL_FORMAT_VERSION, "model": model.identity,
           "autoencoders": res, "command": ["python", "-m", "model.eval", *(sys.argv[1:] if argv is None else argv)]}
    if args.contact_sheet:
        A.write_dome_sheet(args.contact_sheet, domes["dome"], pred, rows=args.sheet_rows)
        res["contact_sheet"] = str(args.contact_sheet)
    if args.local_sheet:
        A.write_dome_sheet(args.local_sheet, *local_pred, rows=12)
        res["local_sheet"] = str(args.local_sheet)
    out = args.out or home() / "eval" / f"{model.identity['name']}_{data.name}_autoencoders.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(_jsonable(res), indent=2, allow_nan=False) + "\n")
    print(A.format_autoencoders(res["autoencoders"]))
    if "local" in res["autoencoders"]:
        loc = res["autoencoders"]["local"]
        print(f"local: log MAE {loc['model']['log_mae']:.4f} (mean panorama {loc['mean_panorama']['log_mae']:.4f}), "
              f"silhouette IoU {loc['model']['silhouette_iou']:.3f}, fixed pattern {loc['model']['fixed_pattern']:.4f}")
    print(f"wrote {out}")
    return 0


HELDOUT_SEEDS = HELDOUT_SCENES
"""The held-out scenes of SPEC §4 (one lighting each); the model cards' figures are on all 500."""
HELDOUT_COMMAND = ("python -m model.synth generate --out {dir} --seeds {a}:{b} --lightings 1 --quality standard")


def heldout_check(data: Path, limit: int | None = None) -> tuple[str | None, str | None]:
    """(error, warning) about a dataset given to the evaluation: an error when it holds no sample (with the command
    that renders the held-out set), a warning when it is the held-out set of SPEC §4 but incomplete (the figures are
    then not comparable with a model card's: the generator resumes where it stopped)."""
    a, b = HELDOUT_SEEDS
    cmd = HELDOUT_COMMAND.format(dir=data, a=a, b=b)
    n = len(list_samples(data)) if data.is_dir() else 0
    if n == 0:
        what = "does not exist" if not data.exists() else "holds no samples (directories with a meta.json)"
        return f"{data} {what}; render the held-out set of SPEC §4 (≈ 30 min on 2 cores) with:\n  {cmd}", None
    try:
        runs = json.loads((data / "manifest.json").read_text()).get("runs", [])
        seeds = {tuple(r.get("seeds", ())) for r in runs}
    except (OSError, ValueError, AttributeError):
        seeds = set()
    want = b - a
    if (a, b) in seeds and n < want and (limit is None or limit > n):
        return None, (f"only {n} of the {want} held-out samples of SPEC §4 are in {data}: the figures are not "
                      f"comparable with a model card's; finish them with: {cmd}")
    return None, None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.autoencoders:
        return autoencoders_main(args, argv)
    data = Path(args.data or data_dir("heldout"))
    err, warn = heldout_check(data, args.limit)
    if err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if warn:
        print(f"warning: {warn}", file=sys.stderr)
    model = resolve_model(args.weights, args.device)
    baseline, note = None, None
    if not args.no_baseline:
        src = args.baseline_data
        if src is None and data_dir("train").is_dir():
            src = data_dir("train")
        if src is None:
            note = f"no --baseline-data and no {data_dir('train')}: baseline skipped"
            print(f"warning: {note}", file=sys.stderr)
        else:
            baseline = load_mean_lighting(src, limit=args.baseline_limit, progress=not args.no_progress)
    res = evaluate(data, model, baseline, shift=args.camera_shift, limit=args.limit, batch_size=args.batch,
                   sheet_rows=args.sheet_rows if args.contact_sheet else 0, progress=not args.no_progress,
                   unseen=args.unseen_camera)
    sheet = res.pop("_sheet")
    res["command"] = ["python", "-m", "model.eval", *(sys.argv[1:] if argv is None else argv)]
    for w in (note, warn):
        if w:
            res.setdefault("warnings", []).append(w)
    if args.contact_sheet:
        write_contact_sheet(args.contact_sheet, sheet)
        res["contact_sheet"] = str(args.contact_sheet)
    out = args.out or home() / "eval" / f"{model.identity['name']}_{Path(data).name}{'_shift' if args.camera_shift else ''}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(_jsonable(res), indent=2, allow_nan=False) + "\n")
    print(format_table(res))
    print(f"wrote {out}" + (f" and {args.contact_sheet}" if args.contact_sheet else ""))
    return 0
