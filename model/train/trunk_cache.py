"""Cached outputs of a frozen pretrained trunk, so the global heads can train many epochs cheaply (stage 3g).

With ``freeze_backbone`` the EfficientNet-Lite0 trunk never changes during stage 3, yet it is most of the cost of
a forward pass that only the global heads (sky code, sun code, sun position) need. This module runs the trunk
once per (photo, variant) and stores its three feature maps as float16 in one memory-mapped array under the
packed dataset's cache directory. A *variant* is the clean photo or a camera-pipeline perturbation of it
(:func:`model.data.augment.camera_shift` with a per-(sample, variant) seed), each optionally mirrored left-right.

Mirroring is a free, exact augmentation of the global lighting: a photo flipped about its vertical centre line
sees the world mirrored through the camera's x = 0 plane, so every direction's azimuth changes sign (SPEC §2.1:
azimuth from +y toward +x). The sky dome's columns are centred at ``(c + 0.5)/128·360° − 180°`` (SPEC §2.2), so
negating azimuth maps column ``c`` to ``127 − c``: the dome flips along its width. The code labels of a mirrored
sample are those of the mirrored dome (encoded here with the frozen stage-1 encoders).

The cache is built incrementally (``progress.json`` counts the finished samples, ``filled.npy`` says which) and
is keyed by the dataset's names, the trunk's weights and the variant list, so a changed dataset or trunk builds a
new one. A new cache first copies, by sample name, the rows of finished caches of the same trunk and variants.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import Tensor

from model.facade import LightingModel
from model.lighting.tonemap import tonemap
from model.nets.effnet import FEATURE_CHANNELS
from model.data.augment import TRAIN_JPEG_QUALITY, camera_shift
from model.data.samples import PackedDataset

__all__ = ["Variant", "default_variants", "TrunkCache", "FusedCache", "build_trunk_cache", "build_fused_cache",
           "mirror_dir", "mirror_dome"]

_SIZES = ((30, 40), (15, 20), (8, 10))  # strides 8, 16, 32 of a 240x320 photo (Conv2dSame: ceil)


@dataclass(frozen=True)
class Variant:
    """One view of a training photo: mirrored or not, camera-shifted (with this seed offset) or clean."""

    flip: bool
    shift: int | None  # None: clean photo; k: camera_shift with generator seed (sample index, k)


def default_variants(n_shift: int = 2) -> list[Variant]:
    """Clean and ``n_shift`` camera-shifted photos, each also mirrored: 2 * (1 + n_shift) variants."""
    out = []
    for flip in (False, True):
        out.append(Variant(flip, None))
        out += [Variant(flip, k) for k in range(n_shift)]
    return out


def mirror_dir(d: Tensor) -> Tensor:
    """Directions (..., 3) mirrored left-right in the camera: x → −x (azimuth → −azimuth)."""
    return d * torch.tensor([-1.0, 1.0, 1.0], dtype=d.dtype, device=d.device)


def mirror_dome(H: Tensor) -> Tensor:
    """Panoramas (..., H, 128) mirrored in azimuth: column c → 127 − c."""
    return torch.flip(H, dims=[-1])


def _feature_len() -> int:
    return sum(c * h * w for c, (h, w) in zip(FEATURE_CHANNELS, _SIZES))


def _trunk_digest(m: LightingModel) -> str:
    h = hashlib.sha256()
    for k, v in sorted(m.estimator.backbone.trunk.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().float().cpu().numpy().tobytes()[:4096])
    return h.hexdigest()[:12]


def _variant_images(image: Tensor, idx: np.ndarray, v: Variant) -> Tensor:
    """The variant's photos (B, 3, 240, 320) for samples ``idx`` (deterministic per sample and variant)."""
    out = image
    if v.shift is not None:
        rows = []
        for i, im in zip(idx.tolist(), image):
            g = torch.Generator().manual_seed(1_000_003 * int(i) + 7919 * (v.shift + 1))
            rows.append(camera_shift(im[None], g, exposure=0.0, jpeg_quality=TRAIN_JPEG_QUALITY)[0])
        out = torch.stack(rows)
    return torch.flip(out, dims=[-1]) if v.flip else out


