"""``python -m model.train``: the three-stage pipeline, resumable, one run directory under $URBANLIGHT_HOME/runs.

    python -m model.train stage1 --run small-v1 --preset small --domes DIR [--data DIR] [--steps N]
    python -m model.train stage1d --run small-v1 --domes DIR [--data DIR]   (D_sun alone, for the measured sun energy)
    python -m model.train stage2 --run small-v1 --data DIR
    python -m model.train stage3g --run small-v1 --data DIR   (frozen pretrained trunk only: global heads on cached features)
    python -m model.train stage3 --run small-v1 --data DIR
    python -m model.train stage3t --run small-v1 --data DIR   (stage 3 with the frozen pretrained trunk fine-tuned too: a GPU)
    python -m model.train stage3h --run small-v1 --data DIR   (after stage3: global heads only, on cached F_global)
    python -m model.train stage3s --run small-v1 --data DIR   (a fresh "compact" sun-position head alone, on cached F_global)
    python -m model.train stage3e --run small-v1 --data DIR   (the sun-code head alone, with the measured sun energy)
    python -m model.train stage3v --run small-v1 --data DIR   (the visibility head alone, on cached F_global)
    python -m model.train stage3i --run small-v1 --data DIR   (the explicit sun-irradiance head, on cached F_global)
    python -m model.train all    --run small-v1 --preset small --domes DIR --data DIR
    python -m model.train export --run small-v1 --out model/weights/urbanlight-small.pt

Each stage starts from the run's ``model.pt`` (a SPEC §6 checkpoint that accumulates the stages' networks and,
in ``meta.stages``, their steps, wall time and samples/s) and resumes from its ``{stage}.state.pt``.
``--dry-run`` runs 2 steps on whatever data is given (or on random tensors) to check a single pass.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from model.facade import LightingModel
from model.nets import build_info_encoders
from model.provenance import scene_ranges
from model.redact import redact_meta
from model.runtime import cpu_info
from model.train import stages as S
from model.train.config import stage_config, to_dict
from model.data.samples import DomeSource, pack
from model.train.loop import dist_setup, dist_teardown, is_main, train_loop
from model.data.paths import runs_dir

__all__ = ["main"]


def _overrides(args) -> dict:
    o = {}
    for k in ("steps", "batch", "lr", "precision", "ckpt_minutes", "seed"):
        v = getattr(args, k, None)
        if v is not None:
            o[k] = v
    if args.dry_run:
        o.update(steps=2, batch=min(o.get("batch", 4), 4), log_every=1)
    for kv in args.set or []:
        k, _, v = kv.partition("=")
        o[k] = json.loads(v)
    return o


def _load_run_model(run: Path, preset: str | None, seed: int, backbone: str | None = None,
                    start_from: str | None = None) -> LightingModel:
    path = run / "model.pt"
    if path.exists():
        m = LightingModel.load(path)
        if preset and m.preset != preset:
            raise SystemExit(f"{path} holds preset {m.preset!r}, not {preset!r}; use another --run")
        return m
    if start_from:  # a new run that continues from trained weights (its stages' records come along)
        src = None if start_from == "default" else Path(start_from)
        if src is not None and not src.is_file():
            raise SystemExit(f"--from {start_from}: no such weights file")
        m = LightingModel.load(src)
        if preset and m.preset != preset:
            raise SystemExit(f"--from {start_from} holds preset {m.preset!r}, not {preset!r}")
        m.meta.setdefault("stages", {})
        m.meta["started_from"] = str(src or "default (the shipped weights)")
        return m
    if not preset:
        raise SystemExit(f"{path} does not exist: start with stage1 and --preset")
    over = {"estimator": {"backbone": backbone}} if backbone else {}
    m = LightingModel.build(preset, seed=seed, **over)
    m.meta = {"name": f"urbanlight-{preset}", "preset": preset, "backbone": m.cfg.estimator.backbone, "stages": {}}
    return m


def _save_run_model(m: LightingModel, run: Path, stage: str, summary: dict, extra: dict) -> None:
    if not is_main():
        return
    m.meta.setdefault("stages", {})[stage] = {**summary, **extra}
    m.meta["random_weights"] = False
    m.meta["machine"] = cpu_info()["model"]
    m.save(run / "model.pt")


def _stage_done(m: LightingModel, stage: str, steps: int) -> bool:
    st = m.meta.get("stages", {}).get(stage, {})
    return bool(st.get("done")) and st.get("steps", 0) >= steps


def _data_seeds(data) -> dict:
    """The record of a stage's data in its meta: with ``scenes`` (the scene ids as ranges), which
    ``python -m model.eval`` checks an evaluation's scenes against (:mod:`model.provenance`)."""
    return {"dir": str(data.root), "n": len(data), "first": data.names[0], "last": data.names[-1],
            "scenes": scene_ranges(data.scene_id.tolist())}


