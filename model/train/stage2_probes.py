"""Stage 2, preset ``plateau``: the local autoencoder on probe pairs until it reconstructs (validation probes, a
plateau schedule, a stop rule, a time cap).

    python -m model.train stage2 --preset plateau --run R [--from FILE] --data DIR --val DIR --threads 2

The run's model must have stage 1 (``meta.stages.stage1``); E_sky and E_sun stay frozen. The same command resumes a
run (from ``{run}/stage2p.state.pt``, written atomically every ``ckpt_minutes``). What it does:

- the loss is stage 2's (:class:`model.train.stages.Stage2`: appearance, silhouette, identity and cross-render
  terms) on :func:`model.train.stages.stage2_batch` batches: ``batch / 2`` pairs, two lightings of one scene at the
  same probe, rolled in azimuth and distorted as stage 2 does; E_local, D_sil and R_app train (Adam, gradient
  norm clipped at 10) in ``cfg.precision``: "auto" times fp32 and bf16 steps at the start of a run
  (:func:`model.train.loop.decide_precision`) and trains in bf16 only where it is >= 1.2x faster; a resumed run
  keeps its precision; evaluations run in fp32;
- every ``eval_every`` steps the first ``val_n`` probes of the ``--val`` samples (read once, at the start) are
  encoded and decoded as ``python -m model.eval --autoencoders`` does (:func:`model.eval.autoencoders.local_figures`:
  the true global codes and sun, composed with the decoded dome at the true sun by ``compose_local_sun``), in
  batches of ``val_batch``; the validation figure is their ``log_mae`` (outside the sun window), logged beside
  ``silhouette_iou``, ``fixed_pattern`` and the ratio to the mean panorama of those probes; ``ReduceLROnPlateau``
  (factor ``lr_factor``, patience ``lr_patience`` evaluations) follows it;
- stop rule: :func:`model.train.stage1_domes.stop_rule` (the best validation figure improved by less than
  ``stop_rel`` over the last ``stop_window`` evaluations, once a cut learning rate has run for ``lr_patience + 1``
  evaluations), or the time cap: training and evaluation CPU time (summed
  over resumptions) divided by the torch thread count reaches ``max_hours``;
- at an evaluation, when the training directory holds at least ``repack_frac`` more finished samples than when it
  was last packed, it is packed again and training goes on with the new pairs (a renderer may add scenes meanwhile);
- the run's ``model.pt`` (a SPEC §6 checkpoint) holds the networks of the best validation evaluation, its
  ``meta.stages[record]`` (``stage2``) the record: steps, wall and CPU time, s/step, probes/s, the validation
  curve, the best figures, the training data (scene ranges, which ``python -m model.eval`` checks overlaps against)
  and the validation probes, the machine, the stop reason; ``latest.pt`` the networks of the last checkpoint;
- logs: ``{run}/stage2p.jsonl`` (training rows every ``log_every`` steps, evaluation rows with ``"val"``) and
  ``{run}/stage2p_curve.png``.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import torch

from model.data.samples import PackedDataset, list_samples, pack
from model.eval.autoencoders import load_local_probes, local_figures, mean_panorama_figures
from model.facade import LightingModel
from model.provenance import scene_ranges
from model.runtime import autocast, cpu_info
from model.train import stages as S
from model.train.cli import _data_seeds
from model.train.config import Stage2PlateauConfig, to_dict
from model.train.loop import decide_precision
from model.train.stage1_domes import LrCuts, _save_atomic, plot_curve

__all__ = ["STAGE", "load_training_data", "load_validation", "train_stage2"]

STAGE = "stage2p"
"""File stem of the run's state, log and curve."""


