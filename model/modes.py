"""Quality modes: documented trades of speed for accuracy over one set of weights (SPEC §5, issue 6).

A :class:`QualityMode` says *how* a :class:`~model.facade.LightingModel` is run; a :class:`ModeRunner` runs it.
Every mode computes only what a call needs (the facade's rules: the backbone once per image, the global heads
only for the global estimate, the hourglass only when pixels are asked for, the sun decoder only for images with
a sun, a shadowed pixel's panorama without the sun, the pixels of a call through the renderer in batches (of
up to RENDER_BATCH, fewer for wide renderers: larger batches were slower on the measured CPUs), every
per-image intermediate cached on :class:`~model.facade.ImageFeatures`), and every mode evaluates the M_vis head
in an exact polyphase form (:mod:`model.nets.fast_vis`, ~2.6x fewer multiply-adds). They differ in:

====================  =================================  ======================  ===================
field                 fast                               balanced (default)      best
====================  =================================  ======================  ===================
input_size            160x120 for the backbone           320x240                 320x240
visibility            windows, proxy IN statistics       windows, ~exact stats   full map (exact)
local_decoder         SH head + D_sil (else renderer)    renderer                renderer
precision             auto (fp32 on every measured CPU)  auto (bf16 on AMX)      auto (bf16 on AMX)
sun_mirror            no                                 no                      yes (2nd backbone pass)
====================  =================================  ======================  ===================

``precision="auto"`` is model.runtime's policy (:func:`model.runtime.choose_precision` with the mode's name): bf16
autocast only for a mode measured faster with bf16 on this CPU class and within the drift limit
(:data:`model.runtime.MEASURED`), elsewhere fp32. Only the networks run under autocast: every tensor a runner
returns is float32, and the SPEC-exact quantities (unit sun direction, probabilities, energies, clamps) are
computed in float32 outside it. ``compile`` (off by default, ``URBANLIGHT_COMPILE=1`` in the service, ``--compile``
in the bench) wraps the backbone, hourglass, renderer and silhouette decoder in ``torch.compile`` and falls back to
eager, with the reason in :attr:`ModeRunner.identity`, if compiling fails. The modes share the model object: a
service holding all three keeps one copy of the weights.

Example:
    >>> from model import LightingModel
    >>> r = ModeRunner(LightingModel.build("tiny"), MODES["balanced"])
    >>> out = r.estimate(torch.rand(1, 3, 240, 320), torch.tensor([[100.0, 120.0]]))
    >>> out["P_local"].shape, r.identity["visibility"]
    (torch.Size([1, 1, 3, 64, 128]), 'pixels')
"""

from __future__ import annotations

import dataclasses
import logging
import weakref
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.config import F_GLOBAL_H, F_GLOBAL_W, IMAGE_H, IMAGE_W, PANO_H, PANO_W
from model.errors import CheckpointError, InputError, check_shape
from model.facade import (DomeParts, GlobalLighting, ImageFeatures, LightingModel, LocalLighting, classify_patches,
                          empty_local, map_patches, prepare_pixels, sun_fields)
from model.lighting.compose import compose_local_sun
from model.lighting.sh_order import eval_sh_grid
from model.lighting.sun import cos_mask, mirror_sun_probs
from model.lighting.tonemap import inverse_tonemap, tonemap
from model.nets.estimator_net import gather_patches
from model.nets.fast_vis import FastVisibility
from model.nets.sh_head import SKY_CLIP, SHHead
from model.runtime import autocast, base_mode, choose_precision

__all__ = ["QualityMode", "MODES", "DEFAULT_MODE", "ModeRunner", "sh_panoramas", "fast_visibility",
           "WINDOW_MAX_PIXELS", "RENDER_BATCH", "render_batch_size"]