def cmd_stage1(args, m: LightingModel, run: Path) -> None:
    cfg = stage_config("stage1", **_overrides(args))
    packed = pack(Path(args.data)) if args.data else None
    domes = DomeSource(Path(args.domes) if args.domes else None, packed)
    info = build_info_encoders(m.cfg)
    mod = S.Stage1(m, info, cfg)
    for p in mod.parameters():
        p.requires_grad_(True)
    main_params = [p for n, p in mod.named_parameters() if not n.startswith(("sky_info", "sun_info"))]
    info_params = [p for n, p in mod.named_parameters() if n.startswith(("sky_info", "sun_info"))]
    groups = [{"params": main_params}, {"params": info_params, "lr": cfg.lr * cfg.info_lr_mult}]

    def batch_fn(g):
        idx = torch.randint(len(domes), (cfg.batch,), generator=g).numpy()
        return S.stage1_batch(domes.batch(idx), cfg, g)

    extra = {"config": to_dict(cfg), "domes": len(domes), "dome_dir": args.domes}
    summary = train_loop("stage1", mod, groups, batch_fn, cfg, run, args.device,
                         on_checkpoint=lambda step, s: _save_run_model(m, run, "stage1", s, extra),
                         max_minutes=args.max_minutes)
    _save_run_model(m, run, "stage1", summary, {**extra, "done": True})


def cmd_stage1d(args, m: LightingModel, run: Path) -> None:
    """D_sun alone, refitted for the measured sun energy (see ``Stage1SunDecoder``); needs stage 1's networks."""
    if "stage1" not in m.meta.get("stages", {}):
        raise SystemExit("stage1d refits the stage-1 sun decoder: run stage1 first")
    cfg = stage_config("stage1d", **_overrides(args))
    packed = pack(Path(args.data)) if args.data else None
    domes = DomeSource(Path(args.domes) if args.domes else None, packed)
    m.eval()
    for p in m.parameters():
        p.requires_grad_(False)
    if cfg.solid_angle_norm and not m.cfg.global_ae.sun_solid_angle_norm:
        import dataclasses

        m.cfg = dataclasses.replace(m.cfg, global_ae=dataclasses.replace(m.cfg.global_ae, sun_solid_angle_norm=True))
    mod = S.Stage1SunDecoder(m, cfg)
    mod.sun_decoder.requires_grad_(True)
    extra = {"config": to_dict(cfg), "domes": len(domes), "generator_domes": domes.n_generator,
             "dome_dir": args.domes, "data": _data_seeds(packed) if packed is not None else None}
    summary = train_loop("stage1d", mod, [{"params": list(mod.sun_decoder.parameters())}],
                         lambda g: S.stage1d_batch(domes, cfg, g), cfg, run, args.device,
                         on_checkpoint=lambda step, s: _save_run_model(m, run, "stage1d", s, extra),
                         max_minutes=args.max_minutes)
    _save_run_model(m, run, "stage1d", summary, {**extra, "done": True})


def _codes(m: LightingModel, run: Path, data, stage: str, local: bool = True) -> dict:
    """Code labels for ``data``, cached per (stage weights, dataset); without ``local`` only z_sky and z_sun
    (the global stages: z_local of every probe is most of the cost)."""
    key = f"{data.names[0]}-{data.names[-1]}-{len(data)}"
    path = run / f"codes_{key}.pt"
    stamp = json.dumps(m.meta.get("stages", {}).get(stage, {}).get("steps"))
    want_local = local and "stage2" in m.meta.get("stages", {})
    if path.exists():
        c = torch.load(path, weights_only=True)
        if c.get("stamp") == stamp and (not want_local or "z_local" in c):
            return c
    sky_clip = m.meta.get("stages", {}).get("stage1", {}).get("config", {}).get("sky_clip", 50.0)
    c = S.extract_global_codes(m, data, sky_clip=sky_clip)
    if want_local:
        local_clip = m.meta["stages"]["stage2"].get("config", {}).get("local_clip", 4.0)
        c["z_local"] = S.extract_local_codes(m, data, local_clip=local_clip)
    c["stamp"] = stamp
    if is_main():
        torch.save(c, path)
    return c


