"""Post-hoc calibration of the sun-visibility head on a validation split (``python -m model.train calibrate``).

A head trained on a few thousand photos is over-confident on the scenes it learnt: on new scenes it calls too many
lit points shadowed (v5 on val_s5, 300 photos of scenes no network trained on: lit recall 0.64, shadowed recall
0.97). The cure is data; until there is enough, one number fitted on photos that no network trained on moves the
decision back: a bias ``b`` added to the head's output logit, M' = sigmoid(logit(M) + b) (Platt scaling's offset,
the temperature left at 1). It is folded into the bias of the head's last convolution, so every execution path
(full map, patches at pixels, windowed) and every consumer (lit / shadowed / uncertain, the sun's weight in the
composed panoramas) sees the same calibrated visibility with no code of its own.

The bias is chosen by the lit / shadowed accuracy at the probe pixels as the evaluation scores it (the facade's
patch rule, "uncertain" decided by the soft visibility >= 0.5), optionally over the photos passed through the
evaluation's camera-pipeline perturbation too; ties go to the smaller |b|, and the weights as trained stay unless
the best bias adds :data:`DEFAULT_MIN_GAIN` (noise otherwise). The whole sweep, with the recalls and
the visibility map's pixel accuracy, is kept in the checkpoint's meta for the model card.
"""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import torch
from torch import Tensor

from model.eval.metrics import LIT, SHADOWED, UNCERTAIN, visibility_accuracy
from model.facade import LightingModel, classify_patches, map_patches

__all__ = ["DEFAULT_BIASES", "DEFAULT_MIN_GAIN", "collect", "sweep", "choose", "apply_visibility_bias", "calibrate_visibility"]

DEFAULT_BIASES = (-1.0, -0.5, 0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0)
"""Logit offsets tried by default (0 = the weights as trained)."""
_CODE = {"lit": LIT, "shadowed": SHADOWED, "uncertain": UNCERTAIN}
DEFAULT_MIN_GAIN = 0.005
"""Probe accuracy a bias must add over the weights as trained to be applied: about one standard error of the
accuracy on ~4,000 probes of 500 photos. Measured why (v5, val_s5 + val_std, clean and shifted): the best bias
(+0.5) added 0.0018, and on the full evaluation it lowered glossy relighting on both splits and the probe accuracy
on val_std: a gain that small is noise, and the weights stay as they are."""


@torch.no_grad()
def collect(m: LightingModel, data_dirs: list[Path], camera_shift: bool = False, batch: int = 8,
            limit: int | None = None, progress: bool = True) -> dict:
    """The head's logits and what the sweep scores them against, for every photo of ``data_dirs``.

    Returns a dict of ``logit`` (P, 1, 240, 320) float16, ``p_sun`` (P,), ``has_sun`` (P,) bool, ``xy`` (P, N, 2),
    ``pixel_vis`` (P, N) bool, ``valid`` (P, N) bool, ``vis`` (P, 240, 320) (-1 where a photo has no map)."""
    from model.eval.run import camera_shifted, collate, load_sample
    from model.data.samples import list_samples

    dirs = [d for root in data_dirs for d in list_samples(Path(root))][:limit]
    if not dirs:
        raise FileNotFoundError(f"{[str(d) for d in data_dirs]}: no finished samples (no */meta.json)")
    out: dict[str, list] = {k: [] for k in ("logit", "p_sun", "has_sun", "xy", "pixel_vis", "valid", "vis")}
    it = range(0, len(dirs), batch)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="calibrate: visibility", unit="batch")
    n_max = 0
    for start in it:
        b = collate([load_sample(d) for d in dirs[start:start + batch]])
        images = [b["image"], camera_shifted(b["image"], start)] if camera_shift else [b["image"]]
        for img in images:
            f = m.encode(img.to(m.device))
            g = m.global_lighting(f)
            M = m.visibility(f).float().clamp(1e-6, 1 - 1e-6).cpu()
            out["logit"].append((torch.log(M) - torch.log1p(-M)).half())
            out["p_sun"].append((1.0 - g.no_sun_prob.float()).cpu())
            out["has_sun"].append(g.has_sun.cpu())
            out["xy"].append(b["xy_net"])
            out["pixel_vis"].append(b["pixel_vis"])
            out["valid"].append(b["valid"])
            out["vis"] += [v if v is not None else torch.full(M.shape[-2:], -1.0) for v in b["vis"]]
            n_max = max(n_max, b["xy_net"].shape[1])

    def pad(ts: list[Tensor], fill) -> Tensor:  # probe lists of different batches have different lengths
        return torch.cat([torch.cat([t, t.new_full((t.shape[0], n_max - t.shape[1], *t.shape[2:]), fill)], 1)
                          if t.shape[1] < n_max else t for t in ts])

    return {"logit": torch.cat(out["logit"]), "p_sun": torch.cat(out["p_sun"]), "has_sun": torch.cat(out["has_sun"]),
            "xy": pad(out["xy"], 0.0), "pixel_vis": pad(out["pixel_vis"], False), "valid": pad(out["valid"], False),
            "vis": torch.stack(out["vis"]), "photos": len(dirs), "camera_shift": camera_shift}


