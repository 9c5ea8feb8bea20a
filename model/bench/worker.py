"""One bench variant in its own process (so that its peak RSS is its own), driven over stdin/stdout JSON lines.

``python -m model.bench.worker SPEC_JSON`` loads the variant's model and answers one JSON line per command line:

- ``{"cmd": "time", "case": "global" | "px1" | "px4" | "px16", "image": k, "flops": false}`` → ``{"ms": ...}``
  (the worker times the call itself, so the pipe is not in the number; ``flops`` also counts FLOPs once)
- ``{"cmd": "rss"}`` → ``{"peak_rss_mb", "rss_mb"}``
- ``{"cmd": "accuracy", "limit": n, "precision": "fp32" | "bf16" | null}`` → ``{"metrics": {...}, "wall_s"}``
- ``{"cmd": "savings", "repeats": r, "compile": false, "skip_bf16": null}`` → the measured savings of issue 6
  (see :func:`savings`)
- ``{"cmd": "output_drift", "images": k, "pixels": n}`` → how much this mode's outputs change with bf16 instead of
  fp32 on the same k photos and n pixels each, no labels needed (see :meth:`Variant.output_drift`)
- ``{"cmd": "quit"}``

Nothing else is written to stdout.
"""

from __future__ import annotations

import dataclasses
import json
import resource
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch

__all__ = ["main", "savings", "CASES"]

CASES = {"global": 0, "px1": 1, "px4": 4, "px16": 16}
"""Timed cases: the global estimate (codes and sun position: no visibility map, no dome), and a whole request with
1, 4 and 16 pixels (global lighting, dome, sun visibility, local codes and panoramas)."""


def _rss_mb() -> tuple[float, float]:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    cur = peak
    try:
        with open("/proc/self/statm") as f:
            cur = int(f.read().split()[1]) * resource.getpagesize() / 2**20
    except OSError:
        pass
    return peak, cur


def _pixels(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 2, generator=g) * torch.tensor([319.0, 239.0])


def _load_model(spec: str):
    from model.eval.run import resolve_model

    return resolve_model(None if spec == "default" else spec)


def _images(data: str | None, n: int = 8) -> list[torch.Tensor]:
    """Photos to time on: the first held-out samples if there is data (realistic sun / no-sun verdicts), else noise."""
    out = []
    if data:
        from model.eval.run import load_sample
        from model.data.samples import list_samples

        out = [load_sample(d)["image"][None] for d in list_samples(Path(data))[:n]]
    g = torch.Generator().manual_seed(0)
    while len(out) < n:
        out.append(torch.rand(1, 3, 240, 320, generator=g))
    return out