def cmd_stage2(args, m: LightingModel, run: Path) -> None:
    if "stage1" not in m.meta.get("stages", {}):
        raise SystemExit("stage2 needs the stage-1 networks: run stage1 first")
    cfg = stage_config("stage2", **_overrides(args))
    data = pack(Path(args.data))
    groups = data.pair_groups()
    if not groups:
        raise SystemExit(f"{args.data}: no scene rendered under two lightings (pairs needed for stage 2)")
    sky_clip = m.meta["stages"]["stage1"].get("config", {}).get("sky_clip", 50.0)
    mod = S.Stage2(m, cfg, sky_clip=sky_clip)
    for p in mod.parameters():
        p.requires_grad_(True)
    extra = {"config": to_dict(cfg), "data": _data_seeds(data), "pairs": len(groups)}
    summary = train_loop("stage2", mod, [{"params": list(mod.parameters())}],
                         lambda g: S.stage2_batch(data, groups, cfg, g), cfg, run, args.device,
                         on_checkpoint=lambda step, s: _save_run_model(m, run, "stage2", s, extra),
                         max_minutes=args.max_minutes)
    _save_run_model(m, run, "stage2", summary, {**extra, "done": True})


def cmd_stage3(args, m: LightingModel, run: Path, trunk: bool = False) -> None:
    """The full stage 3; with ``trunk`` (stage 3t) a frozen pretrained trunk is fine-tuned too, at a lower rate."""
    stage = "stage3t" if trunk else "stage3"
    if "stage2" not in m.meta.get("stages", {}):
        raise SystemExit(f"{stage} needs the stage-1 and stage-2 networks: run stage1 and stage2 first")
    est_cfg = m.cfg.estimator
    if trunk and (est_cfg.backbone != "effnet_lite0" or not est_cfg.freeze_backbone):
        raise SystemExit("stage3t fine-tunes a frozen pretrained trunk (--backbone effnet_lite0); this model's "
                         f"backbone ({est_cfg.backbone}, freeze_backbone={est_cfg.freeze_backbone}) trains in stage3")
    cfg = stage_config(stage, **_overrides(args))
    data = pack(Path(args.data))
    codes = _codes(m, run, data, "stage2")
    irradiance = None
    if cfg.w_irradiance and est_cfg.sun_irradiance_head:
        targets = S.sun_irradiance_targets(data, cfg.irradiance_eps)
        irradiance = (targets, S.irradiance_usable(data, targets, cfg.min_irradiance, cfg.irradiance_eps))
    st = m.meta["stages"]
    mod = S.Stage3(m, cfg, sky_clip=st["stage1"].get("config", {}).get("sky_clip", 50.0),
                   local_clip=st["stage2"].get("config", {}).get("local_clip", 4.0))
    for p in mod.parameters():
        p.requires_grad_(True)
    if trunk:
        m.estimator.backbone.unfreeze_trunk()
    mod.train()  # a frozen pretrained trunk switches its parameters off again here
    trunk_ids = {id(p) for p in m.estimator.backbone.trunk.parameters()} if trunk else set()
    params = [p for p in mod.parameters() if p.requires_grad and id(p) not in trunk_ids]
    groups = [{"params": params}]
    if trunk:
        groups.append({"params": list(m.estimator.backbone.trunk.parameters()), "lr": cfg.lr * cfg.trunk_lr_mult})
    extra = {"config": to_dict(cfg), "data": _data_seeds(data),
             "trainable_params": sum(p.numel() for grp in groups for p in grp["params"])}
    summary = train_loop(stage, mod, groups,
                         lambda g: S.stage3_batch(data, codes, cfg, g, irradiance), cfg, run, args.device,
                         on_checkpoint=lambda step, s: _save_run_model(m, run, stage, s, extra),
                         max_minutes=args.max_minutes)
    _save_run_model(m, run, stage, summary, {**extra, "done": True})


