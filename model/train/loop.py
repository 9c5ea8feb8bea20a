"""One plain, resumable training loop shared by the stages (Lightning's plain-torch example in spirit).

Resumable from ``{run}/{stage}.state.pt`` (written atomically every ``ckpt_minutes``); logs every ``log_every``
steps to ``{run}/{stage}.jsonl`` and draws ``{run}/{stage}_loss.png``; multi-process with ``torchrun``
(DistributedDataParallel over gloo on CPU, NCCL on CUDA): each process draws its own batches, gradients are
averaged, rank 0 writes the files.

Precision (model.runtime's policy): ``cfg.precision`` "fp32" / "bf16" as given; "auto" (unless
``URBANLIGHT_PRECISION`` fixes it) is decided by an interleaved probe at the start of a run
(:func:`model.runtime.probe_training`: warm-up, then at least 3 pairs of full steps without the optimizer update, on
a batch of its own, the module's state restored afterwards): bf16 only where it is at least 1.2x faster. Both
timings are logged, written to ``{run}/{stage}.precision.json``, returned in the summary and kept in the resumable
state, so a resumed run keeps its precision.
"""

from __future__ import annotations

import copy
import json
import math
import os
import time
from pathlib import Path
from typing import Callable

import torch
import torch.distributed as dist
from torch import nn

from model.runtime import PRECISION_ENV, autocast, choose_precision, probe_training

__all__ = ["dist_setup", "dist_teardown", "is_main", "train_loop", "plot_losses"]