class Variant:
    """A model and how it is run: ``kind`` "reference" (model.bench.reference) or "mode" (the model in a quality
    mode, :meth:`model.facade.LightingModel.with_mode`)."""

    def __init__(self, spec: dict):
        from model.modes import QualityMode

        self.spec = spec
        self.model = _load_model(spec["model"])
        self.kind = spec["kind"]
        self.runner = None
        self._sh_head = None
        if self.kind == "mode":
            mode = QualityMode(**{**spec["mode"], "input_size": tuple(spec["mode"]["input_size"])})
            self.runner = self._runner(mode, spec.get("sh"))
        self.images = _images(spec.get("data"))

    def _runner(self, mode, sh: str | None):
        from model.addons import local_patch_features
        from model.nets.sh_head import SHHead

        if mode.local_decoder == "sh" and sh == "random":  # timing-only head (same architecture, untrained)
            torch.manual_seed(0)
            self._sh_head = SHHead(local_patch_features(self.model)).eval().requires_grad_(False)
        return self._with_mode(mode)

    def _with_mode(self, mode):
        return self.model.with_mode(mode, sh_path=self.spec.get("sh_path"), sh_head=self._sh_head)

    def identity(self) -> dict:
        return (self.runner.identity if self.runner is not None else
                {**self.model.identity, "quality": "reference", "precision": "fp32", "local_decoder": "renderer",
                 "visibility": "map (original head)"})

    @torch.no_grad()
    def request(self, case: str, image: torch.Tensor, xy: torch.Tensor | None):
        from model.bench.reference import reference_request

        if self.runner is None:
            return reference_request(self.model, image, xy)
        r = self.runner
        f = r.encode(image)
        g = r.global_lighting(f)
        if case == "global":
            return g
        dome = r.decode_dome(g.z_sky, g.z_sun, g.sun_dir, g.has_sun, g.sun_irradiance)
        loc = r.local_lighting(f, xy)
        return r.local_panoramas(loc, g, dome)

    def time(self, case: str, k: int, flops: bool = False) -> dict:
        n = CASES[case]
        image = self.images[k % len(self.images)]
        xy = _pixels(n, k) if n else None
        out = {}
        if flops:
            from torch.utils.flop_counter import FlopCounterMode

            with FlopCounterMode(display=False) as fc:
                self.request(case, image, xy)
            out["gflop"] = fc.get_total_flops() / 1e9
        t0 = time.perf_counter()
        self.request(case, image, xy)
        out["ms"] = (time.perf_counter() - t0) * 1e3
        return out

    def accuracy(self, data: str, limit: int, precision: str | None) -> dict:
        from model.bench.accuracy import evaluate_runner, headline

        r = self.runner
        if precision is not None and precision != r.precision:
            r = self._with_mode(dataclasses.replace(r.mode, precision=precision))
        t0 = time.perf_counter()
        res = evaluate_runner(r, Path(data), limit)
        return {"metrics": headline(res), "n_samples": limit, "wall_s": time.perf_counter() - t0,
                "precision": r.precision}


    @torch.no_grad()
    def output_drift(self, images: int = 4, pixels: int = 4) -> dict:
        """The change of this mode's outputs, bf16 against fp32, on the same photos: the angle between the sun
        directions (degrees; where fp32 sees a sun), the RMS of the local panoramas' difference relative to the RMS
        of fp32's, and of the domes. Each bounds the change of a labelled metric: |E_ang(bf16) - E_ang(fp32)| <= the
        angle between the two directions, |RMSE(bf16) - RMSE(fp32)| <= RMS(P_bf16 - P_fp32) (triangle inequality),
        so angle / E_ang and the panorama difference / the local RMSE bound the held-out drift without held-out
        data."""
        r = self.runner
        runners = {p: self._with_mode(dataclasses.replace(r.mode, precision=p)) for p in ("fp32", "bf16")}
        ang, d_loc, n_loc, d_dome, n_dome = [], 0.0, 0.0, 0.0, 0.0
        for k in range(images):
            image, xy = self.images[k % len(self.images)], _pixels(pixels, 100 + k)
            out = {p: rr.estimate(image, xy) for p, rr in runners.items()}
            a, b = out["fp32"], out["bf16"]
            if bool(a["global"].has_sun.all()):
                cos = (a["global"].sun_dir * b["global"].sun_dir).sum(-1).clamp(-1.0, 1.0)
                ang += torch.rad2deg(torch.arccos(cos)).tolist()
            d_loc += float(((a["P_local"] - b["P_local"]) ** 2).sum())
            n_loc += float((a["P_local"] ** 2).sum())
            d_dome += float(((a["dome"].P_global - b["dome"].P_global) ** 2).sum())
            n_dome += float((a["dome"].P_global ** 2).sum())
        return {"images": images, "pixels": pixels, "sunny": len(ang),
                "sun_angle_mean_deg": sum(ang) / len(ang) if ang else None, "sun_angle_max_deg": max(ang, default=None),
                "local_rel_rms": (d_loc / n_loc) ** 0.5 if n_loc > 0 else None,
                "dome_rel_rms": (d_dome / n_dome) ** 0.5 if n_dome > 0 else None,
                "local_abs_rms": (d_loc / max(1, images * pixels * 3 * 64 * 128)) ** 0.5}


SLOW_RATIO, SLOW_S = 20.0, 2.0
"""A variant whose warm-up call took SLOW_RATIO x the fastest's and over SLOW_S seconds is timed once (bf16 on a
CPU without AMX: 20-50x slower, minutes a call at paper width): its ratio is plain, more repeats add no news."""


