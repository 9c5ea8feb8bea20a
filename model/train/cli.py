"""``python -m model.train``: four stages, a recipe, export and calibrate; one run directory per model.

    python -m model.train stage1 --run R [--model urbanlight-small] --domes DIR [--preset plateau --val DIR]
    python -m model.train stage1 --run R --preset sun-energy --domes DIR [--data DIR]
    python -m model.train stage2 --run R --data DIR [--preset plateau --val DIR]
    python -m model.train stage3 --run R --data DIR
    python -m model.train finetune --run R --preset NAME --data DIR      (NAME: see finetune --help)
    python -m model.train recipe urbanlight-small --data DIR [--data DIR] --domes DIR --val DIR  (every step, resumable)
    python -m model.train recipe urbanlight-small --tiny                 (the same on tiny generated data)
    python -m model.train export --run R --out model/weights/urbanlight-small.pt
    python -m model.train calibrate --weights W --data DIR --out W2
    python -m model.train progress save|restore --run R     (a run's progress kept in git: model/weights/progress)

A run (``$URBANLIGHT_HOME/runs/R``, or a path) holds one ``model.pt`` (a SPEC §6 checkpoint): a new run builds the
model preset ``--model`` (its architecture is fixed from then on) or starts from ``--from WEIGHTS``. Each stage
trains some of its networks, resumes from ``{record}.state.pt`` and records its steps, wall time, samples/s,
precision, config and data in ``meta.stages[record]`` (the record is the preset's name, or ``--as NAME``).
``--dry-run`` runs 2 steps on the data given to check a single pass.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

from model.data.paths import runs_dir
from model.data.samples import DomeSource, pack
from model.facade import LightingModel
from model.nets import build_info_encoders
from model.provenance import scene_ranges
from model.redact import redact_meta
from model.runtime import cpu_info
from model.train import stages as S
from model.train.config import READS, STAGE_PRESETS, STAGES, Preset, get_preset, stage_config, to_dict
from model.train.loop import dist_setup, dist_teardown, is_main, train_loop

__all__ = ["main", "build_parser", "run_stage", "SH_ADDON_NAME", "DEFAULT_MODEL"]

DEFAULT_MODEL = "urbanlight-small"
"""Model preset a new run builds when no ``--model`` or ``--from`` is given: the shipped architecture."""
SH_ADDON_NAME = "model-sh.pt"
"""The SH add-on a run's ``sh-head`` preset writes beside its ``model.pt`` (``export`` copies it beside its output)."""


def _overrides(args, names: set[str]) -> dict:
    """Settings from the command line: the shortcuts, ``--dry-run``'s (those of them ``names``, the config's
    fields, has) and every ``--set``."""
    o = {}
    for k in ("steps", "batch", "lr", "precision", "ckpt_minutes", "seed"):
        v = getattr(args, k, None)
        if v is not None:
            o[k] = v
    if args.dry_run:
        o.update({k: v for k, v in {"steps": 2, "batch": min(o.get("batch", 4), 4), "log_every": 1}.items()
                  if k in names})
    for kv in args.set or []:
        k, _, v = kv.partition("=")
        try:
            o[k] = json.loads(v)
        except json.JSONDecodeError:
            raise SystemExit(f"--set {kv}: the value must be JSON (e.g. 2.0, true, \"text\")") from None
    return o


def same_architecture(a, b) -> bool:
    """Whether two model configs build the same networks (their preset labels aside)."""
    return dataclasses.replace(a, name="_") == dataclasses.replace(b, name="_")