def _set_estimator_cfg(m: LightingModel, **changes):
    """Change fields of the model's estimator config (on the model and on its estimator); returns the new config."""
    import dataclasses

    est_cfg = dataclasses.replace(m.cfg.estimator, **changes)
    m.cfg = dataclasses.replace(m.cfg, estimator=est_cfg)
    m.estimator.cfg = est_cfg
    return est_cfg


def _check_cached_trunk(m: LightingModel, stage: str) -> None:
    """The cached-feature stages need the stage-1/2 networks and a frozen pretrained trunk."""
    if "stage2" not in m.meta.get("stages", {}):
        raise SystemExit(f"{stage} needs the stage-1 and stage-2 networks: run stage1 and stage2 first")
    if not m.cfg.estimator.freeze_backbone or m.cfg.estimator.backbone != "effnet_lite0":
        raise SystemExit(f"{stage} needs a frozen pretrained trunk (--backbone effnet_lite0 with freeze_backbone)")


def _feature_cache(m: LightingModel, data, n_shift: int, fused: bool):
    """The trunk-feature cache of ``data`` (clean and ``n_shift`` camera-shifted photos, each mirrored), built or
    resumed, and with ``fused`` its F_global cache; returns (cache, seconds it took)."""
    from model.train.trunk_cache import build_fused_cache, build_trunk_cache, default_variants

    sky_clip = m.meta["stages"]["stage1"].get("config", {}).get("sky_clip", 50.0)
    t0 = time.time()
    cache = build_trunk_cache(m, data, default_variants(n_shift), sky_clip=sky_clip)
    if fused:
        cache = build_fused_cache(m, cache)
    return cache, round(time.time() - t0, 1)


def set_sun_head(m: LightingModel, kind: str) -> None:
    """Replace the model's sun-position head by a freshly initialised one of ``kind`` (recorded in its config)."""
    from model.nets.estimator_net import SUN_POSITION_HEADS

    est_cfg = _set_estimator_cfg(m, sun_head=kind)
    est = m.estimator
    p = next(est.sun_position_head.parameters())
    est.sun_position_head = SUN_POSITION_HEADS[kind](est_cfg, est.backbone.out_channels, device=p.device,
                                                     dtype=p.dtype)


def cmd_stage3g(args, m: LightingModel, run: Path, heads_only: bool = False, part: str = "global") -> None:
    """The global heads and the fusion on cached frozen-trunk features (before the full stage 3); with
    ``heads_only`` (stage 3h, after it) the fusion is frozen too and its output is cached, so only the global heads
    train, several times faster per sample. ``part`` "sun" (stage 3s) or "vis" (stage 3v) trains that one head
    alone on the cached F_global; "suncode" (stage 3e) the sun-code head alone, with the sun-energy term."""
    stage = {"sun": "stage3s", "vis": "stage3v", "suncode": "stage3e"}.get(part) or ("stage3h" if heads_only else "stage3g")
    heads_only = heads_only or part != "global"

    _check_cached_trunk(m, stage)
    cfg = stage_config(stage, **_overrides(args))
    data = pack(Path(args.data))
    codes = _codes(m, run, data, "stage2", local=False) if part in ("global", "suncode") else None
    sky_clip = m.meta["stages"]["stage1"].get("config", {}).get("sky_clip", 50.0)
    cache, cache_s = _feature_cache(m, data, cfg.n_shift, fused=heads_only)
    if part == "sun" and cfg.new_head and m.cfg.estimator.sun_head != cfg.new_head:
        set_sun_head(m, cfg.new_head)  # a fresh head of that kind (a resumed run already has it)
    if part == "vis":
        mod = S.Stage3Vis(m, cfg)
        batch_fn = lambda g: S.stage3v_batch(data, cache, cfg, g)  # noqa: E731
    else:
        mod = S.Stage3Global(m, cfg, sky_clip=sky_clip, sun_only=part == "sun")
        batch_fn = lambda g: S.stage3g_batch(data, cache, codes, cfg, g)  # noqa: E731
    for p in mod.parameters():
        p.requires_grad_(part == "global")
    if part == "sun":
        mod.sun_position_head.requires_grad_(True)
    if part == "suncode":
        mod.sun_code_head.requires_grad_(True)
    if part == "vis":
        mod.visibility_head.requires_grad_(True)
    if heads_only and part == "global":
        mod.fusion.requires_grad_(False)
    params = [p for p in mod.parameters() if p.requires_grad]
    extra = {"config": to_dict(cfg), "data": _data_seeds(data), "variants": len(cache.variants),
             "trunk_cache": str(cache.path), "trunk_cache_s": cache_s,
             "trainable_params": sum(p.numel() for p in params)}
    summary = train_loop(stage, mod, [{"params": params}], batch_fn, cfg, run, args.device,
                         on_checkpoint=lambda step, s: _save_run_model(m, run, stage, s, extra),
                         max_minutes=args.max_minutes)
    _save_run_model(m, run, stage, summary, {**extra, "done": True})


