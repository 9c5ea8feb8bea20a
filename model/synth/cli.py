"""Command line of the synthetic-data generator: generate, domes, check, bench.

    python -m model.synth generate --out DIR --seeds A:B [--lightings 2] [--quality default] [--shard k/n]
                                   [--contact-sheet PNG]
    python -m model.synth domes --out DIR --seeds A:B [--per-shard 1000]
    python -m model.synth check DIR [--target N]
    python -m model.synth bench [--quality default] [--n 4]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from model.synth import GENERATOR_VERSION
from model.synth.render import QUALITY_NAMES

__all__ = ["main", "urbanlight_home", "parse_seeds"]


def urbanlight_home() -> Path:
    return Path(os.environ.get("URBANLIGHT_HOME", "~/.cache/urbanlight")).expanduser()


def parse_seeds(s: str) -> range:
    """'A:B' -> range(A, B) (B exclusive); 'A' -> range(A, A+1)."""
    if ":" in s:
        a, b = s.split(":", 1)
        return range(int(a), int(b))
    return range(int(s), int(s) + 1)


def parse_shard(s: str | None) -> tuple[int, int]:
    if not s:
        return 0, 1
    k, n = (int(v) for v in s.split("/"))
    if not (0 <= k < n):
        raise SystemExit(f"--shard {s}: need 0 <= k < n")
    return k, n


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.TimeoutExpired):
        pass
    return platform.processor() or "unknown"


def _write_manifest(out: Path, kind: str, config: dict, seeds: range, extra: dict | None = None) -> None:
    man = out / "manifest.json"
    data = {}
    if man.exists():
        try:
            data = json.loads(man.read_text())
        except json.JSONDecodeError:
            data = {}
    runs = data.get("runs", [])
    runs.append({"seeds": [seeds.start, seeds.stop], "config": config, "started": time.strftime("%Y-%m-%d %H:%M:%S"),
                 "generator_version": GENERATOR_VERSION, "host_cpu": cpu_model(), **(extra or {})})
    data.update({"kind": kind, "generator_version": GENERATOR_VERSION, "config": config, "runs": runs})
    tmp = man.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, man)


@contextlib.contextmanager
def one_torch_thread():
    """Torch on one thread while rendering: its label ops (tone curve, sun splat) are tiny, and OpenMP workers that
    spin between them take the cores from Mitsuba's and OIDN's threads. Element-wise results do not depend on the
    thread count (the written files are byte-identical); the previous count is restored."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def cmd_generate(a) -> int:
    with one_torch_thread():
        return _generate(a)


def _generate(a) -> int:
    from tqdm import tqdm

    from model.synth.generate import GenConfig, render_scene, sample_complete, sample_name, write_sample
    from model.synth.render import Renderer

    out = Path(a.out).expanduser() if a.out else urbanlight_home() / "data" / "train"
    out.mkdir(parents=True, exist_ok=True)
    seeds = parse_seeds(a.seeds)
    k, n = parse_shard(a.shard)
    mine = [s for s in seeds if s % n == k]
    if out.name.startswith("train"):  # a training set: the scenes kept for evaluation would only be left out
        from model.splits import HELDOUT_SCENES, VALIDATION_SPLITS, reserved_seed

        kept = [s for s in mine if reserved_seed(s) is None]
        if len(kept) < len(mine):
            print(f"warning: {len(mine) - len(kept)} scenes reserved for evaluation (validation {list(VALIDATION_SPLITS)}, "
                  f"held-out {HELDOUT_SCENES}, half-open) skipped: training packs leave them out; render them into "
                  "a directory not named train*", flush=True)
        mine = kept
    w, h = (int(v) for v in a.size.lower().split("x"))
    cfg = GenConfig(quality=a.quality, lightings=a.lightings, n_pixels=a.pixels, width=w, height=h,
                    photo_only=a.photo_only)
    _write_manifest(out, "samples", cfg.to_json(), seeds, {"shard": f"{k}/{n}"})
    todo = [s for s in mine if not all(sample_complete(out / sample_name(s, li), cfg.n_pixels)
                                       for li in range(cfg.lightings))]
    print(f"{len(mine)} scenes in shard, {len(mine) - len(todo)} complete, {len(todo)} to render -> {out}",
          flush=True)
    if not todo:
        if a.contact_sheet:
            _contact(out, a.contact_sheet)
        return 0
    R = Renderer(a.quality, threads=a.threads, n_probes=cfg.n_pixels, width=w, height=h)
    print(f"variant {R.variant}", flush=True)
    t0 = time.time()
    done = 0
    bar = tqdm(todo, unit="scene", dynamic_ncols=True, mininterval=5)
    failed = []
    for s in bar:
        need = [li for li in range(cfg.lightings) if not sample_complete(out / sample_name(s, li), cfg.n_pixels)]
        try:
            for smp in render_scene(R, s, cfg, need):
                write_sample(smp, out)
                done += 1
        except Exception:  # noqa: BLE001 - one bad scene must not stop an unattended run
            import traceback

            failed.append(s)
            print(f"\nseed {s} failed:\n{traceback.format_exc()}", flush=True)
            if len(failed) > 20 and len(failed) > 0.2 * (done + len(failed)):
                raise
        bar.set_postfix(s_per_sample=f"{(time.time() - t0) / max(done, 1):.2f}")
    if failed:
        print(f"{len(failed)} scenes failed: {failed[:50]}", flush=True)
    print(f"done: {done} samples in {time.time() - t0:.1f} s ({(time.time() - t0) / max(done, 1):.2f} s/sample)",
          flush=True)
    if a.contact_sheet:
        _contact(out, a.contact_sheet)
    return 0