def _interleaved(fns: dict, repeats: int) -> dict[str, float]:
    """p50 ms of each function, alternating them (after one warm-up call each; see SLOW_RATIO)."""
    warm = {}
    for k, fn in fns.items():
        t0 = time.perf_counter()
        fn()
        warm[k] = time.perf_counter() - t0
    fastest = min(warm.values())
    reps = {k: 1 if w > SLOW_RATIO * fastest and w > SLOW_S else repeats for k, w in warm.items()}
    ts: dict[str, list[float]] = {k: [] for k in fns}
    keys = list(fns)
    for r in range(repeats):
        for k in keys[r % len(keys):] + keys[:r % len(keys)]:
            if r >= reps[k]:
                continue
            t0 = time.perf_counter()
            fns[k]()
            ts[k].append((time.perf_counter() - t0) * 1e3)
    return {k: statistics.median(v) for k, v in ts.items()}


def _pair(name: str, a: str, b: str, fa, fb, repeats: int, note: str = "") -> dict:
    t = _interleaved({a: fa, b: fb}, repeats)
    return {"saving": name, "without": a, "with": b, "without_ms": t[a], "with_ms": t[b],
            "speedup": t[a] / t[b] if t[b] > 0 else None, "note": note}


@torch.no_grad()
def savings(v: Variant, repeats: int, with_compile: bool = False, skip_bf16: str | None = None) -> list[dict]:
    """What each compute rule of issue 6 saves, measured on this variant's model (interleaved, p50); with
    ``skip_bf16`` (the reason) the bf16 rows are listed untimed."""
    from model.bench.reference import reference_request
    from model.facade import DomeParts
    from model.modes import MODES, RENDER_BATCH
    from model.nets.fast_vis import FastVisibility

    m = v.model
    est = m.estimator
    image = v.images[0]
    xy4 = _pixels(4, 1)
    xy16 = _pixels(16, 2)
    F_global = est.forward_features(image)
    fv = FastVisibility(est.visibility_head)
    R = fv.res(F_global)
    out = []
    out.append(_pair("visibility map: polyphase up-sampling convs + 1x1/shift output conv (exact)", "original head",
                     "polyphase", lambda: est.visibility(F_global), lambda: fv.full(F_global), repeats))
    out.append(_pair("visibility at 4 pixels: windows with ~exact statistics instead of the full map",
                     "full map (polyphase)", "windows (pixels)", lambda: fv.full(F_global),
                     lambda: fv.at_pixels(F_global, xy4[None], stats=fv.phase_stats(R), R=R), repeats,
                     "the R block is shared by both"))
    out.append(_pair("visibility at 4 pixels: windows with proxy statistics instead of the full map",
                     "full map (polyphase)", "windows (pixels_proxy)", lambda: fv.full(F_global),
                     lambda: fv.at_pixels(F_global, xy4[None], stats=fv.proxy_stats(R), R=R), repeats))
    r = m.with_mode(MODES["balanced"])

    def request(xy):
        f = r.encode(image)
        g = r.global_lighting(f)
        if xy is None:
            return g
        dome = r.decode_dome(g.z_sky, g.z_sun, g.sun_dir, g.has_sun, g.sun_irradiance)
        return r.local_panoramas(r.local_lighting(f, xy), g, dome)

    out.append(_pair("global-only request skips the hourglass, pixel heads, visibility and renderer",
                     "request with 4 pixels", "global only", lambda: request(xy4), lambda: request(None), repeats))
    g = r.global_lighting(r.encode(image))
    yes, no = torch.tensor([True]), torch.tensor([False])
    out.append(_pair("a no-sun verdict skips the sun decoder and M_sun", "dome with sun", "dome without sun",
                     lambda: m.decode_dome(g.z_sky, g.z_sun, g.sun_dir, yes, g.sun_irradiance),
                     lambda: m.decode_dome(g.z_sky, g.z_sun, g.sun_dir, no, g.sun_irradiance), repeats))
    f0 = r.encode(image)
    g0 = r.global_lighting(f0)
    dome = r.decode_dome(g0.z_sky, g0.z_sun, g0.sun_dir, g0.has_sun, g0.sun_irradiance)
    for n, xy in ((4, xy4), (16, xy16)):
        loc = r.local_lighting(f0, xy)
        z = loc.z_local[0]
        rep = lambda t, k: t[:1].expand(k, *t.shape[1:]).contiguous()  # noqa: E731

        def one_by_one(z=z, loc=loc):
            for i in range(z.shape[0]):
                m.render_local(z[i:i + 1], g0.z_sky, g0.z_sun, g0.sun_dir, g0.has_sun, loc.sun_on[0, i:i + 1],
                               dome=dome)

        def batched(z=z, loc=loc):
            k = z.shape[0]
            m.render_local(z, rep(g0.z_sky, k), rep(g0.z_sun, k), rep(g0.sun_dir, k), rep(g0.has_sun, k),
                           loc.sun_on[0], dome=DomeParts(*(rep(t, k) for t in (dome.P_sky, dome.P_sun, dome.M_sun,
                                                                                dome.P_global))))
        out.append(_pair(f"{n} pixels through the renderer as one batch", "one by one", "one batch", one_by_one,
                         batched, max(2, repeats // 2)))
        render_batch = r.render_batch
        if 1 < render_batch < n:
            chunked = lambda z=z, loc=loc: r.render_local(  # noqa: E731
                z, rep(g0.z_sky, z.shape[0]), rep(g0.z_sun, z.shape[0]), rep(g0.sun_dir, z.shape[0]),
                rep(g0.has_sun, z.shape[0]), loc.sun_on[0],
                dome=DomeParts(*(rep(t, z.shape[0]) for t in (dome.P_sky, dome.P_sun, dome.M_sun, dome.P_global))))
            out.append(_pair(f"{n} pixels through the renderer in batches of {render_batch} (the modes)",
                             "one by one", f"batches of {render_batch}", one_by_one, chunked, max(2, repeats // 2),
                             f"batch size from the renderer's width (model.modes.render_batch_size; at most "
                             f"{RENDER_BATCH})"))

    def cached():
        f = f0  # the per-image features of an earlier request on the same photo
        gg = r.global_lighting(f)
        d = r.decode_dome(gg.z_sky, gg.z_sun, gg.sun_dir, gg.has_sun, gg.sun_irradiance)
        return r.local_panoramas(r.local_lighting(f, xy4), gg, d)

    r.local_lighting(f0, xy4)
    out.append(_pair("feature cache: a second request (4 pixels) on the same photo", "fresh photo", "cached features",
                     lambda: request(xy4), cached, repeats, "backbone, global heads, hourglass and visibility "
                     "statistics reused; codes and panoramas recomputed"))
    small = m.with_mode(dataclasses.replace(MODES["balanced"], input_size=MODES["fast"].input_size))
    out.append(_pair("backbone on the photo resized to 160x120 (fast mode)", "320x240", "160x120",
                     lambda: r.global_lighting(r.encode(image)), lambda: small.global_lighting(small.encode(image)),
                     repeats, "global estimate (codes + sun position)"))
    from model.nets.fold import count_batchnorm

    n_bn = count_batchnorm(est.backbone)
    if n_bn:
        x_small = torch.nn.functional.interpolate(image, size=MODES["fast"].input_size, mode="bilinear",
                                                  align_corners=False, antialias=True)
        folded = m.inference_backbone()
        out.append(_pair("BatchNorm folded into the backbone's convolutions (exact; every mode)", "BatchNorm",
                         "folded", lambda: est.backbone(x_small), lambda: folded(x_small), repeats,
                         f"backbone alone at {MODES['fast'].input_size[1]}x{MODES['fast'].input_size[0]}; "
                         f"{n_bn} BatchNorms folded"))
    out.append(_pair("the whole pipeline vs the reference path (same weights, 4 pixels)", "reference path",
                     "balanced", lambda: reference_request(m, image, xy4), lambda: request(xy4), max(2, repeats // 2)))
    z1 = torch.randn(4, 64)
    zs, zu = g0.z_sky.expand(4, -1), g0.z_sun.expand(4, -1)
    Mc = torch.rand(4, 1, 64, 128)

    def bf16(fn):
        def run():
            with torch.autocast("cpu", dtype=torch.bfloat16):
                return fn()
        return run

    rend = lambda: m.appearance_renderer(z1, zs, zu, Mc)  # noqa: E731
    vis = lambda: fv.full(F_global)  # noqa: E731
    bf16_rows = (("bf16 autocast on this CPU (renderer, 4 pixels)", rend,
                  "auto uses bf16 only where model.runtime.MEASURED chose it (faster, drift <= 2 %)"),
                 ("bf16 autocast on this CPU (visibility map)", vis, ""))
    for name, fn, note in bf16_rows:
        if skip_bf16:
            out.append({"saving": name, "without": "fp32", "with": "bf16", "without_ms": None, "with_ms": None,
                        "speedup": None, "note": f"not timed: {skip_bf16}"})
        else:
            out.append(_pair(name, "fp32", "bf16", fn, bf16(fn), max(2, repeats // 2), note))
    Mcl = Mc.contiguous(memory_format=torch.channels_last)
    out.append(_pair("channels_last inputs (renderer, 4 pixels)", "contiguous", "channels_last", rend,
                     lambda: m.appearance_renderer(z1, zs, zu, Mcl), max(2, repeats // 2)))
    with torch.utils.flop_counter.FlopCounterMode(display=False) as fc:
        reference_request(m, image, xy4)
    by_op = {str(k): v / 1e9 for k, v in fc.get_flop_counts().get("Global", {}).items()}
    lin = sum(v for k, v in by_op.items() if "mm" in k)
    out.append({"saving": "int8 dynamic quantisation of the Linear layers (not applied)", "without": "", "with": "",
                "without_ms": None, "with_ms": None, "speedup": None,
                "note": f"Linear layers are {100 * lin / max(1e-9, sum(by_op.values())):.3f} % of the reference "
                        f"request's {sum(by_op.values()):.1f} GFLOP (1 image + 4 pixels): nothing to gain"})
    if with_compile:
        t0 = time.perf_counter()
        comp = torch.compile(m.appearance_renderer, dynamic=False)
        try:
            comp(z1, zs, zu, Mc)
            t_c = time.perf_counter() - t0
            item = _pair("torch.compile of the renderer (4 pixels)", "eager", "compiled", rend,
                         lambda: comp(z1, zs, zu, Mc), max(2, repeats // 2), f"compile time {t_c:.0f} s")
        except Exception as e:
            item = {"saving": "torch.compile of the renderer", "without": "eager", "with": "compiled",
                    "without_ms": None, "with_ms": None, "speedup": None, "note": f"failed: {type(e).__name__}: {e}"}
        out.append(item)
    return out


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    spec = json.loads(argv[0])
    torch.set_num_threads(int(spec.get("threads") or torch.get_num_threads()))
    warnings.simplefilter("ignore")
    stdout = sys.stdout
    sys.stdout = sys.stderr  # anything printed by libraries goes to stderr
    t0 = time.perf_counter()
    v = Variant(spec)

    def reply(obj):
        stdout.write(json.dumps(obj, allow_nan=True) + "\n")
        stdout.flush()

    reply({"ready": True, "load_s": time.perf_counter() - t0, "identity": v.identity(),
           "threads": torch.get_num_threads(), "parameters": sum(p.numel() for p in v.model.parameters())})
    for line in sys.stdin:
        cmd = json.loads(line)
        try:
            c = cmd["cmd"]
            if c == "quit":
                break
            if c == "time":
                reply(v.time(cmd["case"], int(cmd.get("image", 0)), bool(cmd.get("flops"))))
            elif c == "rss":
                peak, cur = _rss_mb()
                reply({"peak_rss_mb": peak, "rss_mb": cur})
            elif c == "accuracy":
                reply(v.accuracy(cmd["data"], int(cmd["limit"]), cmd.get("precision")))
            elif c == "output_drift":
                reply(v.output_drift(int(cmd.get("images", 4)), int(cmd.get("pixels", 4))))
            elif c == "savings":
                reply({"savings": savings(v, int(cmd.get("repeats", 5)), bool(cmd.get("compile")),
                                          cmd.get("skip_bf16"))})
            else:
                reply({"error": f"unknown command {c!r}"})
        except Exception as e:  # report, keep serving
            import traceback

            reply({"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()[-2000:]})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