def add_irradiance_head(m: LightingModel, mean_log: float) -> None:
    """Give the model a sun-irradiance head (recorded in its config): the sun-code head's layers copied, a new output
    layer (small weights, bias ``mean_log``, the training set's mean target)."""
    from model.nets.estimator_net import CodeHead

    est_cfg = _set_estimator_cfg(m, sun_irradiance_head=True)
    est = m.estimator
    p = next(est.sun_code_head.parameters())
    head = CodeHead(est_cfg, est.backbone.out_channels, 1, device=p.device, dtype=p.dtype)
    head.load_state_dict({k: v for k, v in est.sun_code_head.state_dict().items() if not k.startswith("layers.conv6.")},
                         strict=False)
    with torch.no_grad():
        head.layers.conv6.conv.weight.mul_(0.1)
        head.layers.conv6.conv.bias.fill_(float(mean_log))
    est.sun_irradiance_head = head


def cmd_stage3i(args, m: LightingModel, run: Path) -> None:
    """The explicit sun-irradiance head alone on the cached F_global of sunny photos (a fresh head on first run)."""
    _check_cached_trunk(m, "stage3i")
    cfg = stage_config("stage3i", **_overrides(args))
    data = pack(Path(args.data))
    targets = S.sun_irradiance_targets(data, cfg.eps)
    pool = np.nonzero(S.irradiance_usable(data, targets, cfg.min_irradiance, cfg.eps).numpy())[0]
    if not len(pool):
        raise SystemExit(f"{args.data}: no sunny photo with a measurable sun to train the irradiance head on")
    cache, cache_s = _feature_cache(m, data, cfg.n_shift, fused=True)
    if not m.cfg.estimator.sun_irradiance_head:  # a resumed run already has its head
        add_irradiance_head(m, float(targets[torch.from_numpy(pool)].mean()))
    mod = S.Stage3Irradiance(m, cfg)
    for p in mod.parameters():
        p.requires_grad_(True)
    params = list(mod.parameters())
    extra = {"config": to_dict(cfg), "data": _data_seeds(data), "variants": len(cache.variants),
             "sunny_photos": int(len(pool)), "trunk_cache": str(cache.path), "trunk_cache_s": cache_s,
             "trainable_params": sum(p.numel() for p in params)}
    summary = train_loop("stage3i", mod, [{"params": params}], lambda g: S.stage3i_batch(pool, targets, cache, cfg, g),
                         cfg, run, args.device, max_minutes=args.max_minutes,
                         on_checkpoint=lambda step, s: _save_run_model(m, run, "stage3i", s, extra))
    _save_run_model(m, run, "stage3i", summary, {**extra, "done": True})