class TrunkCache:
    """Memory-mapped float16 trunk features (N, V, L) plus the mirrored samples' code labels."""

    def __init__(self, path: Path, variants: list[Variant], n: int):
        self.path, self.variants, self.n = Path(path), list(variants), n
        self.features = np.load(self.path / "features.npy", mmap_mode="r")
        codes = torch.load(self.path / "codes.pt", weights_only=True)
        self.z_sky_flip, self.z_sun_flip = codes["z_sky_flip"], codes["z_sun_flip"]

    def __len__(self) -> int:
        return self.n

    def take(self, idx: np.ndarray, vidx: np.ndarray) -> list[Tensor]:
        """The three feature maps (float32) of samples ``idx`` in variants ``vidx``."""
        order = np.argsort(idx, kind="stable")
        inv = np.argsort(order)
        flat = np.ascontiguousarray(self.features[idx[order], vidx[order]][inv])
        x = torch.from_numpy(flat).float()
        out, o = [], 0
        for c, (h, w) in zip(FEATURE_CHANNELS, _SIZES):
            out.append(x[:, o:o + c * h * w].view(-1, c, h, w))
            o += c * h * w
        return out


@torch.no_grad()
def _rows(bb, data: PackedDataset, variants: list[Variant], idx: np.ndarray) -> np.ndarray:
    """The cache rows (len(idx), V, L) float16 of samples ``idx``: each variant's trunk features, flattened."""
    bb.eval()
    image = torch.from_numpy(np.ascontiguousarray(data.image[idx])).permute(0, 3, 1, 2).float() / 255.0
    out = [torch.cat([f.flatten(1) for f in bb.features(_variant_images(image, idx, v))], 1) for v in variants]
    return torch.stack(out, 1).half().numpy()


def _load_filled(root: Path, n: int) -> np.ndarray:
    """Which rows (N,) bool are finished: ``filled.npy`` where rows were copied out of order, else the first
    ``progress.json["done"]`` rows (caches filled in order)."""
    if (root / "filled.npy").exists():
        f = np.load(root / "filled.npy")
        if f.shape == (n,):
            return f.astype(bool)
    done = json.loads((root / "progress.json").read_text())["done"] if (root / "progress.json").exists() else 0
    f = np.zeros(n, bool)
    f[:done] = True
    return f


def _save_filled(root: Path, filled: np.ndarray) -> None:
    np.save(root / "filled.npy", filled)
    (root / "progress.json").write_text(json.dumps({"done": int(filled.sum()), "n": int(len(filled))}))


@torch.no_grad()
def _fill(bb, data: PackedDataset, variants: list[Variant], root: Path, filled: np.ndarray,
          shape: tuple[int, int, int], batch: int, progress: bool) -> None:
    """Compute the trunk features of the samples not yet ``filled`` into the memmap, recording progress after each
    batch."""
    N = shape[0]
    feat_path = root / "features.npy"
    feats = np.lib.format.open_memmap(feat_path, mode="r+" if feat_path.exists() else "w+", dtype=np.float16,
                                      shape=shape)
    todo = np.flatnonzero(~filled)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=N, initial=int(filled.sum()), desc="trunk cache", unit="sample")
    for s in range(0, len(todo), batch):
        idx = todo[s:s + batch]
        feats[idx] = _rows(bb, data, variants, idx)
        feats.flush()
        filled[idx] = True
        _save_filled(root, filled)
        if bar is not None:
            bar.update(len(idx))
    if bar is not None:
        bar.close()
    del feats


def _candidates(root: Path, data_dir: Path | None) -> list[Path]:
    """Trunk caches that may share samples with ours: those beside it, and with ``data_dir`` those of the other
    datasets in it (``data_dir/*/.packed/trunk_*``: e.g. a dataset of symlinks to a growing one's samples)."""
    found = set(root.parent.glob("trunk_*"))
    if data_dir is not None:
        found |= set(data_dir.glob("*/.packed/trunk_*"))
    return sorted(p for p in found if p.resolve() != root.resolve())