def _load_run_model(run: Path, model: str | None, seed: int, start_from: str | None = None) -> LightingModel:
    """The run's model: its ``model.pt``; for a new run the checkpoint ``start_from`` ("shipped" = the shipped
    weights) or a freshly built ``model`` preset (random weights and the pretrained trunk)."""
    from model.config import get_config

    path = run / "model.pt"
    if path.exists():
        m = LightingModel.load(path)
        if model and not same_architecture(m.cfg, get_config(model)):
            raise SystemExit(f"{path} holds a {m.preset!r} model, not {model!r}; use another --run")
        return m
    if start_from:  # a new run that continues from trained weights (their stage records come along)
        src = None if start_from == "shipped" else Path(start_from)
        if src is not None and not src.is_file():
            raise SystemExit(f"--from {start_from}: no such weights file")
        m = LightingModel.load(src)
        if model and not same_architecture(m.cfg, get_config(model)):
            raise SystemExit(f"--from {start_from} holds a {m.preset!r} model, not {model!r}")
        m.meta.setdefault("stages", {})
        m.meta["started_from"] = str(src or "the shipped weights")
        return m
    name = model or DEFAULT_MODEL
    try:
        m = LightingModel.build(name, seed=seed)
    except ValueError as e:
        raise SystemExit(f"--model: {e}") from None
    m.meta = {"name": name if name.startswith("urbanlight") else f"urbanlight-{name}", "preset": name,
              "backbone": m.cfg.estimator.backbone, "stages": {}}
    return m


def _save_run_model(m: LightingModel, run: Path, record: str, summary: dict, extra: dict) -> None:
    if not is_main():
        return
    m.meta.setdefault("stages", {})[record] = {**summary, **extra}
    m.meta["random_weights"] = False
    m.meta["machine"] = cpu_info()["model"]
    m.save(run / "model.pt")


def _data_seeds(data) -> dict:
    """The record of a stage's data in its meta: with ``scenes`` (the scene ids as ranges), which
    ``python -m model.eval`` checks an evaluation's scenes against (:mod:`model.provenance`)."""
    return {"dir": str(data.root), "n": len(data), "first": data.names[0], "last": data.names[-1],
            "scenes": scene_ranges(data.scene_id.tolist())}


def _needs(m: LightingModel, what: str, *records: str) -> None:
    stages = m.meta.get("stages", {})
    if not any(r in stages for r in records):
        raise SystemExit(f"{what} needs the {' and '.join(records)} networks of this run: run {records[0]} first")


def _one_data(args, what: str) -> Path:
    dirs = args.data or []
    if len(dirs) != 1:
        raise SystemExit(f"{what} reads one dataset: give exactly one --data (got {len(dirs)})")
    d = Path(dirs[0]).expanduser()
    if not d.is_dir():
        raise SystemExit(f"--data {d}: no such directory")
    return d


# ----------------------------------------------------------------------------------------------------- stage 1


def _stage1(args, m: LightingModel, run: Path, preset: Preset, cfg, record: str) -> None:
    if preset.name == "plateau":
        from model.train.stage1_domes import train_stage1

        if not args.val:
            raise SystemExit("stage1 --preset plateau scores validation domes: give --val DIR")
        for d in (args.domes, args.val):
            if not Path(d).expanduser().is_dir():
                raise SystemExit(f"{d}: no such directory of dome shards")
        train_stage1(m, run, Path(args.domes).expanduser(), Path(args.val).expanduser(), cfg, record=record,
                     seed=args.seed or 0, progress=not args.no_progress)
        return
    if not args.domes and not args.data:
        raise SystemExit("stage1 reads sky domes: give --domes DIR (python -m model.synth domes) and/or --data DIR "
                         "(the samples' domes)")
    packed = pack(_one_data(args, "stage1")) if args.data else None
    domes = DomeSource(Path(args.domes).expanduser() if args.domes else None, packed)
    if preset.name == "sun-energy":
        _needs(m, "stage1 --preset sun-energy", "stage1")
        m.eval()
        for p in m.parameters():
            p.requires_grad_(False)
        mod = S.Stage1SunDecoder(m, cfg)
        mod.sun_decoder.requires_grad_(True)
        extra = {"config": to_dict(cfg), "domes": len(domes), "generator_domes": domes.n_generator,
                 "dome_dir": args.domes, "data": _data_seeds(packed) if packed is not None else None}
        groups = [{"params": list(mod.sun_decoder.parameters())}]
        batch_fn = lambda g: S.sun_energy_batch(domes, cfg, g)  # noqa: E731
    else:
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
    _train(args, m, run, record, mod, groups, batch_fn, cfg, extra)