def cmd_export(args, run: Path) -> None:
    m = LightingModel.load(run / "model.pt")
    out = Path(args.out)
    m.meta["exported_at"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    m.meta = redact_meta(m.meta)  # shipped files name no folder, user or CPU of this machine (model/redact.py)
    fp16 = tuple(p for p in (args.fp16 or "").split(",") if p)
    m.save(out, fp16_parts=fp16)
    stages = m.meta.get("stages", {})
    card = {
        "name": out.stem, "preset": m.preset, "backbone": m.cfg.estimator.backbone,
        "params": sum(p.numel() for p in m.parameters()), "file_mb": round(out.stat().st_size / 1e6, 2),
        "paper": "Tang et al., ECCV 2022, SOLD-Net (re-implemented from the paper; no original code or weights)",
        "licence": "Apache-2.0 (EfficientNet-Lite0 ImageNet weights: Apache-2.0)",
        "intended_use": "Outdoor urban photos: global sky/sun, sun visibility and local HDR panoramas at pixels, "
                        "for virtual-object insertion and relighting.",
        "input": {"image": "3x240x320 sRGB in [0,1] (any upload is fitted, see service)", "pixels": "320x240 grid"},
        "units": "linear radiance relative to the photo's exposure (1.0 = white point); SPEC §2.5",
        "frame": "z up, y = camera forward (horizontal), x = camera right; SPEC §2.1",
        "data_seeds": {stage: st.get("data") or {"domes": st.get("domes"), "dir": st.get("dome_dir")}
                       for stage, st in stages.items()},
        "heldout_seeds": "1000000:1000500 (SPEC §4)",
        "steps": {stage: st.get("steps") for stage, st in stages.items()},
        "wall_s": {stage: st.get("wall_s") for stage, st in stages.items()},
        "samples_per_s": {stage: st.get("samples_per_s") for stage, st in stages.items()},
        "machine": m.meta.get("machine"), "stages": stages,
    }
    if fp16:
        card["stored_fp16"] = {"networks": list(fp16), "note": "stored as float16 to fit the 25 MB file limit, "
                               "loaded into float32; the held-out metrics were measured on the float32 weights"}
    if args.metrics:
        ev = json.loads(Path(args.metrics).read_text())
        card["heldout_metrics"] = ev.get("metrics", ev)
        card["heldout_eval"] = {k: v for k, v in ev.items() if k != "metrics"}
    if args.notes:
        card["notes"] = args.notes
    for path in args.extra or []:  # more measured results (e.g. a backbone comparison), merged as given
        card.update(json.loads(Path(path).read_text()))
    out.with_suffix(".json").write_text(json.dumps(redact_meta(card), indent=2) + "\n")
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB) and {out.with_suffix('.json')}")


def cmd_calibrate(args) -> None:
    from model.train.calibrate import DEFAULT_BIASES, DEFAULT_MIN_GAIN, calibrate_visibility

    if args.threads:
        torch.set_num_threads(args.threads)
    m = LightingModel.load(None if args.weights in (None, "default") else args.weights)
    biases = tuple(float(x) for x in args.biases.split(",")) if args.biases else DEFAULT_BIASES
    rec = calibrate_visibility(m, [Path(d) for d in args.data], biases=biases, camera_shift=args.camera_shift,
                               limit=args.limit, progress=not args.no_progress,
                               min_gain=DEFAULT_MIN_GAIN if args.min_gain is None else args.min_gain)
    print(f"{'bias':>6} {'probe acc':>9} {'lit rec':>8} {'shadow rec':>10} {'map acc':>8}")
    for r in rec["sweep"]:
        mark = "  <- chosen" if r["bias"] == rec["visibility_logit_bias"] else ""
        print(f"{r['bias']:+6.2f} {r['probe_accuracy']:9.4f} {r['lit_recall']:8.3f} {r['shadowed_recall']:10.3f} "
              f"{r.get('map_accuracy', float('nan')):8.4f}{mark}")
    out = Path(args.out)
    m.save(out, fp16_parts=tuple(m.meta.get("stored_fp16") or ()))
    if args.json:
        Path(args.json).write_text(json.dumps(rec, indent=1) + "\n")
    print(f"visibility logit bias {rec['visibility_logit_bias']:+.2f} (total {rec['visibility_logit_bias_total']:+.2f}) "
          f"-> {out}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model.train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("calibrate", help="fit the visibility head's logit bias on a validation split "
                                         "(model.train.calibrate) and write the calibrated weights")
    p.add_argument("--weights", default="default", help="checkpoint to calibrate ('default' = the shipped weights)")
    p.add_argument("--data", action="append", required=True,
                   help="validation dataset (scenes no network trained on); repeatable")
    p.add_argument("--out", required=True, help="calibrated checkpoint to write")
    p.add_argument("--biases", help="comma-separated logit offsets to try (default: -1 .. 3 by 0.5)")
    p.add_argument("--camera-shift", action="store_true", dest="camera_shift",
                   help="score the photos passed through the evaluation's camera perturbation too")
    p.add_argument("--limit", type=int, help="only the first N photos")
    p.add_argument("--min-gain", type=float, dest="min_gain",
                   help="probe accuracy a bias must add over bias 0 to be applied (default 0.005)")
    p.add_argument("--json", help="also write the sweep as JSON here")
    p.add_argument("--threads", type=int)
    p.add_argument("--no-progress", action="store_true", dest="no_progress")
    for name in ("stage1", "stage1d", "stage2", "stage3g", "stage3", "stage3t", "stage3h", "stage3s", "stage3e", "stage3v",
                 "stage3i", "all", "export"):
        p = sub.add_parser(name)
        p.add_argument("--run", "--name", dest="run", required=True,
                       help="run name under $URBANLIGHT_HOME/runs, or a path (--name: the same, for torchrun)")
        if name == "export":
            p.add_argument("--out", required=True)
            p.add_argument("--metrics", help="held-out metrics JSON (python -m model.eval) for the model card")
            p.add_argument("--notes", help="free text for the model card (limitations, what to do next)")
            p.add_argument("--extra", action="append",
                           help="JSON file of more card entries (e.g. a backbone comparison); repeatable")
            p.add_argument("--fp16", help="comma-separated networks stored as float16 (to fit the 25 MB limit), "
                                          "e.g. visibility_head,sun_position_head")
            continue
        p.add_argument("--preset", help="model preset (needed when the run is new, unless --from)")
        p.add_argument("--from", dest="start_from", metavar="WEIGHTS",
                       help="a new run starts from this checkpoint ('default' = the shipped weights) instead of "
                            "random weights; ignored when the run exists")
        p.add_argument("--backbone", choices=["sold", "effnet_lite0"],
                       help="estimator backbone when the run is new (default: the preset's, sold)")
        p.add_argument("--data", help="scene dataset directory (sample layout of SPEC §3)")
        p.add_argument("--domes", help="directory of sky-dome npz shards (stage 1)")
        p.add_argument("--steps", type=int)
        p.add_argument("--batch", type=int)
        p.add_argument("--lr", type=float)
        p.add_argument("--seed", type=int)
        p.add_argument("--precision", choices=["auto", "fp32", "bf16"])
        p.add_argument("--ckpt-minutes", type=float, dest="ckpt_minutes")
        p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
        p.add_argument("--threads", type=int, help="torch threads (default: all cores)")
        p.add_argument("--max-minutes", type=float, dest="max_minutes",
                       help="time budget of this invocation: the step count (and lr schedule) is cut to fit it")
        p.add_argument("--set", action="append", help="stage setting KEY=JSON_VALUE, e.g. --set w_pos=2.0")
        p.add_argument("--dry-run", action="store_true", help="2 steps, to check a single pass")
    args = ap.parse_args(argv)
    if args.cmd == "calibrate":
        cmd_calibrate(args)
        return 0
    run = Path(args.run) if ("/" in args.run) else runs_dir(args.run)
    if args.cmd == "export":
        cmd_export(args, run)
        return 0
    if args.threads:
        torch.set_num_threads(args.threads)
    dist_setup(args.device)
    try:
        return _run_stages(args, run)
    finally:
        dist_teardown()