def sweep(data: dict, biases=DEFAULT_BIASES) -> list[dict]:
    """Probe lit / shadowed accuracy (the evaluation's rule), the recalls and the map's pixel accuracy per bias."""
    rows = []
    valid, gt = data["valid"], data["pixel_vis"]
    has_map = data["vis"][:, 0, 0] >= 0
    g = SimpleNamespace(no_sun_prob=1.0 - data["p_sun"], has_sun=data["has_sun"])
    for b in biases:
        M = torch.sigmoid(data["logit"].float() + float(b))
        vis, cls = classify_patches(map_patches(M, data["xy"]), g)
        code = torch.tensor([[_CODE[c] for c in row] for row in cls], dtype=torch.long).reshape(vis.shape)
        acc = visibility_accuracy(code[valid], gt[valid], vis[valid])  # the evaluation's probe score
        row = {"bias": float(b), "probe_accuracy": acc["accuracy"], "lit_recall": acc["lit_recall"],
               "shadowed_recall": acc["shadowed_recall"], "uncertain_fraction": acc["uncertain_fraction"],
               "n_probes": acc["n"]}
        if has_map.any():
            Mm = M[has_map, 0] * data["p_sun"][has_map, None, None]
            row["map_accuracy"] = float(((Mm >= 0.5) == (data["vis"][has_map] > 0.5)).float().mean())
        rows.append(row)
    return rows


def choose(rows: list[dict], min_gain: float = 0.0) -> dict:
    """The row of the highest probe accuracy; among equal ones (within 1e-9) the smallest |bias|. With
    ``min_gain``, the weights as trained (bias 0, when swept) stay unless the best beats them by that much."""
    ok = [r for r in rows if not math.isnan(r["probe_accuracy"])]
    if not ok:
        raise ValueError("no probe pixels to calibrate on")
    best = max(r["probe_accuracy"] for r in ok)
    pick = min((r for r in ok if r["probe_accuracy"] >= best - 1e-9), key=lambda r: abs(r["bias"]))
    zero = [r for r in ok if r["bias"] == 0.0]
    if zero and pick["probe_accuracy"] - zero[0]["probe_accuracy"] < min_gain:
        return zero[0]
    return pick


@torch.no_grad()
def apply_visibility_bias(m: LightingModel, bias: float) -> None:
    """Add ``bias`` to the visibility head's output logit (the last convolution's bias), in place."""
    conv = m.estimator.visibility_head.layers.out.conv
    if conv.bias is None:
        raise ValueError("the visibility head's last convolution has no bias to calibrate")
    conv.bias.add_(float(bias))


def calibrate_visibility(m: LightingModel, data_dirs: list[Path], biases=DEFAULT_BIASES, camera_shift: bool = False,
                         limit: int | None = None, progress: bool = True, min_gain: float = DEFAULT_MIN_GAIN) -> dict:
    """Sweep, choose and apply a visibility bias on ``m``; returns the record kept in ``m.meta["calibration"]``."""
    rows = sweep(collect(m, data_dirs, camera_shift=camera_shift, limit=limit, progress=progress), biases)
    best = choose(rows, min_gain=min_gain)
    apply_visibility_bias(m, best["bias"])
    rec = {"visibility_logit_bias": best["bias"], "data": [str(d) for d in data_dirs], "camera_shift": camera_shift,
           "chosen_by": "probe lit/shadowed accuracy (the evaluation's rule); ties: smallest |bias|; bias 0 unless "
                        f"the best adds >= {min_gain}", "min_gain": min_gain,
           "sweep": rows}
    cal = dict(m.meta.get("calibration") or {})
    prev = [*cal.get("history", []), *([{k: v for k, v in cal.items() if k != "history"}] if cal else [])]
    total = sum(h.get("visibility_logit_bias", 0.0) for h in prev) + best["bias"]
    m.meta["calibration"] = {**rec, "visibility_logit_bias_total": total, "history": prev}
    return m.meta["calibration"]
