"""Stage 1, preset ``plateau``: on sky domes until it reconstructs (validation domes, a plateau schedule, a stop
rule, a time cap).

    python -m model.train stage1 --preset plateau --run R --domes ~/.cache/urbanlight/data/domes \
        --val ~/.cache/urbanlight/data/domes_val

The same command resumes a run (from ``{run}/stage1p.state.pt``, written atomically every ``ckpt_minutes``). What
it does:

- the loss is stage 1's (:class:`model.train.stages.Stage1`, info encoders included), on batches of the training
  shards rotated in azimuth by a random whole number of columns (the dome and its sun together) and through stage
  1's radiometric distortion, in ``cfg.precision`` ("auto": bf16 only where the start-of-run probe of
  :func:`model.train.loop.decide_precision` measures it >= 1.2x faster; a resumed run keeps its precision;
  evaluations in fp32);
- every ``eval_every`` steps the composed reconstruction (encode → decode at the true sun, P_sky (1 - M_sun) +
  P_sun) of the first ``val_n`` validation domes is scored by :func:`model.eval.autoencoders.global_figures`; the
  validation figure is its ``log_mae``; ``ReduceLROnPlateau`` (factor ``lr_factor``, patience ``lr_patience``
  evaluations) follows it;
- stop rule: the run stops when the best validation figure improved by less than ``stop_rel`` (1 %) over the last
  ``stop_window`` (3) evaluations once a cut learning rate has run for ``lr_patience + 1`` evaluations (the
  schedule's own measure of a rate that no longer helps; the first rate alone never stops the run, a rate at
  ``lr_min`` counts as cut), or when the training time (summed over resumptions, in hours of the process's
  cores: CPU time / threads) reaches ``max_hours``;
- the run's ``model.pt`` (a SPEC §6 checkpoint) holds the networks of the best validation evaluation, its
  ``meta.stages.stage1`` the record (steps, wall time, s/step, the validation curve, the stop reason);
  ``latest.pt`` the networks of the last training checkpoint (for a look at a run between evaluations);
- logs: ``{run}/stage1p.jsonl`` (training rows every ``log_every`` steps, evaluation rows with ``"val"``) and
  ``{run}/stage1p_curve.png``; shards added to the training directory while the run goes are picked up at the
  next evaluation.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import torch

from model.eval.autoencoders import global_figures, load_domes, reconstruct
from model.facade import LightingModel
from model.lighting.panorama import PANO_W, roll_azimuth
from model.nets import build_info_encoders
from model.runtime import autocast, cpu_info
from model.train import stages as S
from model.data.augment import rotate_dir_z
from model.train.config import Stage1PlateauConfig, to_dict
from model.train.loop import decide_precision
from model.data.samples import DomeSource

__all__ = ["STAGE", "LrCuts", "plot_curve", "rotated_batch", "stop_rule", "train_stage1"]

STAGE = "stage1p"
"""File stem of the run's state, log and curve."""


def stop_rule(history: list[float], window: int = 3, rel: float = 0.01, since_cut: int | None = None,
              settle: int = 0) -> bool:
    """True when the best of ``history`` (lower is better) is less than ``rel`` better than the best before the
    last ``window`` evaluations (needs more than ``window`` of them).

    With ``settle > 0`` the learning rate must have had its chance first: the rule holds only once the rate has been
    cut (or sits at its floor) and the rate in force has run for at least ``settle`` evaluations. ``since_cut`` is
    the number of evaluations since the latest cut took effect (for a rate at its floor, since the start), None
    while the rate has not been cut."""
    if settle > 0 and (since_cut is None or since_cut < settle):
        return False
    if len(history) <= window:
        return False
    before, now = min(history[:-window]), min(history)
    return now > before * (1.0 - rel)