def _train(args, m, run, record, mod, groups, batch_fn, cfg, extra) -> None:
    extra = {"preset": args.preset_name, "stage": args.cmd, **extra}
    summary = train_loop(record, mod, groups, batch_fn, cfg, run, args.device,
                         on_checkpoint=lambda step, s: _save_run_model(m, run, record, s, extra),
                         max_minutes=args.max_minutes, progress=not args.no_progress)
    _save_run_model(m, run, record, summary, {**extra, "done": True})


# --------------------------------------------------------------------------------------------- stages 2 and 3


def _codes(m: LightingModel, run: Path, data, local: bool = True) -> dict:
    """Code labels for ``data``, cached per (stage-2 weights, dataset); without ``local`` only z_sky and z_sun
    (the global heads: z_local of every probe is most of the cost)."""
    key = f"{data.names[0]}-{data.names[-1]}-{len(data)}"
    path = run / f"codes_{key}.pt"
    stamp = json.dumps([m.meta.get("stages", {}).get(r, {}).get("steps") for r in ("stage1", "stage2")])
    want_local = local and "stage2" in m.meta.get("stages", {})
    if path.exists():
        c = torch.load(path, weights_only=True)
        if c.get("stamp") == stamp and (not want_local or "z_local" in c):
            return c
    c = S.extract_global_codes(m, data)
    if want_local:
        c["z_local"] = S.extract_local_codes(m, data)
    c["stamp"] = stamp
    if is_main():
        torch.save(c, path)
    return c


def _stage2(args, m: LightingModel, run: Path, preset: Preset, cfg, record: str) -> None:
    _needs(m, "stage2", "stage1")
    if preset.name == "plateau":
        from model.train.stage2_probes import train_stage2

        if not args.val:
            raise SystemExit("stage2 --preset plateau scores validation probes: give --val DIR (full samples)")
        val = Path(args.val).expanduser()
        if not val.is_dir():
            raise SystemExit(f"--val {val}: no such directory")
        train_stage2(m, run, _one_data(args, "stage2 --preset plateau"), val, cfg, record=record,
                     seed=args.seed or 0, progress=not args.no_progress)
        return
    data = pack(_one_data(args, "stage2"))
    groups = data.pair_groups()
    if not groups:
        raise SystemExit(f"{data.root}: no scene rendered under two lightings (pairs needed for stage 2)")
    mod = S.Stage2(m, cfg)
    for p in mod.parameters():
        p.requires_grad_(True)
    extra = {"config": to_dict(cfg), "data": _data_seeds(data), "pairs": len(groups)}
    _train(args, m, run, record, mod, [{"params": list(mod.parameters())}],
           lambda g: S.stage2_batch(data, groups, cfg, g), cfg, extra)


