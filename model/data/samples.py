"""Training data: the sample layout of SPEC §3 packed into memory-mapped arrays, and dome shards for stage 1.

A dataset directory holds one sub-directory per sample (photo-only sets: no probes, packed with P = 0) (``image.png``, ``sky.exr``, ``local_{i}.exr``,
``local_{i}_mask.png``, ``visibility.png``, ``meta.json``). :func:`pack` converts the finished samples into a
cache of flat arrays (float16 HDR clipped to H_MAX, uint8 images and masks) so that a training step reads
memory, not files; it is rebuilt when the set of finished samples changes, copying the rows it shares with the
earlier pack of the same directory, and a new pack removes the packs it supersedes.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from model.exr import read_exr
from model.lighting.frame import elaz_to_dir
from model.lighting.tonemap import H_MAX
from model.splits import HELDOUT_SCENES, VALIDATION_SPLITS, reserved_split

__all__ = ["list_samples", "read_meta", "PackedDataset", "pack", "DomeSource", "N_PROBES"]

N_PROBES = 4
"""Probes per sample used in training (the generator writes at least 4)."""
F16_MAX = min(H_MAX, 65000.0)


def read_meta(d: Path) -> dict:
    return json.loads((Path(d) / "meta.json").read_text())


def list_samples(root: Path) -> list[Path]:
    """Finished sample directories (those with a meta.json), sorted by name."""
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted(p.parent for p in root.glob("*/meta.json"))


def sun_dir_from_meta(meta: dict) -> np.ndarray:
    s = meta.get("sun")
    if not meta.get("sunny") or not s:
        return np.array([0.0, 0.0, 1.0], dtype=np.float32)
    d = elaz_to_dir(torch.tensor(math.radians(s["elevation_deg"])), torch.tensor(math.radians(s["azimuth_deg"])))
    return d.numpy().astype(np.float32)


def _is_photo_only(d: Path) -> bool:
    """A photo-only sample (SPEC §3): image, sky dome, visibility and meta, no probes."""
    m = read_meta(d)
    return m.get("kind") == "photo" or not m.get("pixels")


def _f16(x: np.ndarray) -> np.ndarray:
    return np.clip(np.nan_to_num(x, nan=0.0), 0.0, F16_MAX).astype(np.float16)


@dataclass
class PackedDataset:
    """Memory-mapped arrays of a packed dataset (channels last as stored; see :meth:`batch`)."""

    root: Path
    names: list[str]
    image: np.ndarray  # (N, 240, 320, 3) uint8
    sky: np.ndarray  # (N, 32, 128, 3) float16
    local: np.ndarray  # (N, P, 64, 128, 3) float16
    mask: np.ndarray  # (N, P, 64, 128) uint8 (0/1)
    vis: np.ndarray  # (N, 240, 320) uint8 (0/1)
    pixels: np.ndarray  # (N, P, 2) int
    pixel_vis: np.ndarray  # (N, P) bool
    sun_dir: np.ndarray  # (N, 3)
    sunny: np.ndarray  # (N,) bool
    scene_id: np.ndarray  # (N,) int64
    exposure: np.ndarray  # (N,)

    def __len__(self) -> int:
        return len(self.names)

    def pair_groups(self) -> list[list[int]]:
        """Indices of samples sharing a scene (the same pixels under different lightings), groups of size >= 2."""
        groups: dict[int, list[int]] = {}
        for i, s in enumerate(self.scene_id.tolist()):
            groups.setdefault(int(s), []).append(i)
        return [g for g in groups.values() if len(g) >= 2]

    def batch(self, idx, device="cpu") -> dict[str, torch.Tensor]:
        """Tensors for sample indices ``idx`` (channels first, float32)."""
        idx = np.asarray(idx)
        order = np.argsort(idx)
        inv = np.argsort(order)
        sidx = idx[order]  # memmaps prefer sorted access

        def take(a, dtype=torch.float32):
            return torch.from_numpy(np.ascontiguousarray(a[sidx][inv])).to(device=device, dtype=dtype)

        out = {
            "image": take(self.image).permute(0, 3, 1, 2) / 255.0,
            "sky": take(self.sky).permute(0, 3, 1, 2),
            "local": take(self.local).permute(0, 1, 4, 2, 3),
            "mask": take(self.mask)[:, :, None],
            "vis": take(self.vis)[:, None],
            "pixels": take(self.pixels),
            "pixel_vis": take(self.pixel_vis),
            "sun_dir": take(self.sun_dir),
            "sunny": take(self.sunny, torch.bool),
            "index": torch.from_numpy(idx.astype(np.int64)),
        }
        return out


def _pack_key(names: list[str]) -> str:
    return hashlib.sha256("\n".join(names).encode()).hexdigest()[:16]


_PACK_DIR = re.compile(r"[0-9a-f]{16}")


def _complete_packs(cache_root: Path, probes: int) -> list[tuple[Path, list[str]]]:
    """The finished packs under ``cache_root`` (16-hex directories with ``done.json``) with ``probes`` probes a
    sample: (directory, sample names)."""
    out = []
    if not cache_root.is_dir():
        return out
    for d in sorted(cache_root.iterdir()):
        if not (_PACK_DIR.fullmatch(d.name) and (d / "done.json").is_file()):
            continue
        try:
            info = json.loads((d / "done.json").read_text())
        except (OSError, ValueError):
            continue
        if int(info.get("probes", N_PROBES)) == probes and isinstance(info.get("names"), list):
            out.append((d, info["names"]))
    return out


def _copy_rows(src: Path, src_names: list[str], names: list[str], arrs: dict, small: dict) -> np.ndarray:
    """Copy into ``arrs``/``small`` the rows of the finished pack ``src`` whose sample names are in ``names``;
    returns a bool mask over ``names`` of the rows copied."""
    where = {n: j for j, n in enumerate(src_names)}
    dst = np.array([i for i, n in enumerate(names) if n in where], dtype=np.int64)
    got = np.zeros(len(names), bool)
    if not len(dst):
        return got
    srcj = np.array([where[names[i]] for i in dst], dtype=np.int64)
    try:
        old_small = np.load(src / "small.npz")
        old = {k: np.load(src / f"{k}.npy", mmap_mode="r") for k, a in arrs.items() if a.size}
    except (OSError, ValueError):
        return got
    if set(small) - set(old_small.files) or any(old[k].shape[1:] != arrs[k].shape[1:] for k in old):
        return got  # an older layout: read everything from the files
    for k, o in old.items():
        for c in range(0, len(dst), 256):  # bounded memory; both sides in sample order
            arrs[k][dst[c:c + 256]] = o[srcj[c:c + 256]]
    for k in small:
        small[k][dst] = old_small[k][srcj]
    got[dst] = True
    return got


def pack(root: Path, cache: Path | None = None, limit: int | None = None, progress: bool = True,
         allow_reserved: bool = False) -> PackedDataset:
    """Pack the finished samples of ``root`` into ``cache`` (default ``root/.packed``) and memory-map them.

    A new pack copies the rows of the samples it shares with the finished pack under ``cache`` that holds most of
    them (a tool that rewrites samples in place removes ``.packed``), reads the others from their files, and then
    removes the finished packs whose samples it all holds (a process that has one memory-mapped keeps reading it).

    Samples of the scenes reserved for evaluation (:data:`HELDOUT_SCENES`, :data:`VALIDATION_SPLITS`) are left out
    with a warning, unless ``allow_reserved`` (a dataset that is not ours, whose names only look like seeds)."""
    root = Path(root)
    dirs = list_samples(root)
    if not allow_reserved:
        kept = [d for d in dirs if reserved_split(d.name) is None]
        if len(kept) < len(dirs):
            import warnings

            warnings.warn(f"{root}: {len(dirs) - len(kept)} samples of scenes reserved for evaluation "
                          f"(held-out {HELDOUT_SCENES}, validation {list(VALIDATION_SPLITS)}) left out of training",
                          stacklevel=2)
        dirs = kept
    if limit:
        dirs = dirs[:limit]
    if not dirs:
        raise FileNotFoundError(f"{root}: no finished samples (no */meta.json)")
    names = [d.name for d in dirs]
    cache_root = Path(cache or root / ".packed")
    cache = cache_root / _pack_key(names)
    done = cache / "done.json"
    if done.exists():
        P = int(json.loads(done.read_text()).get("probes", N_PROBES))
    else:
        photo = [_is_photo_only(d) for d in dirs]
        if any(photo) and not all(photo):
            raise ValueError(f"{root}: {sum(photo)} photo-only and {len(photo) - sum(photo)} full samples in one set; "
                             "photo-only samples belong in their own directory")
        P = 0 if all(photo) else N_PROBES
    N = len(dirs)
    shapes = {"image": ((N, 240, 320, 3), np.uint8), "sky": ((N, 32, 128, 3), np.float16),
              "local": ((N, P, 64, 128, 3), np.float16), "mask": ((N, P, 64, 128), np.uint8),
              "vis": ((N, 240, 320), np.uint8)}
    if not done.exists():
        cache.mkdir(parents=True, exist_ok=True)
        arrs = {k: (np.lib.format.open_memmap(cache / f"{k}.npy", mode="w+", dtype=dt, shape=sh) if np.prod(sh)
                    else np.zeros(sh, dt)) for k, (sh, dt) in shapes.items()}
        small = {"pixels": np.zeros((N, P, 2), np.int64), "pixel_vis": np.zeros((N, P), bool),
                 "sun_dir": np.zeros((N, 3), np.float32), "sunny": np.zeros(N, bool),
                 "scene_id": np.zeros(N, np.int64), "exposure": np.zeros(N, np.float32)}
        earlier = [(d, n) for d, n in _complete_packs(cache_root, P) if d != cache]
        want = set(names)
        src = max(earlier, key=lambda e: len(want.intersection(e[1])), default=None)
        copied = _copy_rows(src[0], src[1], names, arrs, small) if src else np.zeros(N, bool)
        todo = [(i, d) for i, d in enumerate(dirs) if not copied[i]]
        it = todo
        if progress:
            from tqdm import tqdm

            it = tqdm(todo, desc=f"pack {root.name}" + (f" ({int(copied.sum())} copied)" if copied.any() else ""),
                      unit="sample")
        for i, d in it:
            m = read_meta(d)
            arrs["image"][i] = np.asarray(Image.open(d / "image.png").convert("RGB"))
            arrs["sky"][i] = _f16(read_exr(d / "sky.exr"))
            for j in range(P):
                arrs["local"][i, j] = _f16(read_exr(d / f"local_{j}.exr"))
                mp = d / f"local_{j}_mask.png"
                arrs["mask"][i, j] = (np.asarray(Image.open(mp).convert("L")) > 127) if mp.exists() else 0
            vp = d / "visibility.png"
            arrs["vis"][i] = (np.asarray(Image.open(vp).convert("L")) > 127) if vp.exists() else 0
            small["pixels"][i] = np.asarray(m["pixels"][:P], dtype=np.int64).reshape(P, 2)
            small["pixel_vis"][i] = np.asarray(m.get("pixel_sun_visible", [False] * P)[:P], dtype=bool)
            small["sun_dir"][i] = sun_dir_from_meta(m)
            small["sunny"][i] = bool(m.get("sunny"))
            small["scene_id"][i] = int(m.get("scene_id", i))
            small["exposure"][i] = float(m.get("exposure_k", 1.0))
        for k, a in arrs.items():
            if isinstance(a, np.memmap):
                a.flush()
            else:  # an empty array (photo-only: no probes) cannot be memory-mapped
                np.save(cache / f"{k}.npy", a)
        np.savez(cache / "small.npz", **small)
        done.write_text(json.dumps({"root": str(root), "names": names, "probes": P}))
        for d, old_names in earlier:  # superseded: every sample they hold is in this pack
            if want.issuperset(old_names):
                shutil.rmtree(d, ignore_errors=True)
    small = np.load(cache / "small.npz")
    mm = {k: np.load(cache / f"{k}.npy", mmap_mode="r" if np.prod(sh) else None) for k, (sh, _) in shapes.items()}
    return PackedDataset(root=root, names=names, **mm, **{k: small[k] for k in small.files})


class DomeSource:
    """Sky domes for stage 1: npz shards written by ``python -m model.synth domes`` (``dome`` (N,3,32,128),
    ``sun_dir`` (N,3), ``sunny`` (N,)), optionally mixed with the sky domes of scene samples."""

    def __init__(self, shard_dir: Path | None = None, packed: PackedDataset | None = None):
        domes, dirs, sunny = [], [], []
        if shard_dir is not None and Path(shard_dir).is_dir():
            for f in sorted(Path(shard_dir).glob("*.npz")):
                z = np.load(f)
                domes.append(_f16(z["dome"]))
                dirs.append(z["sun_dir"].astype(np.float32))
                sunny.append(z["sunny"].astype(bool))
        self.n_generator = sum(len(x) for x in domes)  # the first domes are the generator's, the scene samples' follow
        if packed is not None:
            domes.append(np.ascontiguousarray(packed.sky).transpose(0, 3, 1, 2))
            dirs.append(packed.sun_dir)
            sunny.append(packed.sunny)
        if not domes:
            raise FileNotFoundError(f"no sky domes: no *.npz shards in {shard_dir} and no packed scene data")
        self.dome = np.concatenate(domes)
        self.sun_dir = np.concatenate(dirs)
        self.sunny = np.concatenate(sunny)

    def __len__(self) -> int:
        return len(self.dome)

    def batch(self, idx, device="cpu") -> dict[str, torch.Tensor]:
        idx = np.asarray(idx)
        return {"dome": torch.from_numpy(self.dome[idx].astype(np.float32)).to(device),
                "sun_dir": torch.from_numpy(self.sun_dir[idx]).to(device),
                "sunny": torch.from_numpy(self.sunny[idx]).to(device)}