class LrCuts:
    """Where ``ReduceLROnPlateau`` cut the learning rate, for :func:`stop_rule`'s ``since_cut``.

    ``cut_at`` is the length of the validation history when the latest cut took effect (None: never cut). A state
    saved without it, whose rate is below the configured start, is taken as cut at its last evaluation."""

    def __init__(self, cut_at: int | None = None) -> None:
        self.cut_at = cut_at

    @classmethod
    def resumed(cls, st: dict, lr: float, lr_start: float, n_evals: int) -> "LrCuts":
        if "lr_cut_at" in st:
            return cls(st["lr_cut_at"])
        return cls(n_evals if lr < lr_start else None)

    def since(self, n_evals: int, lr: float, lr_min: float) -> int | None:
        """Evaluations run at the rate in force: since the latest cut, since the start at the floor, else None."""
        if self.cut_at is not None:
            return n_evals - self.cut_at
        return n_evals if lr <= lr_min else None

    def step(self, sched, opt, value: float, n_evals: int) -> None:
        """``sched.step(value)``, recording a cut of the first parameter group's rate."""
        before = opt.param_groups[0]["lr"]
        sched.step(value)
        if opt.param_groups[0]["lr"] < before:
            self.cut_at = n_evals

    def evaluated(self, history: list[float], sched, opt, cfg) -> str | None:
        """After an evaluation appended to ``history``: the stop reason where :func:`stop_rule` holds (judged at
        the rate that ran, ``settle = cfg.lr_patience + 1``), else None; then the scheduler steps on it."""
        since = self.since(len(history), opt.param_groups[0]["lr"], cfg.lr_min)
        stop = stop_rule(history, cfg.stop_window, cfg.stop_rel, since_cut=since, settle=cfg.lr_patience + 1)
        self.step(sched, opt, history[-1], len(history))
        return (f"validation better by < {cfg.stop_rel:.0%} over {cfg.stop_window} evaluations, after a cut learning "
                "rate had run") if stop else None


def rotated_batch(domes: DomeSource, cfg: Stage1PlateauConfig, g: torch.Generator):
    """``cfg.batch`` random domes, each rotated in azimuth (with probability ``rotate_p``) by a random whole number
    of columns with its sun, then :func:`model.train.stages.stage1_batch` (distortion)."""
    idx = torch.randint(len(domes), (cfg.batch,), generator=g).numpy()
    b = domes.batch(idx)
    if cfg.rotate_p > 0:
        ks = torch.randint(PANO_W, (cfg.batch,), generator=g)
        ks = torch.where(torch.rand(cfg.batch, generator=g) < cfg.rotate_p, ks, torch.zeros_like(ks))
        b["dome"] = torch.stack([roll_azimuth(b["dome"][i], int(k)) for i, k in enumerate(ks)])
        b["sun_dir"] = rotate_dir_z(b["sun_dir"], ks.to(b["sun_dir"].dtype) * (2 * math.pi / PANO_W))
    return S.stage1_batch(b, cfg, g)