def _stage3(args, m: LightingModel, run: Path, preset: Preset, cfg, record: str) -> None:
    """Stage 3's losses on full samples; with "trunk" among what the preset trains, a frozen pretrained trunk is
    fine-tuned too, at ``trunk_lr_mult`` of the rate."""
    trunk = "trunk" in preset.trains
    what = f"finetune --preset {preset.name}" if preset.stage == "finetune" else "stage3"
    _needs(m, what, "stage2")
    est_cfg = m.cfg.estimator
    if trunk and (est_cfg.backbone != "effnet_lite0" or not est_cfg.freeze_backbone):
        raise SystemExit(f"{what} fine-tunes a frozen pretrained trunk (estimator backbone effnet_lite0); this "
                         f"model's backbone ({est_cfg.backbone}, freeze_backbone={est_cfg.freeze_backbone}) trains "
                         "in stage3")
    data = pack(_one_data(args, what))
    if data.local.shape[1] == 0:
        raise SystemExit(f"{data.root}: photo-only samples; {what} needs full samples (probes and their panoramas)")
    codes = _codes(m, run, data)
    irradiance = None
    use_irr = bool(cfg.w_irradiance and est_cfg.sun_irradiance_head)
    if use_irr:
        targets = S.sun_irradiance_targets(data, cfg.irradiance_eps)
        irradiance = (targets, S.irradiance_usable(data, targets, cfg.min_irradiance, cfg.irradiance_eps))
    mod = S.Stage3(m, cfg)
    for p in mod.parameters():
        p.requires_grad_(True)
    if trunk:
        m.estimator.backbone.unfreeze_trunk()
    mod.train()  # a frozen pretrained trunk switches its parameters off again here
    if est_cfg.sun_irradiance_head and not use_irr:  # no loss reaches it: frozen (and out of DDP's reduction)
        m.estimator.sun_irradiance_head.requires_grad_(False)
    trunk_ids = {id(p) for p in m.estimator.backbone.trunk.parameters()} if trunk else set()
    params = [p for p in mod.parameters() if p.requires_grad and id(p) not in trunk_ids]
    groups = [{"params": params}]
    if trunk:
        groups.append({"params": list(m.estimator.backbone.trunk.parameters()), "lr": cfg.lr * cfg.trunk_lr_mult})
    extra = {"config": to_dict(cfg), "data": _data_seeds(data),
             "trainable_params": sum(p.numel() for grp in groups for p in grp["params"])}
    _train(args, m, run, record, mod, groups, lambda g: S.stage3_batch(data, codes, cfg, g, irradiance), cfg, extra)


# -------------------------------------------------------------------------------------- cached-feature presets


def _feature_cache(m: LightingModel, data, n_shift: int, fused: bool):
    """The trunk-feature cache of ``data`` (clean and ``n_shift`` camera-shifted photos, each mirrored), built or
    resumed, and with ``fused`` its F_global cache; returns (cache, seconds it took)."""
    from model.train.trunk_cache import build_fused_cache, build_trunk_cache, default_variants

    t0 = time.time()
    cache = build_trunk_cache(m, data, default_variants(n_shift), sky_clip=m.cfg.global_ae.sky_clip)
    if fused:
        cache = build_fused_cache(m, cache)
    return cache, round(time.time() - t0, 1)


GLOBAL_HEADS = frozenset({"sky_code_head", "sun_code_head", "sun_position_head"})


def _cached(args, m: LightingModel, run: Path, preset: Preset, cfg, record: str) -> None:
    """A preset that reads cached trunk features or cached F_global: the networks it trains get gradients, every
    other network of the model stays as it is."""
    what = f"finetune --preset {preset.name}"
    _needs(m, what, "stage2")
    if not m.cfg.estimator.freeze_backbone or m.cfg.estimator.backbone != "effnet_lite0":
        raise SystemExit(f"{what} reads cached features of a frozen pretrained trunk: this model's estimator needs "
                         "backbone effnet_lite0 with freeze_backbone (e.g. --model urbanlight-small)")
    trains = set(preset.trains)
    fused = preset.reads == "global-features"
    data = pack(_one_data(args, what))
    extra: dict = {}
    if trains == {"visibility_head"}:
        cache, cache_s = _feature_cache(m, data, cfg.n_shift, fused=True)
        mod = S.Stage3Vis(m, cfg)
        batch_fn = lambda g: S.stage3v_batch(data, cache, cfg, g)  # noqa: E731
    elif trains == {"sun_irradiance_head"}:
        if not m.cfg.estimator.sun_irradiance_head:
            raise SystemExit(f"{what}: this model has no sun-irradiance head (its architecture is fixed when it is "
                             "built: use a model preset with one, e.g. urbanlight-small)")
        targets = S.sun_irradiance_targets(data, cfg.eps)
        pool = np.nonzero(S.irradiance_usable(data, targets, cfg.min_irradiance, cfg.eps).numpy())[0]
        if not len(pool):
            raise SystemExit(f"{data.root}: no sunny photo with a measurable sun to train the irradiance head on")
        cache, cache_s = _feature_cache(m, data, cfg.n_shift, fused=True)
        if cfg.init_from_sun_code and record not in m.meta.get("stages", {}) \
                and not (run / f"{record}.state.pt").exists():
            S.init_irradiance_head(m, float(targets[torch.from_numpy(pool)].mean()))
        mod = S.Stage3Irradiance(m, cfg)
        batch_fn = lambda g: S.stage3i_batch(pool, targets, cache, cfg, g)  # noqa: E731
        extra["sunny_photos"] = int(len(pool))
    elif trains <= GLOBAL_HEADS | {"fusion"} and not (fused and "fusion" in trains):
        sun_only = trains == {"sun_position_head"}
        codes = None if sun_only else _codes(m, run, data, local=False)
        cache, cache_s = _feature_cache(m, data, cfg.n_shift, fused=fused)
        mod = S.Stage3Global(m, cfg, sun_only=sun_only)
        batch_fn = lambda g: S.stage3g_batch(data, cache, codes, cfg, g)  # noqa: E731
    else:
        raise SystemExit(f"{what}: training {sorted(trains)} on {preset.reads} is not implemented")
    for p in mod.parameters():
        p.requires_grad_(False)
    for name in trains:
        getattr(mod, name).requires_grad_(True)
    params = [p for p in mod.parameters() if p.requires_grad]
    extra.update({"config": to_dict(cfg), "data": _data_seeds(data), "variants": len(cache.variants),
                  "trunk_cache": str(cache.path), "trunk_cache_s": cache_s,
                  "trainable_params": sum(p.numel() for p in params)})
    _train(args, m, run, record, mod, [{"params": params}], batch_fn, cfg, extra)