def _contact(out: Path, png: str) -> None:
    from model.synth.preview import contact_sheet

    contact_sheet(out, png)
    print(f"contact sheet -> {png}")


def cmd_domes(a) -> int:
    from model.synth.domes import write_dome_shards

    out = Path(a.out).expanduser() if a.out else urbanlight_home() / "data" / "domes"
    seeds = parse_seeds(a.seeds)
    k, n = parse_shard(a.shard)
    write_dome_shards(out, seeds, per_shard=a.per_shard, shard=(k, n), threads=a.threads)
    return 0


def cmd_check(a) -> int:
    from model.synth.check import check_dataset

    rep = check_dataset(Path(a.dir).expanduser(), target=a.target, noise_samples=a.noise_samples,
                        study=Path(a.study).expanduser() if a.study else None)
    print(rep["text"])
    if a.json:
        Path(a.json).write_text(json.dumps({k: v for k, v in rep.items() if k != "text"}, indent=1))
    return 0 if not rep["errors"] else 1


def cmd_bench(a) -> int:
    with one_torch_thread():
        return _bench(a)


def _bench(a) -> int:
    import tempfile

    from model.synth.generate import GenConfig, render_scene, write_sample
    from model.synth.render import Renderer

    R = Renderer(a.quality, threads=a.threads)
    # as the data sets are rendered: photo-only sets one lighting per scene, full training sets two
    cfg = GenConfig(quality=a.quality, lightings=1 if a.photo_only else 2, photo_only=a.photo_only)
    render_scene(R, 2_000_000, cfg)  # warm-up: kernels compile
    times, cpu = [], []
    with tempfile.TemporaryDirectory() as td:
        for i in range(a.n):
            t = time.time()
            c = time.process_time()
            for smp in render_scene(R, 2_000_001 + i, cfg):
                write_sample(smp, Path(td))
            times.append((time.time() - t) / cfg.lightings)
            cpu.append((time.process_time() - c) / cfg.lightings)
    import numpy as np

    print(json.dumps({"quality": a.quality, "photo_only": bool(a.photo_only), "variant": R.variant, "s_per_sample_median": float(np.median(times)),
                      "s_per_sample_mean": float(np.mean(times)), "s_per_sample_max": float(np.max(times)),
                      "cpu_s_per_sample": float(np.median(cpu)),
                      "samples": a.n * cfg.lightings, "lightings_per_scene": cfg.lightings, "cpu": cpu_model(), "threads": a.threads or os.cpu_count(),
                      "load_avg": os.getloadavg(),
                      "note": "wall time includes waiting for other processes; cpu_s_per_sample / threads is the "
                              "wall time on otherwise idle cores"}, indent=1))
    return 0