log = logging.getLogger("urbanlight.modes")
RENDER_BATCH = 4
"""Most pixels per renderer call. Measured (Xeon, 1 thread, interleaved): 16 shipped-model panoramas take 1130 ms one
by one, 991 in pairs, 1040 by 4, 1227 in one batch of 16; on a 2-core AMD EPYC (2 threads) 4 in one batch were
1.59x faster than one by one. At paper width batches of 4 were slower on both (4 in one batch 0.92x on the Xeon,
0.96x on the EPYC; 16 by 4 0.91x), pairs a little faster: see :func:`render_batch_size`. With torch.compile the
batches are padded to 1, 4 or the runner's batch size, whichever is smaller, so at most two shapes compile."""
RENDER_CACHE_BYTES = 16 << 20
"""The renderer's batch is as large as keeps one full-resolution conv's input and output (fp32) within this many
bytes: the shipped width (32 channels at 64x128, 2.1 MB a pixel) batches 4, the paper width (128, 8.4 MB) 2 (on
the EPYC, 4 paper-width panoramas took 1978 ms one by one, 1864 in pairs, 1980 in one batch)."""


def render_batch_size(renderer: nn.Module) -> int:
    """Pixels per renderer call for ``renderer`` (an R_app): the most, up to RENDER_BATCH, whose widest
    full-resolution hidden activations (input + output of one conv) fit RENDER_CACHE_BYTES."""
    ch = max((m.out_channels for m in renderer.shading.modules() if isinstance(m, nn.Conv2d)), default=1)
    per_pixel = 2 * ch * PANO_H * PANO_W * 4
    return int(max(1, min(RENDER_BATCH, RENDER_CACHE_BYTES // per_pixel)))


_T_SKY_CLIP = float(tonemap(torch.tensor(SKY_CLIP)))
"""The SH head's targets never exceed tonemap(SKY_CLIP) (~2.36): its reconstruction is clamped there."""

VISIBILITY = ("map", "pixels", "pixels_proxy")
LOCAL_DECODERS = ("renderer", "sh")
WINDOW_MAX_PIXELS = {"pixels": 48, "pixels_proxy": 64}
"""Beyond this many pixels of one image the exact full map is computed (and cached) instead of windows, as it is then
about as cheap. Measured on the shipped model (Xeon, 1 thread): full map 62 ms; R block 6 ms + statistics 23 ms
("pixels") or 10 ms ("pixels_proxy") + 0.5 ms per pixel's window."""


@dataclass(frozen=True)
class QualityMode:
    """How a model is run: one documented combination of the speed / accuracy choices (see the module table)."""

    name: str
    """Name in the API (``quality`` form / body field) and in the bench."""
    description: str
    """One sentence for ``GET /v1/model`` and the demo page."""
    precision: str = "auto"
    """"fp32", "bf16" (autocast) or "auto" (bf16 only where model.runtime.choose_precision says it is fast)."""
    local_decoder: str = "renderer"
    """"renderer": D_sil + R_app (~50 GFLOP per pixel at paper width). "sh": the Ours_SH add-on head in R_app's place
    (order-5 SH of the local content per pixel, composed with D_sil and the decoded dome as the renderer's output
    is; R_app is ~90 % of the renderer's cost), falling back to the renderer without the add-on."""
    input_size: tuple[int, int] = (IMAGE_H, IMAGE_W)
    """(H, W) the 320x240 photo is resized to before the backbone (antialiased bilinear). Smaller is cheaper; the
    heads still see the 30x40 F_global grid they were trained on (EfficientNet-Lite0's fusion up-samples to it,
    other backbones' F_global is resized bilinearly)."""
    visibility: str = "map"
    """"map": the full M_vis map (exact, cached; the only choice when the map is requested). "pixels": only a
    window around each requested pixel, IN statistics nearly exact (model.nets.fast_vis.phase_stats). "pixels_proxy":
    windows with cheaper approximate statistics (proxy_stats). Beyond WINDOW_MAX_PIXELS pixels the map is used."""
    compile: bool = False
    """Wrap the backbone, hourglass, renderer and silhouette decoder in torch.compile (eager if it fails)."""
    channels_last: bool = False
    """Feed the convolutions channels-last tensors (measured slower on AVX-512-only CPUs; for AMX machines)."""
    sun_mirror: bool = False
    """Average the sun distribution with that of the left-right mirrored photo (mirrored back: az -> -az), a
    second backbone pass for the global estimate. The codes, visibility and local panoramas stay those of the photo
    itself. Measured on a validation split of training scenes (300 photos, v4 heads): sun E_ang mean 33.5 -> 32.4
    degrees; the visibility map gained nothing from the same averaging (probe accuracy unchanged)."""

    def __post_init__(self) -> None:
        choose_precision(self.precision)  # validates
        if self.local_decoder not in LOCAL_DECODERS:
            raise ValueError(f"local_decoder must be one of {LOCAL_DECODERS}, got {self.local_decoder!r}")
        if self.visibility not in VISIBILITY:
            raise ValueError(f"visibility must be one of {VISIBILITY}, got {self.visibility!r}")
        h, w = self.input_size
        if not (32 <= h <= IMAGE_H and 32 <= w <= IMAGE_W):
            raise ValueError(f"input_size must lie within 32..{IMAGE_H} x 32..{IMAGE_W}, got {self.input_size}")
        object.__setattr__(self, "input_size", (int(h), int(w)))

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["input_size"] = list(self.input_size)
        return d


MODES: dict[str, QualityMode] = {
    "fast": QualityMode(
        "fast", "Cheapest: the backbone at 160x120, sun visibility from windows around the pixels with approximate "
                "statistics, and the local content as per-pixel order-5 SH from the SH add-on head instead of the "
                "renderer's appearance network (the full renderer when the add-on is not installed).",
        local_decoder="sh", input_size=(120, 160), visibility="pixels_proxy"),
    "balanced": QualityMode(
        "balanced", "Full resolution and the full renderer; sun visibility only around the requested pixels "
                    "(within 2e-3 of the full map). Nearly the accuracy of best at a lower cost.",
        visibility="pixels"),
    "best": QualityMode(
        "best", "Full resolution, the full visibility map, the full renderer, and the sun "
                "distribution averaged with the mirrored photo's (a second backbone pass; about 1 degree less sun "
                "error).",
        visibility="map", sun_mirror=True),
}
"""The built-in modes, cheapest first."""
DEFAULT_MODE = "balanced"

_FAST_VIS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def fast_visibility(m: LightingModel) -> FastVisibility:
    """The polyphase / windowed M_vis evaluator of a model (built once per model, shared by its runners)."""
    fv = _FAST_VIS.get(m)
    if fv is None:
        fv = FastVisibility(m.estimator.visibility_head).to(m.device)
        _FAST_VIS[m] = fv
    return fv


def sh_panoramas(sh_log: Tensor, dome: DomeParts, sun_on: Tensor, M_sil: Tensor) -> Tensor:
    """Local panoramas with the SH head in R_app's place: ``pad(P_sky) (1 - M_sil) + P_SH M_sil + w pad(P_sun)``.

    ``P_SH = inverse_tonemap(clamp(Σ c_k Y_k, 0, tonemap(SKY_CLIP)))`` is the head's band-limited log-space panorama
    (model.nets.sh_head); the visible sky and the sun come from the decoded dome as in the renderer's composition
    (SPEC §1, §2.3: the sun splat times the point's weight, whatever M_sil says), the sun weighted by ``sun_on``
    (bool, or the fraction ``w`` of the sun kept). Measured
    on 40 held-out samples with a head trained on 400 samples: better local log MAE and diffuse relighting than the
    renderer, whereas the SH alone plus the sun (no silhouette) had twice the renderer's linear RMSE.

    Args:
        sh_log: (N, K, 3) log-space coefficients.  dome: the decoded dome, batch N or 1.  sun_on: (N,) bool or
        float in [0, 1].
        M_sil: (N, 1, 64, 128) silhouette from D_sil.

    Returns:
        (N, 3, 64, 128) linear HDR.
    """
    N = sh_log.shape[0]
    P = inverse_tonemap(eval_sh_grid(sh_log.float()).clamp(0.0, _T_SKY_CLIP))
    one = (lambda t: t[:1].expand(N, *t.shape[1:])) if dome.P_global.shape[0] != N else (lambda t: t)  # noqa: E731
    return compose_local_sun(one(dome.P_sky).float(), one(dome.P_sun).float(), P, M_sil.float(),
                             None if sun_on is None else sun_on.float())


class _MaybeCompiled:
    """``torch.compile(fn)`` with a clean fall-back to ``fn`` (and the reason kept) when compiling fails."""

    def __init__(self, fn, enabled: bool, name: str):
        self.fn, self.name, self.failed = fn, name, None
        self.compiled = None
        if enabled:
            try:
                self.compiled = torch.compile(fn, dynamic=False)
            except Exception as e:  # torch.compile itself unavailable
                self.failed = f"{type(e).__name__}: {e}"[:300]

    def __call__(self, *args):
        if self.compiled is not None and self.failed is None:
            try:
                return self.compiled(*args)
            except Exception as e:  # inductor / compiler missing or failing on this machine
                self.failed = f"{type(e).__name__}: {e}"[:300]
                log.warning("torch.compile of %s failed, running eagerly: %s", self.name, self.failed)
        return self.fn(*args)


def _bucket(n: int) -> int:
    """Pixel batches padded to 1, 4, 16, 64, ... when compiled (bounds the recompilations)."""
    b = 1
    while b < n:
        b *= 4
    return b


class ModeRunner:
    """A model run the way a :class:`QualityMode` says; the facade's estimation API (duck-typed), so the service
    and the bench call it as they would call the model. Attributes not defined here (``card``, ``cfg``,
    ``sha256``, ``parameters``, ...) are the model's."""

    def __init__(self, model: LightingModel, mode: QualityMode, sh_head: SHHead | None = None,
                 sh_info: dict | None = None, sh_error: str | None = None):
        self.model = model
        self.mode = mode
        self.precision = choose_precision(mode.precision, model.device, base_mode(mode.name))
        self.fast_vis = fast_visibility(model)
        self.sh_head = sh_head if mode.local_decoder == "sh" else None
        self.sh_info = sh_info
        if mode.local_decoder == "sh" and sh_head is None:
            self.local_decoder = "renderer"
            self.note = f"SH add-on not available ({sh_error or 'no file'}): the renderer decodes the panoramas"
        else:
            self.local_decoder = "sh_head" if self.sh_head is not None else "renderer"
            self.note = None
        est = model.estimator
        on = bool(mode.compile)
        # BatchNorms folded into the convs (exact); compiled, the folded copy of now (a compiled graph is fixed)
        self._backbone = _MaybeCompiled(model.inference_backbone() if on else
                                        (lambda x: model.inference_backbone()(x)), on, "backbone")
        self._hourglass = _MaybeCompiled(est.local_feature, on, "hourglass")
        self._renderer = _MaybeCompiled(model.appearance_renderer, on, "appearance_renderer")
        self._silhouette = _MaybeCompiled(model.silhouette_decoder, on, "silhouette_decoder")
        self.render_batch = render_batch_size(model.appearance_renderer)

    @classmethod
    def create(cls, model: LightingModel, mode: QualityMode | str, sh_path: str | Path | None = None,
               weights_path: str | Path | None = None) -> ModeRunner:
        """A runner for a mode name or object; for a mode with ``local_decoder="sh"`` the add-on is loaded from
        ``sh_path`` (default: ``NAME-sh.pt`` beside ``weights_path``, the model's checkpoint; None = the shipped
        default) if it exists and matches the model."""
        mode = MODES[mode] if isinstance(mode, str) else mode
        head = info = err = None
        if mode.local_decoder == "sh":
            from model.addons import load_sh_head, sh_addon_path

            path = Path(sh_path) if sh_path is not None else (
                None if model.meta.get("random_weights") else sh_addon_path(weights_path))
            if path is None:
                err = "random weights"
            elif not path.is_file():
                err = f"no {path.name}"
            else:
                try:
                    head, info = load_sh_head(path, model)
                except CheckpointError as e:
                    err = str(e)
                    log.warning("%s", e)
        return cls(model, mode, head, info, err)

    def __getattr__(self, name):
        if name in ("model", "mode"):
            raise AttributeError(name)
        return getattr(self.model, name)

    # ------------------------------------------------------------------ identity
    @property
    def name(self) -> str:
        return self.mode.name

    @property
    def compiled(self) -> dict | bool:
        if not self.mode.compile:
            return False
        failed = {m.name: m.failed for m in (self._backbone, self._hourglass, self._renderer, self._silhouette)
                  if m.failed}
        return {"failed": failed} if failed else True

    @property
    def identity(self) -> dict:
        out = dict(self.model.identity)
        out.update(quality=self.mode.name, precision=self.precision, local_decoder=self.local_decoder,
                   visibility=self.mode.visibility, input_size=list(self.mode.input_size), compiled=self.compiled,
                   sun_mirror=self.mode.sun_mirror)
        if self.sh_info is not None:
            out["sh_addon_sha256"] = self.sh_info["sha256"]
        if self.note:
            out["note"] = self.note
        return out

    def _ctx(self):
        return autocast(self.precision, self.model.device)

    def _cl(self, x: Tensor) -> Tensor:
        return x.contiguous(memory_format=torch.channels_last) if self.mode.channels_last and x.dim() == 4 else x

    # ------------------------------------------------------------------ estimation
    @torch.no_grad()
    def encode(self, image: Tensor) -> ImageFeatures:
        """Backbone once per image at the mode's input size. image: (B, 3, 240, 320) or (3, 240, 320) in [0, 1]."""
        if image.dim() == 3:
            image = image[None]
        check_shape(image, ["B", 3, IMAGE_H, IMAGE_W], "image")
        image = image.to(self.model.device, torch.float32)
        if not torch.isfinite(image).all():
            raise InputError("image: contains NaN or infinite values")
        image = image.clamp(0.0, 1.0)
        return ImageFeatures(image=image, F_global=self._features(image))

    def _features(self, image: Tensor) -> Tensor:
        """F_global (B, C, 30, 40) of photos (B, 3, 240, 320) in [0, 1], the backbone at the mode's input size."""
        x = image
        if tuple(self.mode.input_size) != (IMAGE_H, IMAGE_W):
            x = F.interpolate(x, size=self.mode.input_size, mode="bilinear", align_corners=False, antialias=True)
        with self._ctx():
            F_global = self._backbone(self._cl(x)).float()  # cached and returned: float32 in every precision
        if tuple(F_global.shape[-2:]) != (F_GLOBAL_H, F_GLOBAL_W):
            F_global = F.interpolate(F_global, size=(F_GLOBAL_H, F_GLOBAL_W), mode="bilinear", align_corners=False)
        return F_global

    @torch.no_grad()
    def global_lighting(self, f: ImageFeatures) -> GlobalLighting:
        """Codes, sun distribution and direction (the facade's, under the mode's precision; cached on ``f``); with
        ``sun_mirror`` the sun distribution is the mean of the photo's and the mirrored photo's (mirrored back)."""
        with self._ctx():
            if f.global_ is None and self.mode.sun_mirror:
                g = self.model.global_lighting(f)
                F_mirror = self._features(f.image.flip(-1))
                p_mirror = torch.softmax(self.model.estimator.sun_position_head(F_mirror).float(), dim=1)
                f.global_ = dataclasses.replace(g, **sun_fields(0.5 * (g.sun_probs + mirror_sun_probs(p_mirror))))
            return self.model.global_lighting(f)

    @torch.no_grad()
    def visibility(self, f: ImageFeatures) -> Tensor:
        """The full M_vis map (B, 1, 240, 320), exact polyphase evaluation (cached on ``f``)."""
        if f.M_vis is None:
            with self._ctx():
                f.M_vis = self.fast_vis.full(f.F_global).float()
        return f.M_vis

    def _vis_patches(self, f: ImageFeatures, xy_net: Tensor) -> Tensor:
        how = self.mode.visibility
        if f.M_vis is not None or how == "map" or xy_net.shape[1] > WINDOW_MAX_PIXELS[how]:
            return map_patches(self.visibility(f), xy_net)
        key = ("vis_windows", how)
        cached = f.extras.get(key)
        with self._ctx():
            if cached is None:
                R = self.fast_vis.res(f.F_global)
                stats = self.fast_vis.phase_stats(R) if how == "pixels" else self.fast_vis.proxy_stats(R)
                f.extras[key] = cached = (R, stats)
            R, stats = cached
            return self.fast_vis.at_pixels(f.F_global, xy_net, stats=stats, R=R).float()

    @torch.no_grad()
    def local_lighting(self, f: ImageFeatures, xy_net: Tensor) -> LocalLighting:
        """Local codes, sun visibility (and, with the SH head, log-space SH) at pixels xy_net (B, N, 2) or (N, 2)."""
        xy_net = prepare_pixels(xy_net, f.F_global.shape[0], self.model.device)
        g = self.global_lighting(f)
        if xy_net.shape[1] == 0:
            return empty_local(xy_net)
        est = self.model.estimator
        with self._ctx():
            if f.F_local is None:
                f.F_local = self._hourglass(self._cl(f.F_global))
            patches = gather_patches(f.F_local, xy_net, est.cfg.patch_window)
            z_local = est.local_code_head(patches).float()
            sh = self.sh_head(patches).float() if self.sh_head is not None else None
        vis, cls = classify_patches(self._vis_patches(f, xy_net), g)
        return LocalLighting(xy_net=xy_net, z_local=z_local, sun_visibility=vis, visibility_class=cls, sh_log=sh)

    # ------------------------------------------------------------------ decoding
    @torch.no_grad()
    def decode_dome(self, z_sky: Tensor, z_sun: Tensor, sun_dir: Tensor | None, has_sun: Tensor | None = None,
                    sun_irradiance: Tensor | None = None):
        with self._ctx():
            return self.model.decode_dome(z_sky, z_sun, sun_dir, has_sun, sun_irradiance)

    @torch.no_grad()
    def sun_light(self, z_sun: Tensor, sun_dir: Tensor, has_sun: Tensor | None = None, dome: DomeParts | None = None):
        return self.model.sun_light(z_sun, sun_dir, has_sun, dome=dome)

    @torch.no_grad()
    def render_local(self, z_local: Tensor, z_sky: Tensor, z_sun: Tensor, sun_dir: Tensor | None,
                     has_sun: Tensor | None = None, sun_on: Tensor | None = None,
                     dome: DomeParts | None = None) -> tuple[Tensor, Tensor]:
        """The facade's ``render_local`` (D_sil and R_app) under the mode's precision / compile, in batches of at
        most ``self.render_batch`` pixels. Same arguments and results as :meth:`LightingModel.render_local`."""
        N = z_local.shape[0]
        B = self.render_batch
        if N > B:
            if dome is None:
                dome = self.decode_dome(z_sky, z_sun, sun_dir, has_sun)
            parts = []
            for s in range(0, N, B):
                sl = slice(s, s + B)
                parts.append(self.render_local(
                    z_local[sl], z_sky[sl], z_sun[sl], None if sun_dir is None else sun_dir[sl],
                    None if has_sun is None else has_sun[sl], None if sun_on is None else sun_on[sl],
                    DomeParts(*(t[sl] for t in (dome.P_sky, dome.P_sun, dome.M_sun, dome.P_global)))))
            return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
        if not self.mode.compile:
            with self._ctx():
                return self.model.render_local(z_local, z_sky, z_sun, sun_dir, has_sun, sun_on, dome)
        m = self.model
        check_shape(z_local, ["N", 64], "local_code")
        N = z_local.shape[0]
        if not torch.isfinite(z_local).all():
            raise InputError("local_code: contains NaN or infinite values")
        z_local = z_local.to(m.device, torch.float32)
        z_sky, z_sun = m._check_codes(z_sky, z_sun)
        if dome is None:
            dome = self.decode_dome(z_sky, z_sun, sun_dir, has_sun)
        has = dome.M_sun.flatten(1).amax(1) > 0
        if sun_dir is None:
            sun_dir = torch.zeros(N, 3, device=m.device)
        M_cos = cos_mask(sun_dir.to(m.device, torch.float32), present=has)
        n = min(_bucket(N), self.render_batch)  # N <= render_batch here: a pair is not padded to 4
        pad = (lambda t: torch.cat([t, t[-1:].expand(n - N, *t.shape[1:])])) if n > N else (lambda t: t)  # noqa: E731
        with self._ctx():
            P_app = inverse_tonemap(self._renderer(pad(z_local), pad(z_sky), pad(z_sun), pad(M_cos))[:N].float())
            M_sil = self._silhouette(pad(z_local))[:N].float()
        if sun_on is not None and not torch.isfinite(sun_on.float()).all():
            raise InputError("sun_on: contains NaN or infinite values")
        return compose_local_sun(dome.P_sky, dome.P_sun, P_app, M_sil, None if sun_on is None else sun_on.float()), M_sil

    def local_panoramas(self, loc: LocalLighting, g: GlobalLighting, dome: DomeParts, b: int = 0) -> Tensor:
        """Image ``b``'s local panoramas (N, 3, 64, 128): from the SH head when this mode has it, else rendered.

        ``dome`` is the image's decoded dome (batch 1 or the image batch).
        """
        N = loc.z_local.shape[1]
        on = loc.sun_weight[b]
        one = DomeParts(*(t[b:b + 1] if t.shape[0] > 1 else t for t in (dome.P_sky, dome.P_sun, dome.M_sun,
                                                                         dome.P_global)))
        if loc.sh_log is not None:
            with self._ctx():
                M_sil = self._silhouette(loc.z_local[b])
            return sh_panoramas(loc.sh_log[b], one, on, M_sil)
        rep = lambda t: t[:1].expand(N, *t.shape[1:]).contiguous()  # noqa: E731
        P, _ = self.render_local(loc.z_local[b], rep(g.z_sky[b:b + 1]), rep(g.z_sun[b:b + 1]),
                                 rep(g.sun_dir[b:b + 1]), rep(g.has_sun[b:b + 1]), on,
                                 dome=DomeParts(*(rep(t) for t in (one.P_sky, one.P_sun, one.M_sun, one.P_global))))
        return P

    @torch.no_grad()
    def estimate(self, image: Tensor, xy_net: Tensor | None = None, visibility_map: bool = False) -> dict:
        """Everything for one batch, as :meth:`LightingModel.estimate` (keys features, global, dome and, with pixels,
        local and P_local); ``visibility_map`` also computes the full map (else only what the pixels need)."""
        f = self.encode(image)
        g = self.global_lighting(f)
        dome = self.decode_dome(g.z_sky, g.z_sun, g.sun_dir, g.has_sun, g.sun_irradiance)
        out = {"features": f, "global": g, "dome": dome}
        if visibility_map:
            out["M_vis"] = self.visibility(f)
        if xy_net is not None:
            loc = self.local_lighting(f, xy_net)
            B = loc.z_local.shape[0]
            P = torch.stack([self.local_panoramas(loc, g, dome, b) for b in range(B)])
            out.update(local=loc, P_local=P)
        return out