def _sh_head(args, m: LightingModel, run: Path, preset: Preset, cfg, record: str) -> None:
    """The SH add-on on the frozen estimator's F_local patches, written to ``{run}/model-sh.pt``."""
    from model.addons import features_digest, save_sh_head
    from model.data.paths import home
    from model.train.sh_head import extract_sh_data, train_sh_head

    _needs(m, "finetune --preset sh-head", "stage3")
    data = pack(_one_data(args, "finetune --preset sh-head"))
    if data.local.shape[1] == 0:
        raise SystemExit(f"{data.root}: photo-only samples; the SH head trains on probes (full samples)")
    cache = home() / "cache" / f"sh_features_{features_digest(m)[:12]}_{len(data)}.pt"
    t0 = time.perf_counter()
    d = extract_sh_data(m, data, batch=cfg.extract_batch, progress=not args.no_progress, cache=cache)
    t_extract = time.perf_counter() - t0
    head, hist = train_sh_head(m, d, cfg, progress=not args.no_progress)
    out = run / SH_ADDON_NAME
    rec = {"preset": "sh-head", "stage": "finetune", "config": to_dict(cfg), "data": _data_seeds(data),
           "steps": cfg.steps, "wall_s": round(t_extract + hist["wall_s"], 1), "extract_s": round(t_extract, 1),
           "train_s": round(hist["wall_s"], 1), "val_mse_first": hist["val_first"], "val_mse_last": hist["val_last"],
           "best_step": hist.get("best_step"), "n_train_probes": hist["n_train"], "n_val_probes": hist["n_val"],
           "train_loss": hist["train"][-1][1], "threads": torch.get_num_threads(), "file": out.name}
    if is_main():
        save_sh_head(out, head, m, redact_meta({"name": "model-sh", **rec}))
    _save_run_model(m, run, record, {}, {**rec, "done": True})


def _trunk_sun(args, m: LightingModel, run: Path, preset: Preset, cfg, record: str) -> None:
    """The coordinator's trunk fine-tune (:func:`model.train.trunk_sun.train_trunk_sun`) on photo-only samples."""
    from model.train import trunk_sun

    _needs(m, "finetune --preset trunk-sun", "stage2")
    dirs = [Path(d).expanduser() for d in (args.data or [])]
    if not dirs:
        raise SystemExit("finetune --preset trunk-sun reads photos: give --data DIR (repeatable)")
    for d in dirs:
        if not d.is_dir():
            raise SystemExit(f"--data {d}: no such directory")
    val = [Path(v).expanduser() for v in args.val] if args.val else None
    rec = trunk_sun.train_trunk_sun(m, dirs, run, cfg, val_dirs=val, max_minutes=args.max_minutes, log=print)
    cfg_d = to_dict(cfg) if dataclasses.is_dataclass(cfg) else {}
    _save_run_model(m, run, record, {}, {"preset": preset.name, "stage": "finetune", "config": cfg_d,
                                         **dict(rec or {}), "done": True})