def load_training_data(data_dir: Path, progress: bool = True) -> tuple[PackedDataset, list[list[int]]]:
    """The packed full samples of ``data_dir`` and their pairs (:meth:`PackedDataset.pair_groups`).

    Raises:
        SystemExit: no finished samples, photo-only samples, or no scene under two lightings.
    """
    try:
        data = pack(data_dir, progress=progress)
    except FileNotFoundError as e:
        raise SystemExit(f"--data {data_dir}: no finished samples (no */meta.json); stage 2 trains on full samples "
                         "(photos with their probes' panoramas)") from e
    except ValueError as e:
        raise SystemExit(f"--data: {e}") from e
    if data.local.shape[1] == 0:
        raise SystemExit(f"--data {data_dir}: photo-only samples; stage 2 trains on full samples (probes and their "
                         "local panoramas)")
    groups = data.pair_groups()
    if not groups:
        raise SystemExit(f"--data {data_dir}: no scene rendered under two lightings (pairs needed for stage 2)")
    return data, groups


def load_validation(val_dir: Path, n: int) -> dict:
    """The first ``n`` probes of the full samples of ``val_dir`` (:func:`model.eval.autoencoders.load_local_probes`).

    Raises:
        SystemExit: fewer than 4 probes asked for, or no full samples there.
    """
    if n < 4:
        raise SystemExit(f"val_n {n}: at least 4 validation probes (the fixed-pattern figure compares two halves)")
    try:
        val = load_local_probes(val_dir, max_probes=n)
    except (FileNotFoundError, ValueError) as e:  # no full samples there; a malformed sample
        raise SystemExit(f"--val {val_dir}: {e}; stage2 --preset plateau scores the probes of full samples") from e
    if len(val["local"]) < 4:
        raise SystemExit(f"--val {val_dir}: {len(val['local'])} probes; at least 4 are needed")
    return val