def cmd_denoise_probes(a) -> int:
    from model.synth.upgrade import denoise_probes

    for d in a.data:
        if not Path(d).expanduser().is_dir():
            print(f"--data {d}: no such directory", file=sys.stderr)
            return 2
    for d in a.data:
        print(d, json.dumps(denoise_probes(Path(d))), flush=True)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model.synth", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="render samples (image, sky, probes, masks, meta)")
    g.add_argument("--out", default=None, help="output dir (default $URBANLIGHT_HOME/data/train)")
    g.add_argument("--seeds", required=True, help="A:B scene seeds (B exclusive)")
    g.add_argument("--lightings", type=int, default=2)
    g.add_argument("--pixels", type=int, default=4, help="probes per image (>= 4)")
    g.add_argument("--quality", default="default", choices=list(QUALITY_NAMES),
                   help="render settings; default: chosen for this machine's CPU class (model.synth.render)")
    g.add_argument("--shard", default=None, help="k/n: render seeds with seed %% n == k")
    g.add_argument("--threads", type=int, default=None)
    g.add_argument("--contact-sheet", default=None)
    g.add_argument("--photo-only", action="store_true",
                   help="photo-only samples (image, sky dome, visibility, meta; no probes): for the networks that "
                        "learn from the photo alone; write them to their own directory")
    g.add_argument("--size", default="320x240", help=argparse.SUPPRESS)  # tiny renders in tests
    g.set_defaults(fn=cmd_generate)
    d = sub.add_parser("domes", help="sky domes only (stage 1), npz shards")
    d.add_argument("--out", default=None, help="output dir (default $URBANLIGHT_HOME/data/domes)")
    d.add_argument("--seeds", required=True)
    d.add_argument("--per-shard", type=int, default=1000)
    d.add_argument("--shard", default=None)
    d.add_argument("--threads", type=int, default=None)
    d.set_defaults(fn=cmd_domes)
    c = sub.add_parser("check", help="validate a dataset and print statistics")
    c.add_argument("dir")
    c.add_argument("--target", type=int, default=None, help="target sample count (default from the seeds)")
    c.add_argument("--json", default=None)
    c.add_argument("--noise-samples", type=int, default=0,
                   help="measure the render-noise level of this many photos (e.g. 300; ~0.4 s each)")
    c.add_argument("--study", default=None, help="JSON of `denoise-study` to report beside the set")
    c.set_defaults(fn=cmd_check)
    b = sub.add_parser("bench", help="seconds per sample on this machine")
    b.add_argument("--quality", default="default", choices=list(QUALITY_NAMES),
                   help="render settings; default: chosen for this machine's CPU class (model.synth.render)")
    b.add_argument("--n", type=int, default=4, help="scenes (x2 lightings; photo-only x1)")
    b.add_argument("--photo-only", action="store_true", help="time photo-only samples (no probes)")
    b.add_argument("--threads", type=int, default=None)
    b.set_defaults(fn=cmd_bench)
    ds = sub.add_parser("denoise-study", help="clean photos against high-spp references of the same views")
    ds.add_argument("--seeds", required=True, help="A:B scene seeds (use development seeds, e.g. 2000600:2000610)")
    ds.add_argument("--ref-spp", type=int, default=1024)
    ds.add_argument("--threads", type=int, default=None)
    ds.add_argument("--json", default=None)
    ds.add_argument("--save", default=None, help="directory for each scene's arrays (SEED.npz: reference halves, "
                                                 "candidates, visibility, surface mask, albedo)")
    ds.set_defaults(fn=lambda a: __import__("model.synth.study", fromlist=["main_study"]).main_study(a))
    ps = sub.add_parser("probe-study", help="local-panorama labels against high-spp references of the same probes")
    ps.add_argument("--seeds", required=True, help="A:B scene seeds (use development seeds, e.g. 2000600:2000610)")
    ps.add_argument("--ref-spp", type=int, default=512)
    ps.add_argument("--threads", type=int, default=None)
    ps.add_argument("--json", default=None, help="write the result here (and each scene to JSON.rows.jsonl)")
    ps.set_defaults(fn=lambda a: __import__("model.synth.study", fromlist=["main_probe_study"]).main_probe_study(a))
    dp = sub.add_parser("denoise-probes", help="give a generator-0.4.0 set the denoised local-panorama labels of "
                                               "0.5.0, in place (resumable)")
    dp.add_argument("--data", required=True, action="append", help="a data set directory (repeatable)")
    dp.set_defaults(fn=cmd_denoise_probes)
    a = ap.parse_args(argv)
    return a.fn(a)
