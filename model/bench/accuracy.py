"""Accuracy of a mode on held-out data through the evaluation's own metrics (model.eval), and bf16 drift."""

from __future__ import annotations

import math
from pathlib import Path

import torch
from torch import Tensor

from model.eval import metrics as M
from model.eval.run import Scorer, collate, load_sample
from model.data.samples import list_samples

__all__ = ["predict_runner", "evaluate_runner", "headline", "drift", "HEADLINE"]

_VIS_CODE = {"lit": M.LIT, "shadowed": M.SHADOWED, "uncertain": M.UNCERTAIN}
HEADLINE = {
    "sun_E_ang_mean_deg": ("sun_direction", "E_ang", "mean"),
    "no_sun_accuracy": ("no_sun", "accuracy"),
    "local_log_mae": ("local", "log", "mae"),
    "local_rmse_linear": ("local", "linear", "rmse"),
    "local_rmse_linear_without_sun": ("local", "linear_without_sun", "rmse"),
    "dome_log_mae": ("dome", "log", "mae"),
    "diffuse_relight_rmse": ("relighting", "diffuse", "rmse"),
    "probe_visibility_accuracy": ("probe_visibility", "accuracy"),
}
"""The accuracy columns of the bench: name -> path in model.eval's metrics dict."""


def predict_runner(r, image: Tensor, xy_net: Tensor) -> dict[str, Tensor]:
    """model.eval's prediction dict from a :class:`model.LightingModel` in a quality mode (``r.estimate``)."""
    B, N = xy_net.shape[:2]
    out = r.estimate(image, xy_net if N else None)
    g = out["global"]
    res = {"dome": out["dome"].P_global.float().cpu(), "sun_dir": g.sun_dir.float().cpu(), "has_sun": g.has_sun.cpu()}
    if N == 0:
        return res | {"P_local": torch.zeros(B, 0, 3, 64, 128), "vis_class": torch.zeros(B, 0, dtype=torch.long)}
    codes = torch.tensor([[_VIS_CODE[c] for c in row] for row in out["local"].visibility_class], dtype=torch.long)
    return res | {"P_local": out["P_local"].float().cpu(), "vis_class": codes.reshape(B, N)}


def _get(d, path):
    for k in path:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d if isinstance(d, (int, float)) and math.isfinite(d) else None


def headline(metrics: dict) -> dict[str, float | None]:
    """The bench's accuracy columns from a Scorer result."""
    return {k: _get(metrics, p) for k, p in HEADLINE.items()}


def evaluate_runner(r, data: Path, limit: int, batch: int = 4) -> dict:
    """Scorer result of runner ``r`` on the first ``limit`` samples of ``data``."""
    dirs = list_samples(Path(data))[:limit]
    if not dirs:
        raise FileNotFoundError(f"{data}: no samples (directories with a meta.json)")
    sc = Scorer()
    for s in range(0, len(dirs), batch):
        b = collate([load_sample(d) for d in dirs[s:s + batch]])
        if b["valid"].any():
            b["relight_gt"] = M.render_spheres(b["local"][b["valid"]])
        sc.add(predict_runner(r, b["image"], b["xy_net"]), b)
    return sc.result()


def drift(a: dict, b: dict) -> dict[str, float | None]:
    """Relative change |b - a| / |a| of each headline metric between two runs (fp32 -> bf16)."""
    out = {}
    for k in HEADLINE:
        x, y = a.get(k), b.get(k)
        out[k] = None if x is None or y is None or x == 0 else abs(y - x) / abs(x)
    return out