def _reuse_rows(root: Path, ident: dict, shape: tuple[int, int, int],
                rows: Callable[[np.ndarray], np.ndarray], variants: list[Variant],
                data_dir: Path | None = None) -> np.ndarray:
    """Start a new cache from finished ones of the same trunk and variants that hold some of our samples (by name,
    wherever they sit: a grown dataset, one cut short, one whose new samples fall between old ones), largest
    overlap first; returns the filled rows (N,) bool and records ``copied_from`` / ``copied`` in meta.json.

    Names alone do not prove the samples are the same, so each source's first and last shared samples are
    recomputed with ``rows(idx) -> (len(idx), V, L)`` and must match in the clean variants (a camera-shifted
    variant's seed is the sample's index, so a sample that moved has another, equally valid, random shift there:
    its copied row is kept)."""
    N = shape[0]
    pos = {n: i for i, n in enumerate(ident["names"])}
    ranked = []
    for other in _candidates(root, data_dir):
        if not (other / "meta.json").exists() or not (other / "progress.json").exists():
            continue
        try:
            o = json.loads((other / "meta.json").read_text())
            o_done = json.loads((other / "progress.json").read_text())["done"]
        except (ValueError, KeyError, OSError):
            continue
        names = o.get("names", [])
        if o.get("trunk") != ident["trunk"] or o.get("variants") != ident["variants"] or o_done != len(names):
            continue
        pairs = [(pos[n], j) for j, n in enumerate(names) if n in pos]
        if pairs:
            ranked.append((len(pairs), other, np.array(pairs, dtype=np.int64)))
    filled = np.zeros(N, bool)
    clean = [k for k, v in enumerate(variants) if v.shift is None]
    sources, dst = [], None
    for _, other, pairs in sorted(ranked, key=lambda t: -t[0]):
        pairs = pairs[~filled[pairs[:, 0]]]
        if len(pairs) == 0:
            continue
        src = np.load(other / "features.npy", mmap_mode="r")
        if tuple(src.shape[1:]) != tuple(shape[1:]):
            continue
        probe = pairs[np.unique([0, len(pairs) - 1])]
        mine = rows(probe[:, 0]).astype(np.float32)[:, clean]
        theirs = np.stack([np.asarray(src[j]) for j in probe[:, 1]]).astype(np.float32)[:, clean]
        if not np.allclose(mine, theirs, atol=2e-3, rtol=1e-2):
            continue  # same names, other photos (or another trunk build): not ours
        if dst is None:
            dst = np.lib.format.open_memmap(root / "features.npy", mode="w+", dtype=np.float16, shape=shape)
        pairs = pairs[np.argsort(pairs[:, 1])]  # memmaps prefer sorted reads
        for s in range(0, len(pairs), 64):
            chunk = pairs[s:s + 64]
            dst[chunk[:, 0]] = src[chunk[:, 1]]
        filled[pairs[:, 0]] = True
        sources.append((str(other), int(len(pairs))))
    if dst is not None:
        dst.flush()
        del dst
        _save_filled(root, filled)
        (root / "meta.json").write_text(json.dumps({**ident, "copied_from": sources[0][0],
                                                    "copied": int(filled.sum()), "sources": sources}))
    return filled


