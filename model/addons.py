"""Add-on weights beside a main checkpoint: the ``Ours_SH`` head (``NAME-sh.pt`` next to ``NAME.pt``).

An add-on is a SPEC §6 checkpoint file (``torch.load(weights_only=True)``) whose ``config`` says what it is
(``addon = "sh_head"``), which main checkpoint's features it was trained on (``base.sha256``, and
``base.features_sha256``: a digest of just the networks that make its input, the backbone and the local feature
extractor) and the head's constructor arguments; ``state_dicts`` holds the one network ``sh_head``. It stays a
separate file so that the main file keeps under the 25 MB limit and can be retrained without it. A head trained on
another model's features would give nonsense, so loading refuses a model whose feature networks differ (files
without ``features_sha256``: whose checkpoint hash differs). Retraining only the global heads keeps the add-on valid.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import torch

from model.checkpoint import file_sha256, load_checkpoint, save_checkpoint
from model.errors import CheckpointError
from model.facade import LightingModel
from model.nets.sh_head import LOCAL_CLIP, SKY_CLIP, SHHead

__all__ = ["SH_ADDON", "sh_addon_path", "save_sh_head", "load_sh_head", "local_patch_features", "features_digest"]

SH_ADDON = "sh_head"


def local_patch_features(m: LightingModel) -> int:
    """Input size of a head on the model's 3×3 F_local patches (9·C')."""
    return m.estimator.local_code_head.in_features


def features_digest(m: LightingModel) -> str:
    """sha256 of the weights the SH head's input depends on: the estimator's backbone and local feature extractor
    (names, shapes and values), after the name of the patch rule, ``centred`` (SPEC §2.4)."""
    h = hashlib.sha256(b"centred")
    for part in ("backbone", "local_feature"):
        for k, v in sorted(getattr(m.estimator, part).state_dict().items()):
            t = v.detach().cpu().contiguous()
            h.update(f"{part}.{k}:{tuple(t.shape)}:{t.dtype}".encode())
            h.update(t.view(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def sh_addon_path(weights: str | Path | None) -> Path | None:
    """Where the SH add-on of a main checkpoint lives: ``NAME-sh.pt`` beside ``NAME.pt`` (None for random weights)."""
    if weights is None:
        from model.facade import DEFAULT_WEIGHTS

        weights = DEFAULT_WEIGHTS
    p = Path(weights)
    return p.with_name(f"{p.stem}-sh.pt")


def save_sh_head(path: str | Path, head: SHHead, base: LightingModel, meta: dict | None = None) -> None:
    """Write the add-on file for ``head`` trained on the features of ``base``."""
    config = {"addon": SH_ADDON, "head": head.config, "domain": "log", "local_clip": LOCAL_CLIP, "sky_clip": SKY_CLIP,
              "base": {"preset": base.preset, "sha256": base.sha256, "name": base.identity["name"],
                       "features_sha256": features_digest(base)}}
    save_checkpoint(path, config, {SH_ADDON: head.state_dict()}, dict(meta or {}))


def load_sh_head(path: str | Path, m: LightingModel) -> tuple[SHHead, dict]:
    """The SH head of an add-on file for model ``m`` and its info (config + meta); refuses a mismatched file."""
    path = Path(path)
    ck = load_checkpoint(path, required=(SH_ADDON,))
    cfg = ck["config"]
    if cfg.get("addon") != SH_ADDON:
        raise CheckpointError(f"{path}: not an SH-head add-on (config.addon = {cfg.get('addon')!r})")
    base = cfg.get("base") or {}
    if base.get("features_sha256"):
        if base["features_sha256"] != features_digest(m):
            raise CheckpointError(f"{path}: trained on other backbone / local-feature weights than the model's "
                                  f"(retrain it: python -m model.train finetune --preset sh-head)")
    elif base.get("sha256") and m.sha256 and base["sha256"] != m.sha256:
        raise CheckpointError(f"{path}: trained on the features of checkpoint {base['sha256'][:12]}…, but the model "
                              f"is {m.sha256[:12]}… (retrain it: python -m model.train finetune --preset sh-head)")
    try:
        head = SHHead(**cfg["head"])
    except Exception as e:
        raise CheckpointError(f"{path}: bad SH-head config ({type(e).__name__}: {e})") from None
    if head.in_features != local_patch_features(m):
        raise CheckpointError(f"{path}: head takes {head.in_features} features, the model's patches have "
                              f"{local_patch_features(m)} (preset {m.preset!r})")
    try:
        head.load_state_dict(ck["state_dicts"][SH_ADDON], strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{path}: SH-head weights do not match its config: {str(e).splitlines()[0]}") from None
    head.eval().requires_grad_(False)
    info = {"path": str(path), "sha256": file_sha256(path), "config": cfg, "meta": ck["meta"]}
    return head.to(m.device), info