def _save_atomic(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def plot_curve(rows: list[dict], png: Path, title: str, train_key: str, train_label: str, train_scale: float = 1.0,
               baseline: tuple[str, str] | None = None) -> None:
    """A plateau run's curve (log scale): the training rows' ``train_key`` times ``train_scale`` and the evaluation
    rows' ``val``; with ``baseline`` = (figure, label), a dashed line at the last evaluation's ``val_figures[figure]``.
    Nothing is drawn without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    tr = [r for r in rows if "loss/total" in r]
    va = [r for r in rows if "val" in r]
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=100)
    if tr:
        ax.plot([r["step"] for r in tr], [r[train_key] * train_scale for r in tr], lw=0.6, label=train_label)
    if va:
        ax.plot([r["step"] for r in va], [r["val"] for r in va], "o-", lw=1.5, label="validation log MAE (T)")
        base = va[-1].get("val_figures", {}).get(baseline[0]) if baseline else None
        if base:
            ax.axhline(base, color="grey", ls="--", lw=1, label=baseline[1])
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if tr or va:
        ax.legend()
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)


def train_stage1(m: LightingModel, run: Path, domes_dir: Path, val_dir: Path, cfg: Stage1PlateauConfig,
                 record: str = "stage1", seed: int = 0, progress: bool = True) -> dict:
    """Train (or resume) stage 1 of the run's model ``m`` in ``run`` until the stop rule or the cap; the run's
    ``model.pt`` keeps the best validation networks with the record ``meta.stages[record]``, which is returned; ``m``
    holds those networks and that meta on return."""
    run = Path(run)
    run.mkdir(parents=True, exist_ok=True)
    state_path, log_path, model_path = run / f"{STAGE}.state.pt", run / f"{STAGE}.jsonl", run / "model.pt"
    st = torch.load(state_path, map_location="cpu", weights_only=True) if state_path.exists() else None
    torch.manual_seed(seed)
    mod = S.Stage1(m, build_info_encoders(m.cfg), cfg).train()
    main_p = [p for n, p in mod.named_parameters() if not n.startswith(("sky_info", "sun_info"))]
    info_p = [p for n, p in mod.named_parameters() if n.startswith(("sky_info", "sun_info"))]
    for p in mod.parameters():
        p.requires_grad_(True)
    opt = torch.optim.Adam([{"params": main_p}, {"params": info_p, "lr": cfg.lr * cfg.info_lr_mult}], lr=cfg.lr)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=cfg.lr_factor,
                                                       patience=cfg.lr_patience, min_lr=cfg.lr_min)
    g = torch.Generator().manual_seed(cfg.seed + seed)
    step, elapsed, cpu_s, history, best = 0, 0.0, 0.0, [], math.inf
    cuts = LrCuts()
    threads = torch.get_num_threads()
    if st is not None:
        mod.load_state_dict(st["module"])
        opt.load_state_dict(st["opt"])
        sched.load_state_dict(st["sched"])
        g.set_state(st["gen"])
        step, elapsed, cpu_s = int(st["step"]), float(st["elapsed"]), float(st.get("cpu_s", 0.0))
        history, best = list(st["history"]), float(st["best"])
        cuts = LrCuts.resumed(st, opt.param_groups[0]["lr"], cfg.lr, len(history))
        precision = st.get("precision", "fp32")  # a resumed run keeps its precision (fp32 before it was recorded)
        probe = {**json.loads(st.get("precision_probe") or "{}"), "resumed": True}
        if log_path.exists():  # drop rows logged after the checkpoint
            keep = [r for r in log_path.read_text().splitlines() if r.strip() and json.loads(r)["step"] <= step]
            log_path.write_text("".join(r + "\n" for r in keep))
    domes = DomeSource(domes_dir)
    n_shards = len(list(Path(domes_dir).glob("*.npz")))
    if st is None:
        precision, probe = decide_precision(cfg.precision, mod, lambda gg: rotated_batch(domes, cfg, gg), cfg.seed + seed)
        (run / f"{STAGE}.precision.json").write_text(json.dumps(probe, indent=1) + "\n")
    print(f"{STAGE}: training precision {precision} ({probe.get('reason', '')})", flush=True)
    val = load_domes(val_dir, cfg.val_n)
    record_base = {"config": to_dict(cfg), "dome_dir": str(domes_dir), "val_dir": str(val_dir), "val_n": len(val["dome"]),
                   "loss": "model.train.stages.Stage1", "stage": "stage1", "preset": "plateau"}
    print(f"{STAGE}: {len(domes)} training domes ({n_shards} shards), {len(val['dome'])} validation domes; "
          f"step {step}, {elapsed / 3600:.2f} h wall, {cpu_s / 3600:.2f} CPU h ({threads} threads), best validation "
          f"{best:.4f}", flush=True)

    def log(row: dict) -> None:
        with open(log_path, "a") as f:
            f.write(json.dumps(row) + "\n")

    def checkpoint() -> None:
        _save_atomic({"step": step, "elapsed": elapsed, "cpu_s": cpu_s, "module": mod.state_dict(), "opt": opt.state_dict(),
                      "sched": sched.state_dict(), "gen": g.get_state(), "history": history, "best": best,
                      "lr_cut_at": cuts.cut_at, "precision": precision, "precision_probe": json.dumps(probe)}, state_path)
        rows = [json.loads(r) for r in log_path.read_text().splitlines() if r.strip()] if log_path.exists() else []
        plot_curve(rows, run / f"{STAGE}_curve.png", "stage 1 on domes", "loss/hdr", "train hdr L1 (T) / w", 0.1)
        save_model({"latest": True}, run / "latest.pt")

    def save_model(extra: dict, path: Path = model_path) -> None:
        rec = {**record_base, "steps": step, "wall_s": round(elapsed, 1), "cpu_s": round(cpu_s, 1),
               "threads": threads, "batch": cfg.batch, "s_per_step": round(elapsed / max(step, 1), 3),
               "cpu_s_per_step": round(cpu_s / max(step, 1), 3), "domes": len(domes), "val_history": history,
               "best_val_log_mae": best, "machine": cpu_info()["model"], "precision": precision,
               "precision_probe": probe, **extra}
        m.meta.setdefault("stages", {})[record] = rec
        m.meta["random_weights"] = False
        m.save(path)

    def evaluate() -> dict:
        was = mod.training
        mod.eval()
        H_hat = reconstruct(m, val["dome"], val["sun_dir"], val["sunny"])
        mod.train(was)
        return global_figures(H_hat, val["dome"], val["sun_dir"], val["sunny"])

    reason = None
    t_ckpt, t_last = time.time(), time.time()
    while reason is None:
        if step >= cfg.steps:
            reason = f"steps {cfg.steps}"
            break
        if cpu_s / threads >= cfg.max_hours * 3600:
            reason = f"time cap {cfg.max_hours} h of {threads} cores"
            break
        t0, c0 = time.time(), time.process_time()
        with autocast(precision, "cpu"):
            losses = mod(*rotated_batch(domes, cfg, g))
        total = losses["total"]
        if not torch.isfinite(total):
            raise FloatingPointError(f"{STAGE}: non-finite loss at step {step}: { {k: float(v) for k, v in losses.items()} }")
        opt.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(main_p + info_p, 10.0)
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
            f = evaluate()
            history.append(f["log_mae"])
            stop = cuts.evaluated(history, sched, opt, cfg)
            log({"step": step, "time": round(time.time(), 1), "elapsed_s": round(elapsed, 1), "val": f["log_mae"],
                 "val_figures": f, "lr": opt.param_groups[0]["lr"]})
            print(f"eval step {step}: validation log MAE {f['log_mae']:.4f}, colour {f['colour_angle_deg']:.2f} deg, "
                  f"sun colour {f.get('sun_colour_deg')}, lr {opt.param_groups[0]['lr']:.2e}", flush=True)
            if f["log_mae"] < best:
                best = f["log_mae"]
                save_model({"best_step": step, "best_val_figures": f})
            if stop:
                reason = stop
            new = len(list(Path(domes_dir).glob("*.npz")))
            if new != n_shards:
                domes, n_shards = DomeSource(domes_dir), new
                print(f"{STAGE}: reloaded {len(domes)} training domes ({n_shards} shards)", flush=True)
            checkpoint()
            t_ckpt = time.time()
        elif time.time() - t_ckpt > cfg.ckpt_minutes * 60:
            checkpoint()
            t_ckpt = time.time()
    checkpoint()
    if not model_path.exists():  # stopped before any evaluation: keep what there is
        save_model({"best_step": None})
    m2 = LightingModel.load(model_path)
    rec = m2.meta["stages"][record]
    rec.update(done=True, stop_reason=reason, steps_total=step, wall_s_total=round(elapsed, 1),
               cpu_s_total=round(cpu_s, 1), val_history=history, domes=len(domes), precision=precision,
               precision_probe=probe)
    m2.save(model_path)
    m.load_state_dicts(m2.state_dicts(), source=str(model_path), strict_parts=True)  # the caller holds the best
    m.meta = m2.meta
    print(f"{STAGE}: stopped at step {step} ({reason}); best validation log MAE {best:.4f} -> {model_path}", flush=True)
    return rec