@torch.no_grad()
def build_trunk_cache(m: LightingModel, data: PackedDataset, variants: list[Variant], sky_clip: float,
                      cache_root: Path | None = None, batch: int = 8, progress: bool = True) -> TrunkCache:
    """Run the frozen trunk over every sample and variant of ``data`` (resumable), return the cache."""
    bb = m.estimator.backbone
    if not hasattr(bb, "trunk") or not getattr(bb, "frozen", False):
        raise ValueError("a trunk cache needs the effnet_lite0 backbone with freeze_backbone=True")
    key = hashlib.sha256(json.dumps([list(data.names), _trunk_digest(m),
                                     [(v.flip, v.shift) for v in variants]]).encode()).hexdigest()[:16]
    root = Path(cache_root or Path(data.root) / ".packed") / f"trunk_{key}"
    root.mkdir(parents=True, exist_ok=True)
    N, V, L = len(data), len(variants), _feature_len()
    feat_path = root / "features.npy"
    ident = {"names": list(data.names), "trunk": _trunk_digest(m), "variants": [[v.flip, v.shift] for v in variants]}
    if feat_path.exists() and (root / "progress.json").exists():
        filled = _load_filled(root, N)
    else:
        (root / "meta.json").write_text(json.dumps(ident))
        data_dir = Path(data.root).resolve().parent if cache_root is None else None  # default cache place only
        filled = _reuse_rows(root, ident, (N, V, L), lambda idx: _rows(bb, data, variants, idx), variants, data_dir)
    if not filled.all():
        _fill(bb, data, variants, root, filled, (N, V, L), batch, progress)
    codes_path = root / "codes.pt"
    if not codes_path.exists():
        zs, zu = [], []
        for s in range(0, N, 64):
            G = mirror_dome(torch.from_numpy(np.array(data.sky[s:s + 64])).float().permute(0, 3, 1, 2))
            zs.append(m.sky_encoder(tonemap(G.clamp_max(sky_clip))))
            zu.append(m.sun_encoder(tonemap(G)))
        torch.save({"z_sky_flip": torch.cat(zs), "z_sun_flip": torch.cat(zu)}, codes_path)
    return TrunkCache(root, variants, N)


class FusedCache:
    """F_global (N, V, C, 30, 40) float16 of a frozen fusion over a :class:`TrunkCache` (stage 3h: heads only)."""

    def __init__(self, trunk: TrunkCache, path: Path):
        self.trunk, self.path, self.variants, self.n = trunk, Path(path), trunk.variants, trunk.n
        self.features = np.load(self.path, mmap_mode="r")
        self.z_sky_flip, self.z_sun_flip = trunk.z_sky_flip, trunk.z_sun_flip

    def __len__(self) -> int:
        return self.n

    def take(self, idx: np.ndarray, vidx: np.ndarray) -> list[Tensor]:
        order = np.argsort(idx, kind="stable")
        inv = np.argsort(order)
        return [torch.from_numpy(np.ascontiguousarray(self.features[idx[order], vidx[order]][inv])).float()]


def _module_digest(mod: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for k, v in sorted(mod.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().float().cpu().numpy().tobytes())
    return h.hexdigest()[:12]


@torch.no_grad()
def build_fused_cache(m: LightingModel, trunk: TrunkCache, batch: int = 32, progress: bool = True) -> FusedCache:
    """Run the model's (frozen from here on) fusion over every cached trunk feature; resumable, keyed by its weights."""
    fusion = m.estimator.backbone.fusion
    fusion.eval()
    path = trunk.path / f"fused_{_module_digest(fusion)}.npy"
    prog = path.with_suffix(".json")
    N, V = trunk.n, len(trunk.variants)
    C = m.estimator.backbone.out_channels
    done = json.loads(prog.read_text())["done"] if prog.exists() and path.exists() else 0
    if done < N:
        out = np.lib.format.open_memmap(path, mode="r+" if done else "w+", dtype=np.float16, shape=(N, V, C, 30, 40))
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=N, initial=done, desc="fused cache", unit="sample")
        per = max(1, batch // V)
        for s in range(done, N, per):
            idx = np.arange(s, min(N, s + per))
            ii, vv = np.repeat(idx, V), np.tile(np.arange(V), len(idx))
            F_global = fusion(trunk.take(ii, vv))
            out[idx] = F_global.view(len(idx), V, C, 30, 40).half().numpy()
            out.flush()
            prog.write_text(json.dumps({"done": int(idx[-1]) + 1, "n": N}))
            if bar is not None:
                bar.update(len(idx))
        if bar is not None:
            bar.close()
        del out
    return FusedCache(trunk, path)