def dist_setup(device: str) -> tuple[int, int]:
    """Initialise torch.distributed from torchrun's environment; returns (rank, world_size)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        backend = "nccl" if torch.device(device).type == "cuda" else "gloo"
        dist.init_process_group(backend=backend)
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def dist_teardown() -> None:
    """Wait for every rank, then close the process group (a rank exiting with gloo's threads alive can abort)."""
    if dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


def is_main() -> bool:
    return not dist.is_initialized() or dist.get_rank() == 0


def _save_atomic(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def plot_losses(jsonl: Path, png: Path) -> None:
    """Loss curves (log scale) of every logged term."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # plotting is optional at run time
        return
    rows = [json.loads(line) for line in jsonl.read_text().splitlines() if line.strip()]
    if not rows:
        return
    keys = [k for k in rows[-1] if k.startswith("loss/")]
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=100)
    steps = [r["step"] for r in rows]
    for k in keys:
        ax.plot(steps, [max(r.get(k, float("nan")), 1e-8) for r in rows], label=k[5:], lw=1.2 if k == "loss/total" else 0.8)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_title(png.stem)
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)


def _to_device(batch: tuple, device) -> tuple:
    return tuple(x.to(device) if torch.is_tensor(x) else
                 ({k: (v.to(device) if torch.is_tensor(v) else v) for k, v in x.items()} if isinstance(x, dict) else x)
                 for x in batch)


PROBE_PAIRS = 3
"""Timed pairs of steps (fp32, bf16) of the training ``auto`` precision probe."""


def decide_precision(requested: str, module: nn.Module, batch_fn: Callable[[torch.Generator], tuple], seed: int,
                     device: str = "cpu", pairs: int = PROBE_PAIRS) -> tuple[str, dict]:
    """The precision a run trains in and how it was decided: an explicit request (or ``URBANLIGHT_PRECISION``) as
    given; "auto" by :func:`model.runtime.probe_training` on one batch drawn with a generator of its own (the run's
    batches are unchanged); the module's parameters and buffers (BatchNorm statistics) are restored afterwards and
    its gradients cleared, the global random state kept. With several processes rank 0's decision is broadcast."""
    p = choose_precision(requested, device)
    if requested != "auto" or os.environ.get(PRECISION_ENV, "auto").strip().lower() not in ("", "auto"):
        return p, {"precision": p, "reason": f"precision={requested!r}" + (
            f" ({PRECISION_ENV}={os.environ.get(PRECISION_ENV)})" if requested == "auto" else ""), "probed": False}
    batch = _to_device(batch_fn(torch.Generator().manual_seed(seed + 7919)), device)
    saved, rng = copy.deepcopy(module.state_dict()), torch.random.get_rng_state()
    was_training = module.training
    module.train()

    def step(prec: str) -> None:
        with autocast(prec, device):
            total = module(*batch)["total"]
        module.zero_grad(set_to_none=True)
        total.backward()
        if torch.device(device).type == "cuda":
            torch.cuda.synchronize()

    try:
        info = {**probe_training(step, pairs=pairs, device=device), "probed": True}
    finally:
        module.zero_grad(set_to_none=True)
        module.load_state_dict(saved)
        module.train(was_training)
        torch.random.set_rng_state(rng)
    if dist.is_initialized():
        flag = torch.tensor([1.0 if info["precision"] == "bf16" else 0.0])
        dist.broadcast(flag, 0)
        info["precision"] = "bf16" if flag.item() > 0 else "fp32"
    return info["precision"], info


def train_loop(stage: str, module: nn.Module, param_groups: list[dict], batch_fn: Callable[[torch.Generator], tuple],
               cfg, run_dir: Path, device: str = "cpu", on_checkpoint: Callable[[int, dict], None] | None = None,
               progress: bool = True, max_minutes: float | None = None) -> dict:
    """Train ``module`` (whose forward(*batch) returns a loss dict with "total") for ``cfg.steps`` steps.

    With ``max_minutes``, the step count is cut after 10 timed steps so that this invocation ends within the
    budget; the learning-rate schedule follows the cut (it still decays to its final value).

    Returns a summary {steps, wall_s, samples_per_s, precision, world_size, last losses}.
    """
    rank, world = dist_setup(device)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    module.to(device).train()
    frozen = getattr(module, "_frozen", ())  # a stage's frozen networks, kept out of its parameters: same device
    for net in (frozen.values() if isinstance(frozen, dict) else frozen):
        net.to(device)
    opt = torch.optim.Adam(param_groups, lr=cfg.lr, weight_decay=cfg.weight_decay)
    planned = [cfg.steps]  # mutable: a time budget may shorten the run (and its schedule)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: cfg.lr_final_frac + (1 - cfg.lr_final_frac) * 0.5 * (1 + math.cos(math.pi * min(1.0, s / max(1, planned[0])))))
    g = torch.Generator().manual_seed(cfg.seed + 1000 * rank)
    state_path = run_dir / f"{stage}.state.pt"
    log_path = run_dir / f"{stage}.jsonl"
    step, elapsed = 0, 0.0
    st = torch.load(state_path, map_location="cpu", weights_only=True) if state_path.exists() else None
    if st is not None and st.get("precision") in ("fp32", "bf16"):  # a resumed run keeps its precision
        precision = st["precision"]
        probe = {**json.loads(st.get("precision_probe") or "{}"), "resumed": True}
    else:
        precision, probe = decide_precision(cfg.precision, module, batch_fn, cfg.seed + 1000 * rank, device)
    if is_main():
        (run_dir / f"{stage}.precision.json").write_text(json.dumps(probe, indent=1) + "\n")
        if probe.get("probed"):
            print(f"{stage}: precision {precision}: fp32 steps {[round(t, 3) for t in probe['fp32_s']]} s, bf16 steps "
                  f"{[round(t, 3) for t in probe['bf16_s']]} s; {probe['reason']}", flush=True)
    if st is not None:
        module.load_state_dict(st["module"])
        opt.load_state_dict(st["opt"])
        sched.load_state_dict(st["sched"])
        g.set_state(st["gen"][rank] if isinstance(st["gen"], list) and len(st["gen"]) > rank else st["gen"][0])
        step, elapsed = int(st["step"]), float(st["elapsed"])
        if is_main() and log_path.exists():  # drop rows logged after the checkpoint we resume from
            rows = [r for r in log_path.read_text().splitlines() if r.strip() and json.loads(r)["step"] <= step]
            log_path.write_text("".join(r + "\n" for r in rows))
    ddp = module
    if world > 1:
        ddp = nn.parallel.DistributedDataParallel(module, find_unused_parameters=False)
    params = [p for grp in param_groups for p in grp["params"]]

    def checkpoint():
        gens = [g.get_state()]
        if world > 1:
            gens = [torch.empty_like(gens[0]) for _ in range(world)]
            dist.all_gather(gens, g.get_state())
        if is_main():
            _save_atomic({"step": step, "elapsed": elapsed, "module": module.state_dict(), "opt": opt.state_dict(),
                          "sched": sched.state_dict(), "gen": gens,
                          "precision": precision, "precision_probe": json.dumps(probe)}, state_path)
            if log_path.exists():
                plot_losses(log_path, run_dir / f"{stage}_loss.png")
            if on_checkpoint is not None:
                on_checkpoint(step, summary())

    def summary() -> dict:
        return {"steps": step, "wall_s": round(elapsed, 1), "batch": cfg.batch, "world_size": world,
                "samples_per_s": round(step * cfg.batch * world / max(elapsed, 1e-9), 3), "precision": precision,
                "precision_probe": probe, "device": str(device), "last": last}

    bar = None
    if progress and is_main():
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=step, desc=stage, unit="step", dynamic_ncols=True)
    last: dict = {}
    t_ckpt = t_start = time.time()
    start_step = step
    while step < planned[0]:
        t0 = time.time()
        batch = _to_device(batch_fn(g), device)
        with autocast(precision, device):
            losses = ddp(*batch)
        total = losses["total"]
        if not torch.isfinite(total):
            raise FloatingPointError(f"{stage}: non-finite loss at step {step}: { {k: float(v) for k, v in losses.items()} }")
        opt.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(params, 10.0)
        opt.step()
        sched.step()
        step += 1
        elapsed += time.time() - t0
        if max_minutes is not None and step - start_step == 10:
            per_step = (time.time() - t_start) / 10
            fit = step + int(max(0.0, max_minutes * 60 - (time.time() - t_start)) / per_step)
            if fit < planned[0]:
                planned[0] = max(step, fit)
                if bar is not None:
                    bar.total = planned[0]
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{total.item():.4f}")
        if step % cfg.log_every == 0 or step == planned[0]:
            last = {f"loss/{k}": round(float(v.detach()), 6) for k, v in losses.items()}
            if is_main():
                row = {"step": step, "time": round(time.time(), 1), "elapsed_s": round(elapsed, 2),
                       "lr": sched.get_last_lr()[0], **last,
                       "samples_per_s": round(cfg.batch * world * step / max(elapsed, 1e-9), 3)}
                with open(log_path, "a") as f:
                    f.write(json.dumps(row) + "\n")
        due = torch.tensor([float(time.time() - t_ckpt > cfg.ckpt_minutes * 60)])
        if world > 1:
            dist.broadcast(due, 0)  # every rank checkpoints at the same step
        if due.item() > 0:
            checkpoint()
            t_ckpt = time.time()
    checkpoint()
    if bar is not None:
        bar.close()
    return summary()
