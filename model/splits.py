"""Scene seeds reserved for evaluation, shared by the data generator, training and evaluation (no torch import).

Held-out (SPEC §4) and validation scenes are rendered into their own directories; training packs leave them out
(:func:`model.data.samples.pack`) and ``python -m model.synth generate`` skips them when it writes a training set.
"""

from __future__ import annotations

__all__ = ["VAL_OOD_SCENES", "TEST_OOD_SCENES", "OOD_SPLITS", "domain_of", "HELDOUT_SCENES", "VALIDATION_SCENES", "VALIDATION_SCENES_S9", "VALIDATION_SPLITS", "scene_of",
           "reserved_split", "reserved_seed"]

HELDOUT_SCENES = (1_000_000, 1_000_500)
"""Scene seeds [a, b) of the held-out set (SPEC §4): evaluated once per release, never trained on."""
VALIDATION_SCENES = (1576, 1826)
"""Scene seeds [a, b) kept for model selection: val_s5 (1576-1725, default quality) and val_std (1726-1825,
standard quality) are rendered from them; no training set may hold them, or the choices made on them are biased.
(v4's sun-position, visibility and fusion networks were trained before 1726-1825 were reserved, on scenes 0-1575
and 1726-2701: val_std is no validation split for them, see :mod:`model.provenance`.)"""
VALIDATION_SCENES_S9 = (8523, 8723)
"""Scene seeds [a, b) of val_s9 (standard quality, 400 photos; session 9): rendered into the training directory
and then kept out, as no network of v7 had trained on them."""
VAL_OOD_SCENES = (2_000_000, 2_000_300)
"""Scene seeds [a, b) of ``val_ood``: rendered in the out-of-domain settings (model.synth: the CIE sky model, the
filmic tone curve, the repainted material set and the alley layout, none of which training sees); for model choices."""
TEST_OOD_SCENES = (2_000_300, 2_000_600)
"""Scene seeds [a, b) of ``test_ood``: the same settings as ``val_ood``; looked at once per shipped version."""
OOD_SPLITS = {"val_ood": VAL_OOD_SCENES, "test_ood": TEST_OOD_SCENES}
VALIDATION_SPLITS = (VALIDATION_SCENES, VALIDATION_SCENES_S9, VAL_OOD_SCENES)
"""Every scene range [a, b) reserved for model selection."""


def domain_of(seed: int) -> str:
    """"ood" for the scene seeds of the out-of-domain sets (they always render in the reserved settings), else
    "train" (the training domain: training, validation and held-out scenes)."""
    return "ood" if any(a <= int(seed) < b for a, b in OOD_SPLITS.values()) else "train"


def reserved_seed(seed: int) -> str | None:
    """"held-out" or "validation" when scene ``seed`` is reserved for evaluation, else None."""
    for split, (a, b) in (("held-out", HELDOUT_SCENES), ("held-out", TEST_OOD_SCENES),
                          *(("validation", r) for r in VALIDATION_SPLITS)):
        if a <= int(seed) < b:
            return split
    return None


def scene_of(name: str) -> int | None:
    """Scene seed from a sample directory name ``{seed:07d}_{lighting}``; None for other names."""
    head = str(name).split("_", 1)[0]
    return int(head) if head.isdigit() else None


def reserved_split(name: str) -> str | None:
    """"held-out" or "validation" when the sample's scene is reserved for evaluation, else None."""
    s = scene_of(name)
    return None if s is None else reserved_seed(s)