RUNNERS = {"domes": _stage1, "samples": None, "photos": _trunk_sun, "trunk-features": _cached,
           "global-features": _cached, "local-features": _sh_head}
"""The implementation of a preset, by what it reads ("samples": stage 2's pairs or stage 3's losses)."""


def run_stage(args, run: Path, m: LightingModel | None = None) -> tuple[str, LightingModel]:
    """Run one stage preset in ``run`` (parsed ``args`` of a stage command) on the run's model (``m``: that model,
    already in memory); returns its record name and the trained model (saved as the run's ``model.pt``)."""
    try:
        preset = get_preset(args.cmd, args.preset)
        names = {f.name for f in dataclasses.fields(preset.config_class())}
        cfg = stage_config(args.cmd, preset.name, **_overrides(args, names))
    except ValueError as e:
        raise SystemExit(str(e)) from None
    args.preset_name = preset.name
    record = args.record or preset.record
    if m is None:
        m = _load_run_model(run, args.model, args.seed or 0, args.start_from)
    m.eval()
    for p in m.parameters():  # as loaded: each runner switches on what its preset trains
        p.requires_grad_(False)
    if is_main():
        run.mkdir(parents=True, exist_ok=True)  # a run given as a path: code caches are written before any stage
    if preset.reads == "samples":
        runner = _stage2 if preset.stage == "stage2" else _stage3
    else:
        runner = RUNNERS[preset.reads]
    runner(args, m, run, preset, cfg, record)
    m.eval()
    for p in m.parameters():
        p.requires_grad_(False)
    return record, m


# ------------------------------------------------------------------------------------------ export, calibrate


def cmd_export(args, run: Path) -> None:
    if not (run / "model.pt").is_file():
        raise SystemExit(f"{run}: no model.pt to export (train a stage first)")
    m = LightingModel.load(run / "model.pt")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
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
    if m.meta.get("recipe"):
        card["recipe"] = m.meta["recipe"]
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
    sh = run / SH_ADDON_NAME
    if sh.is_file():  # the run's SH add-on goes beside the exported weights (NAME-sh.pt), where modes look for it
        from model.addons import sh_addon_path

        shutil.copyfile(sh, sh_addon_path(out))
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB) and {out.with_suffix('.json')}"
          + (f" and {sh_addon_path(out).name}" if sh.is_file() else ""))


def cmd_calibrate(args) -> None:
    from model.train.calibrate import DEFAULT_BIASES, DEFAULT_MIN_GAIN, calibrate_visibility

    if args.threads:
        torch.set_num_threads(args.threads)
    m = LightingModel.load(None if args.weights in (None, "shipped") else args.weights)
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


# ------------------------------------------------------------------------------------------------------ parser

_STAGE_HELP = {
    "stage1": "the sky/sun autoencoder on domes (paper stage 1)",
    "stage2": "the local autoencoder on probe pairs (paper stage 2)",
    "stage3": "the estimator (paper stage 3)",
    "finetune": "some networks of the run's model: what trains and what it reads is the preset's",
}


def _presets_text(stage: str) -> str:
    rows = [f"  {p.name:<16} trains {', '.join(p.trains)}; reads {p.reads}\n  {'':<16} {p.summary}"
            for p in STAGE_PRESETS[stage].values()]
    reads = sorted({p.reads for p in STAGE_PRESETS[stage].values()})
    return ("presets (--preset NAME; --set KEY=VALUE changes one of its settings):\n" + "\n".join(rows)
            + "\n\nreads:\n" + "\n".join(f"  {r:<16} {READS[r]}" for r in reads))


