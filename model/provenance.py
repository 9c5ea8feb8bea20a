"""Which scenes a model was trained on, and whether an evaluation looks at any of them.

Every training stage records its data in ``meta["stages"][stage]["data"]`` (``model.train.cli``): the directory,
the number of samples, the first and last sample names and, since session 9, ``scenes``: the scene ids as sorted
inclusive ranges ``[[a, b], ...]``. A validation split is only a validation split for the networks that did not
train on its scenes; the same scene rendered again (another machine, another quality) is still the same layout,
lighting seed and sun, and a head that saw it can recall it. :func:`training_overlap` counts, per stage, the
evaluated samples whose scene a stage trained on, so ``python -m model.eval`` can say so beside its figures.

Records without ``scenes`` (stages trained before it was recorded) are listed as ``unknown`` with the range of
their first and last names, which is an upper bound, not the set: a stage's data could leave scenes out.
"""

from __future__ import annotations

import bisect

from model.splits import scene_of

__all__ = ["scene_ranges", "in_ranges", "training_overlap"]


def scene_ranges(values) -> list[list[int]]:
    """Sorted inclusive ranges ``[[a, b], ...]`` covering the distinct integers of ``values`` (None skipped)."""
    out: list[list[int]] = []
    for s in sorted({int(v) for v in values if v is not None}):
        if out and s == out[-1][1] + 1:
            out[-1][1] = s
        else:
            out.append([s, s])
    return out


def in_ranges(x: int, ranges: list[list[int]]) -> bool:
    """Whether ``x`` lies in one of the sorted, disjoint inclusive ``ranges``."""
    i = bisect.bisect_right([r[0] for r in ranges], x) - 1
    return i >= 0 and ranges[i][0] <= x <= ranges[i][1]


def training_overlap(stages: dict, scene_ids: list[int | None]) -> dict:
    """Per training stage, how many of the evaluated samples (their ``scene_ids``; None = unknown) are of scenes it
    trained on.

    Returns:
        ``{"stages": {stage: n_overlapping}}`` for the stages with at least one, ``"n_samples"`` (with a known
        scene id), ``"unknown"``: ``{stage: [first_scene, last_scene]}`` for records without ``scenes`` whose
        name range contains an evaluated scene (the overlap cannot be told).
    """
    ids = [int(s) for s in scene_ids if s is not None]
    hit: dict[str, int] = {}
    unknown: dict[str, list[int]] = {}
    for stage, rec in (stages or {}).items():
        data = (rec or {}).get("data") if isinstance(rec, dict) else None
        if not isinstance(data, dict):
            continue
        ranges = data.get("scenes")
        if isinstance(ranges, list):
            n = sum(in_ranges(s, ranges) for s in ids)
            if n:
                hit[stage] = n
            continue
        a, b = scene_of(str(data.get("first", ""))), scene_of(str(data.get("last", "")))
        if a is not None and b is not None and any(a <= s <= b for s in ids):
            unknown[stage] = [a, b]
    return {"n_samples": len(ids), "stages": hit, "unknown": unknown}