def train_stage2(m: LightingModel, run: Path, data_dir: Path, val_dir: Path, cfg: Stage2PlateauConfig,
                 record: str = "stage2", seed: int = 0, progress: bool = True) -> dict:
    """Train (or resume) stage 2 of the run's model ``m`` in ``run`` until the stop rule or the cap; the run's
    ``model.pt`` keeps the best validation networks with the record ``meta.stages[record]``, which is returned; ``m``
    holds those networks and that meta on return."""
    run = Path(run)
    run.mkdir(parents=True, exist_ok=True)
    state_path, log_path, model_path = run / f"{STAGE}.state.pt", run / f"{STAGE}.jsonl", run / "model.pt"
    val = load_validation(val_dir, cfg.val_n)
    n_listed = len(list_samples(data_dir))
    data, groups = load_training_data(data_dir, progress)
    st = torch.load(state_path, map_location="cpu", weights_only=True) if state_path.exists() else None
    torch.manual_seed(seed)
    mod = S.Stage2(m, cfg).train()
    params = list(mod.parameters())  # E_local, D_sil, R_app (the frozen encoders are not submodules)
    for p in params:
        p.requires_grad_(True)
    opt = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=cfg.lr_factor,
                                                       patience=cfg.lr_patience, min_lr=cfg.lr_min)
    g = torch.Generator().manual_seed(cfg.seed + seed)
    step, elapsed, cpu_s, eval_cpu_s, history, best, repacks = 0, 0.0, 0.0, 0.0, [], math.inf, []
    cuts = LrCuts()
    threads = torch.get_num_threads()
    if st is not None:
        mod.load_state_dict(st["module"])
        opt.load_state_dict(st["opt"])
        sched.load_state_dict(st["sched"])
        g.set_state(st["gen"])
        step, elapsed, cpu_s = int(st["step"]), float(st["elapsed"]), float(st["cpu_s"])
        eval_cpu_s, history, best = float(st["eval_cpu_s"]), list(st["history"]), float(st["best"])
        repacks = list(st["repacks"])
        cuts = LrCuts.resumed(st, opt.param_groups[0]["lr"], cfg.lr, len(history))
        precision = st.get("precision", "fp32")  # a resumed run keeps its precision (fp32 before it was recorded)
        probe = {**json.loads(st.get("precision_probe") or "{}"), "resumed": True}
        if log_path.exists():  # drop rows logged after the checkpoint
            keep = [r for r in log_path.read_text().splitlines() if r.strip() and json.loads(r)["step"] <= step]
            log_path.write_text("".join(r + "\n" for r in keep))
    else:
        precision, probe = decide_precision(cfg.precision, mod, lambda gg: S.stage2_batch(data, groups, cfg, gg),
                                            cfg.seed + seed)
        (run / f"{STAGE}.precision.json").write_text(json.dumps(probe, indent=1) + "\n")
    print(f"{STAGE}: training precision {precision} ({probe.get('reason', '')})", flush=True)
    base = mean_panorama_figures(val)
    val_scenes = [s for s in val["scene_ids"] if s is not None]
    overlap = len(set(val_scenes) & set(data.scene_id.tolist()))
    val_rec = {"dir": str(val_dir), "n_probes": int(len(val["local"])), "n_samples": len(val["names"]),
               "first": val["names"][0], "last": val["names"][-1], "scenes": scene_ranges(val_scenes),
               "mean_panorama": base, "training_scene_overlap": overlap}
    record_base = {"config": to_dict(cfg), "loss": "model.train.stages.Stage2", "stage": "stage2",
                   "preset": "plateau", "val": val_rec}
    if overlap:
        print(f"{STAGE}: warning: {overlap} validation scenes are also training scenes", flush=True)
    print(f"{STAGE}: {len(data)} training samples ({len(groups)} scenes with pairs), {len(val['local'])} validation "
          f"probes of {len(val['names'])} samples (mean panorama log MAE {base['log_mae']:.4f}); step {step}, "
          f"{elapsed / 3600:.2f} h wall, {(cpu_s + eval_cpu_s) / 3600:.2f} CPU h ({threads} threads), best "
          f"validation {best:.4f}", flush=True)

    def log(row: dict) -> None:
        with open(log_path, "a") as f:
            f.write(json.dumps(row) + "\n")

    def save_model(extra: dict, path: Path = model_path) -> None:
        rec = {**record_base, "steps": step, "wall_s": round(elapsed, 1), "cpu_s": round(cpu_s, 1),
               "eval_cpu_s": round(eval_cpu_s, 1), "threads": threads, "batch": cfg.batch,
               "s_per_step": round(elapsed / max(step, 1), 3), "cpu_s_per_step": round(cpu_s / max(step, 1), 3),
               "probes_per_s": round(step * cfg.batch / max(elapsed, 1e-9), 2), "data": _data_seeds(data),
               "pairs": len(groups), "repacks": repacks, "val_history": history, "best_val_log_mae": best,
               "machine": cpu_info()["model"], "precision": precision, "precision_probe": probe, **extra}
        m.meta.setdefault("stages", {})[record] = rec
        m.meta["random_weights"] = False
        m.save(path)

    def checkpoint() -> None:
        _save_atomic({"step": step, "elapsed": elapsed, "cpu_s": cpu_s, "eval_cpu_s": eval_cpu_s,
                      "module": mod.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                      "gen": g.get_state(), "history": history, "best": best, "repacks": repacks, "lr_cut_at": cuts.cut_at,
                      "precision": precision, "precision_probe": json.dumps(probe)}, state_path)
        rows = [json.loads(r) for r in log_path.read_text().splitlines() if r.strip()] if log_path.exists() else []
        plot_curve(rows, run / f"{STAGE}_curve.png", "stage 2 on probes", "loss/app", "train appearance loss (T)",
                   baseline=("mean_panorama_log_mae", "mean panorama of the validation probes"))
        save_model({"latest": True}, run / "latest.pt")

    def evaluate() -> dict:
        f = local_figures(m, val, batch=cfg.val_batch)
        f["mean_panorama_log_mae"] = base["log_mae"]
        f["log_mae_ratio_to_mean_panorama"] = f["log_mae"] / max(base["log_mae"], 1e-12)
        return f

    reason = None
    t_ckpt, t_last = time.time(), time.time()
    while reason is None:
        if step >= cfg.steps:
            reason = f"steps {cfg.steps}"
            break
        if (cpu_s + eval_cpu_s) / threads >= cfg.max_hours * 3600:
            reason = f"time cap {cfg.max_hours} h of {threads} cores"
            break
        t0, c0 = time.time(), time.process_time()
        with autocast(precision, "cpu"):
            losses = mod(*S.stage2_batch(data, groups, cfg, g))
        total = losses["total"]
        if not torch.isfinite(total):
            raise FloatingPointError(f"{STAGE}: non-finite loss at step {step}: { {k: float(v) for k, v in losses.items()} }")
        opt.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(params, 10.0)
        opt.step()
        step += 1
        elapsed += time.time() - t0
        cpu_s += time.process_time() - c0
        if step % cfg.log_every == 0:
            log({"step": step, "time": round(time.time(), 1), "elapsed_s": round(elapsed, 1), "cpu_s": round(cpu_s, 1),
                 "s_per_step": round((time.time() - t_last) / cfg.log_every, 3), "lr": opt.param_groups[0]["lr"],
                 **{f"loss/{k}": round(float(v.detach()), 6) for k, v in losses.items()}})
            if progress:
                print(f"step {step} loss {float(total):.4f} {(time.time() - t_last) / cfg.log_every:.2f} s/step",
                      flush=True)
            t_last = time.time()
        if step % cfg.eval_every == 0:
            t0, c0 = time.time(), time.process_time()
            f = evaluate()
            eval_cpu_s += time.process_time() - c0
            history.append(f["log_mae"])
            stop = cuts.evaluated(history, sched, opt, cfg)
            log({"step": step, "time": round(time.time(), 1), "elapsed_s": round(elapsed, 1),
                 "eval_s": round(time.time() - t0, 1), "val": f["log_mae"], "val_figures": f,
                 "lr": opt.param_groups[0]["lr"]})
            print(f"eval step {step}: validation log MAE {f['log_mae']:.4f} ({f['log_mae_ratio_to_mean_panorama']:.2f}x "
                  f"the mean panorama), silhouette IoU {f['silhouette_iou']:.3f}, fixed pattern "
                  f"{f['fixed_pattern']:.4f}, lr {opt.param_groups[0]['lr']:.2e}", flush=True)
            if f["log_mae"] < best:
                best = f["log_mae"]
                save_model({"best_step": step, "best_val_figures": f})
            if stop:
                reason = stop
            now = len(list_samples(data_dir))
            if reason is None and now >= n_listed * (1 + cfg.repack_frac):
                data, groups = load_training_data(data_dir, progress)  # the new pack removes the old one
                n_listed = now
                repacks.append({"step": step, "samples": len(data), "pairs": len(groups)})
                print(f"{STAGE}: packed again: {len(data)} training samples ({len(groups)} scenes with pairs)",
                      flush=True)
            checkpoint()
            t_ckpt = t_last = time.time()  # the next row's s/step: training steps only
        elif time.time() - t_ckpt > cfg.ckpt_minutes * 60:
            checkpoint()
            t_ckpt = t_last = time.time()
    checkpoint()
    if not model_path.exists():  # stopped before any evaluation: keep what there is
        save_model({"best_step": None})
    m2 = LightingModel.load(model_path)
    rec = m2.meta["stages"][record]
    rec.update(done=True, stop_reason=reason, steps_total=step, wall_s_total=round(elapsed, 1),
               cpu_s_total=round(cpu_s, 1), eval_cpu_s_total=round(eval_cpu_s, 1), val_history=history,
               data_latest=_data_seeds(data), repacks=repacks, precision=precision, precision_probe=probe)
    m2.save(model_path)
    m.load_state_dicts(m2.state_dicts(), source=str(model_path), strict_parts=True)  # the caller holds the best
    m.meta = m2.meta
    print(f"{STAGE}: stopped at step {step} ({reason}); best validation log MAE {best:.4f} -> {model_path}", flush=True)
    return rec
