"""The mean-lighting baseline of SPEC §4: the training set's average sky dome and average probe, for every input.

It is computed once from a training directory in the sample layout of SPEC §3 (only ``sky.exr``, ``local_{i}.exr``
and ``meta.json`` are read) and cached as a small ``.pt`` under ``$URBANLIGHT_HOME/cache/baselines``; the cache key
is the resolved directory, the names of its finished samples and the sample limit.

Its predictions (the same for every photo):
    - dome: the per-pixel mean of the training domes (linear HDR, so the suns of all training images are smeared
      into it); local panorama at every probe: the mean of all training probes;
    - sun: "no sun" when fewer than half of the training images are sunny; otherwise a sun in the direction of
      the mean dome's brightest pixel (mean over R, G, B), "the sun of the mean dome";
    - probe visibility: the majority class of the training probes (constant "lit" or "shadowed").
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from model.exr import read_exr
from model.lighting.panorama import DOME_H, PANO_H, PANO_W, pano_directions
from model.data.samples import list_samples, read_meta
from model.data.paths import home

__all__ = ["BASELINE_FORMAT", "MeanLighting", "load_mean_lighting", "mean_lighting"]

BASELINE_FORMAT = "urbanlight-mean-lighting"
_VERSION = 1


@dataclass
class MeanLighting:
    """The mean-lighting predictor (tensors are linear HDR, channels first)."""

    dome: Tensor
    """(3, 32, 128) mean sky dome."""
    probe: Tensor
    """(3, 64, 128) mean local panorama."""
    has_sun: bool
    sun_dir: Tensor
    """(3,) unit direction of the mean dome's brightest pixel (used only where ``has_sun``)."""
    probe_lit: bool
    """Majority visibility of the training probes."""
    info: dict
    """Where it came from: directory, sample and probe counts, sunny and lit fractions, seeds, cache file."""

    def to_dict(self) -> dict:
        return {"format": BASELINE_FORMAT, "format_version": _VERSION, "dome": self.dome, "probe": self.probe,
                "has_sun": self.has_sun, "sun_dir": self.sun_dir, "probe_lit": self.probe_lit,
                "info": json.dumps(self.info)}

    @classmethod
    def from_dict(cls, d: dict) -> MeanLighting:
        if d.get("format") != BASELINE_FORMAT:
            raise ValueError(f"not a mean-lighting baseline file (format {d.get('format')!r})")
        return cls(dome=d["dome"].float(), probe=d["probe"].float(), has_sun=bool(d["has_sun"]),
                   sun_dir=d["sun_dir"].float(), probe_lit=bool(d["probe_lit"]), info=json.loads(d["info"]))

    def predict(self, B: int, N: int) -> dict[str, Tensor]:
        """Predictions for B images with N probes each, in the layout of :func:`model.eval.run.predict_model`."""
        return {"dome": self.dome.expand(B, -1, -1, -1).clone(), "sun_dir": self.sun_dir.expand(B, 3).clone(),
                "has_sun": torch.full((B,), self.has_sun, dtype=torch.bool),
                "P_local": self.probe.expand(B, N, -1, -1, -1).clone(),
                "vis_class": torch.full((B, N), 1 if self.probe_lit else 0, dtype=torch.long)}


def _seed_ranges(seeds: list[int]) -> list[list[int]]:
    out: list[list[int]] = []
    for s in sorted(set(seeds)):
        if out and s == out[-1][1] + 1:
            out[-1][1] = s
        else:
            out.append([s, s])
    return out


def mean_lighting(root: Path, limit: int | None = None, progress: bool = True) -> MeanLighting:
    """Average dome and probe of the samples in ``root`` (float64 sums; every probe of every sample)."""
    root = Path(root)
    dirs = list_samples(root)[:limit] if limit else list_samples(root)
    if not dirs:
        raise FileNotFoundError(f"{root}: no finished samples (no */meta.json) for the mean-lighting baseline")
    it = dirs
    if progress:
        from tqdm import tqdm

        it = tqdm(dirs, desc="mean lighting", unit="sample")
    dome = np.zeros((DOME_H, PANO_W, 3))
    probe = np.zeros((PANO_H, PANO_W, 3))
    n_probe = n_lit = n_sunny = 0
    seeds = []
    for d in it:
        meta = read_meta(d)
        dome += read_exr(d / "sky.exr")
        vis = meta.get("pixel_sun_visible", [])
        for i in range(len(meta["pixels"])):
            probe += read_exr(d / f"local_{i}.exr")
            n_probe += 1
            n_lit += bool(vis[i]) if i < len(vis) else 0
        n_sunny += bool(meta.get("sunny"))
        if "seed" in meta:
            seeds.append(int(meta["seed"]))
    dome_t = torch.from_numpy(dome / len(dirs)).permute(2, 0, 1).float()
    probe_t = torch.from_numpy(probe / max(n_probe, 1)).permute(2, 0, 1).float()
    k = int(dome_t.mean(0).flatten().argmax())
    sun_dir = pano_directions(DOME_H).reshape(-1, 3)[k]
    info = {"kind": "mean-lighting", "source": str(root.resolve()), "n_samples": len(dirs), "n_probes": n_probe,
            "sunny_fraction": n_sunny / len(dirs), "probe_lit_fraction": n_lit / max(n_probe, 1),
            "seeds": _seed_ranges(seeds), "limit": limit}
    return MeanLighting(dome=dome_t, probe=probe_t, has_sun=n_sunny * 2 >= len(dirs), sun_dir=sun_dir,
                        probe_lit=n_lit * 2 >= max(n_probe, 1), info=info)


def _cache_path(root: Path, limit: int | None) -> Path:
    root = Path(root).resolve()
    names = [d.name for d in list_samples(root)]
    key = hashlib.sha256(json.dumps([str(root), names, limit, _VERSION]).encode()).hexdigest()[:16]
    return home() / "cache" / "baselines" / f"mean-lighting-{key}.pt"


def load_mean_lighting(source: str | Path, limit: int | None = None, progress: bool = True,
                       cache: bool = True) -> MeanLighting:
    """The baseline from a cached ``.pt`` file, or from a training directory (computed once, then cached)."""
    source = Path(source)
    if source.is_file():
        b = MeanLighting.from_dict(torch.load(source, weights_only=True))
        b.info["cache"] = str(source)
        return b
    if not source.is_dir():
        raise FileNotFoundError(f"{source}: baseline data is neither a dataset directory nor a baseline .pt file")
    path = _cache_path(source, limit)
    if cache and path.is_file():
        b = MeanLighting.from_dict(torch.load(path, weights_only=True))
    else:
        b = mean_lighting(source, limit, progress)
        if cache:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp")
            torch.save(b.to_dict(), tmp)
            tmp.replace(path)
    b.info["cache"] = str(path) if cache else None
    return b
