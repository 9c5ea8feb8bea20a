"""The checkpoint format of SPEC §6: one .pt file readable with ``torch.load(path, weights_only=True)``."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import torch

from model.errors import CheckpointError

__all__ = ["FORMAT", "FORMAT_VERSION", "save_checkpoint", "load_checkpoint", "file_sha256"]

FORMAT = "urbanlight-checkpoint"
FORMAT_VERSION = 1


def save_checkpoint(path: str | os.PathLike, config: dict, state_dicts: dict[str, dict], meta: dict) -> None:
    """Write {format, format_version, config, state_dicts, meta} atomically (tmp file + rename).

    ``config`` and ``meta`` must hold plain types only (str, int, float, bool, None, lists, dicts).
    """
    _check_plain(config, "config")
    _check_plain(meta, "meta")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    obj = {"format": FORMAT, "format_version": FORMAT_VERSION, "config": config,
           "state_dicts": {k: {n: t.detach().cpu().contiguous() for n, t in sd.items()} for k, sd in state_dicts.items()},
           "meta": meta}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


_PLAIN = (str, int, float, bool, type(None), torch.Tensor)


def _check_plain(x, where: str) -> None:
    """Raise TypeError naming the first value that ``torch.load(weights_only=True)`` could not read back."""
    if isinstance(x, dict):
        for k, v in x.items():
            if not isinstance(k, (str, int)):
                raise TypeError(f"checkpoint {where}: key {k!r} must be a str or int, got {type(k).__name__}")
            _check_plain(v, f"{where}[{k!r}]")
    elif isinstance(x, (list, tuple)):
        for i, v in enumerate(x):
            _check_plain(v, f"{where}[{i}]")
    elif not isinstance(x, _PLAIN) or type(x).__module__ == "numpy":
        raise TypeError(f"checkpoint {where}: {type(x).__module__}.{type(x).__name__} is not a plain type "
                        "(str, int, float, bool, None, list, dict); convert it (e.g. float(x), x.tolist(), str(x))")


def load_checkpoint(path: str | os.PathLike, required: tuple[str, ...] = ()) -> dict:
    """Read and validate a checkpoint; raise CheckpointError naming what is wrong.

    Args:
        path: the .pt file.
        required: network names that must be present in ``state_dicts``.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # corrupt zip, truncated file, pickled objects that weights_only refuses
        raise CheckpointError(f"{path}: not a readable urbanlight checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an urbanlight checkpoint (missing format={FORMAT!r})")
    if obj.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: format_version {obj.get('format_version')!r}, this code reads {FORMAT_VERSION}")
    for key in ("config", "state_dicts", "meta"):
        if not isinstance(obj.get(key), dict):
            raise CheckpointError(f"{path}: field {key!r} missing or not a dict")
    for name, sd in obj["state_dicts"].items():
        if not isinstance(sd, dict) or not all(isinstance(k, str) and isinstance(t, torch.Tensor)
                                               for k, t in sd.items()):
            raise CheckpointError(f"{path}: state_dicts[{name!r}] is not a dict of tensors")
    missing = [n for n in required if n not in obj["state_dicts"]]
    if missing:
        raise CheckpointError(f"{path}: state_dicts lack networks {missing}")
    return obj


def file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
