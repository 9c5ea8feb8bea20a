"""Clean-photo study: the generator's denoised photos against high-spp references of the same views.

``python -m model.synth denoise-study --seeds A:B`` renders each scene's photo at ``--ref-spp`` (no denoiser) and at
every candidate quality, and reports the mean absolute relative error in linear RGB over the whole photo, over its
sun-lit surfaces and over its shadowed ones (SPEC §3 "Clean photos"; the data issue's criterion (a)).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

__all__ = ["denoise_study"]


def denoise_study(seeds, candidates: dict, ref_spp: int = 1024, threads: int | None = None, log=print,
                  rows_file: Path | None = None) -> dict:
    """{candidate: {mare, mare_sun, mare_shadow, seconds}} averaged over ``seeds``, plus per-scene rows.

    ``rows_file`` (JSON lines) keeps each finished scene, so an interrupted study resumes where it stopped."""
    from model.synth.denoise import relative_error
    from model.synth.generate import GenConfig, render_scene
    from model.synth.render import Quality, Renderer, get_quality

    R = Renderer("clean", threads=threads, n_probes=4)
    ref_q = Quality(int(ref_spp), 4, get_quality("clean").max_depth)
    rows = []
    if rows_file is not None and Path(rows_file).is_file():
        done = [json.loads(x) for x in Path(rows_file).read_text().splitlines() if x.strip()]
        rows = [r for r in done if r["seed"] in set(int(s) for s in seeds) and all(c in r for c in candidates)]
    finished = {r["seed"] for r in rows}
    for seed in seeds:
        if int(seed) in finished:
            continue
        t = time.time()
        ref = render_scene(R, seed, GenConfig(quality=ref_q, lightings=1, photo_only=True))[0]
        row = {"seed": int(seed), "condition": ref["meta"]["condition"], "ref_seconds": time.time() - t}
        lit = (ref["visibility"] > 0.5) & ref["_hit"]
        shadow = ~(ref["visibility"] > 0.5) & ref["_hit"]
        for name, q in candidates.items():
            t = time.time()
            smp = render_scene(R, seed, GenConfig(quality=q, lightings=1, photo_only=True))[0]
            row[name] = {"mare": relative_error(smp["_linear"], ref["_linear"]),
                         "mare_sun": relative_error(smp["_linear"], ref["_linear"], lit) if lit.sum() > 200 else None,
                         "mare_shadow": relative_error(smp["_linear"], ref["_linear"], shadow)
                         if shadow.sum() > 200 else None,
                         "seconds": time.time() - t}
        rows.append(row)
        log(json.dumps(row))
        if rows_file is not None:
            with open(rows_file, "a") as f:
                f.write(json.dumps(row) + "\n")
    rows.sort(key=lambda r: r["seed"])
    summary = {}
    for name in candidates:
        def mean(key):
            v = [r[name][key] for r in rows if r[name][key] is not None]
            return float(np.mean(v)) if v else None
        summary[name] = {k: mean(k) for k in ("mare", "mare_sun", "mare_shadow", "seconds")}
    return {"ref_spp": int(ref_spp), "seeds": [int(s) for s in seeds], "summary": summary, "rows": rows}


def main_study(a) -> int:
    from model.synth.render import QUALITIES, Quality

    cands = {"clean": QUALITIES["clean"], "clean-8spp": Quality(8, 16, 3, denoise=True),
             "noisy-16spp": Quality(16, 16, 3)}
    seeds = range(*(int(v) for v in a.seeds.split(":")))
    rows_file = Path(a.json).with_suffix(".rows.jsonl") if a.json else None
    out = denoise_study(seeds, cands, a.ref_spp, a.threads, rows_file=rows_file)
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    print(json.dumps(out["summary"], indent=1))
    return 0