def _add_stage_args(p: argparse.ArgumentParser, stage: str) -> None:
    p.add_argument("--run", "--name", dest="run", required=True,
                   help="run name under $URBANLIGHT_HOME/runs, or a path (--name: the same, for torchrun)")
    p.add_argument("--preset", required=stage == "finetune", choices=list(STAGE_PRESETS[stage]),
                   help="stage preset (below)" + ("" if stage == "finetune" else "; default: default"))
    p.add_argument("--as", dest="record", metavar="RECORD",
                   help="name of the stage's record in meta.stages and of its files (default: the preset's)")
    p.add_argument("--model", help=f"model preset a new run builds (default {DEFAULT_MODEL}, the shipped "
                                   "architecture; python -m model info lists them)")
    p.add_argument("--from", dest="start_from", metavar="WEIGHTS",
                   help="a new run starts from this checkpoint ('shipped' = the shipped weights) instead of "
                        "building --model; ignored when the run exists")
    p.add_argument("--data", action="append", help="sample dataset directory (SPEC §3)" +
                   ("; repeatable" if stage == "finetune" else ""))
    if stage == "stage1":
        p.add_argument("--domes", help="directory of sky-dome npz shards (python -m model.synth domes)")
    if stage in ("stage1", "stage2"):
        p.add_argument("--val", help="validation directory (stage1 --preset plateau: dome shards; stage2 --preset "
                                     "plateau: full samples, whose first val_n probes are scored)")
    if stage == "finetune":
        p.add_argument("--val", action="append", help="validation directory (trunk-sun: samples whose clean photos "
                                                       "choose the kept weights); repeatable")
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
    p.add_argument("--no-progress", action="store_true", dest="no_progress")


def build_parser() -> argparse.ArgumentParser:
    from model.train import progress as progress_cli, recipe

    ap = argparse.ArgumentParser(prog="python -m model.train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="{" + ",".join([*STAGES, "recipe", "export",
                                                                                 "calibrate", "progress"]) + "}")
    for stage in STAGES:
        p = sub.add_parser(stage, help=_STAGE_HELP[stage], description=_STAGE_HELP[stage],
                           epilog=_presets_text(stage), formatter_class=argparse.RawDescriptionHelpFormatter)
        _add_stage_args(p, stage)
    recipe.add_parser(sub)
    progress_cli.add_parser(sub)
    p = sub.add_parser("export", help="write a run's model as a shipped checkpoint and its JSON card")
    p.add_argument("--run", "--name", dest="run", required=True, help="run name under $URBANLIGHT_HOME/runs, or a path")
    p.add_argument("--out", required=True)
    p.add_argument("--metrics", help="held-out metrics JSON (python -m model.eval) for the model card")
    p.add_argument("--notes", help="free text for the model card (limitations, what to do next)")
    p.add_argument("--extra", action="append",
                   help="JSON file of more card entries (e.g. a backbone comparison); repeatable")
    p.add_argument("--fp16", help="comma-separated networks stored as float16 (to fit the 25 MB limit), "
                                  "e.g. visibility_head,sun_position_head")
    p = sub.add_parser("calibrate", help="fit the visibility head's logit bias on a validation split "
                                         "(model.train.calibrate) and write the calibrated weights")
    p.add_argument("--weights", default="shipped", help="checkpoint to calibrate ('shipped' = the shipped weights)")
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
    return ap


def run_path(name: str) -> Path:
    """A run given by name (under $URBANLIGHT_HOME/runs) or as a path."""
    return Path(name).expanduser() if ("/" in name) else runs_dir(name)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.cmd == "calibrate":
        cmd_calibrate(args)
        return 0
    if args.cmd == "recipe":
        from model.train.recipe import cmd_recipe

        return cmd_recipe(args)
    if args.cmd == "progress":
        from model.train.progress import cmd_progress

        return cmd_progress(args)
    run = run_path(args.run)
    if args.cmd == "export":
        cmd_export(args, run)
        return 0
    if args.threads:
        torch.set_num_threads(args.threads)
    dist_setup(args.device)
    try:
        run_stage(args, run)
        return 0
    finally:
        dist_teardown()


if __name__ == "__main__":
    sys.exit(main())