def _run_stages(args, run: Path) -> int:
    m = _load_run_model(run, args.preset, args.seed or 0, args.backbone, args.start_from)
    if is_main():
        run.mkdir(parents=True, exist_ok=True)  # a run given as a path: code caches are written before any stage
    todo = ["stage1", "stage2", "stage3"] if args.cmd == "all" else [args.cmd]
    if args.cmd == "all" and m.cfg.estimator.freeze_backbone and m.cfg.estimator.backbone == "effnet_lite0":
        todo.insert(2, "stage3g")
    for stage in todo:
        if args.cmd == "all" and _stage_done(m, stage, stage_config(stage, **_overrides(args)).steps):
            continue
        {"stage1": cmd_stage1, "stage1d": cmd_stage1d, "stage2": cmd_stage2, "stage3g": cmd_stage3g, "stage3": cmd_stage3,
         "stage3t": lambda a, mm, r: cmd_stage3(a, mm, r, trunk=True),
         "stage3h": lambda a, mm, r: cmd_stage3g(a, mm, r, heads_only=True),
         "stage3s": lambda a, mm, r: cmd_stage3g(a, mm, r, part="sun"),
         "stage3v": lambda a, mm, r: cmd_stage3g(a, mm, r, part="vis"),
         "stage3e": lambda a, mm, r: cmd_stage3g(a, mm, r, part="suncode"),
         "stage3i": cmd_stage3i}[stage](argparse.Namespace(**{**vars(args), "cmd": stage}), m, run)
        m = LightingModel.load(run / "model.pt") if (run / "model.pt").exists() else m
    return 0


if __name__ == "__main__":
    sys.exit(main())
