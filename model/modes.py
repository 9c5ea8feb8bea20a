"""Quality modes: documented trades of speed for accuracy over one set of weights (SPEC §5).

A :class:`QualityMode` says *how* a :class:`~model.facade.LightingModel` is run: ``LightingModel.load(path,
mode="balanced")`` or ``m.with_mode("fast")`` give a model that runs that way (a view sharing the weights); the
mode's machinery (:class:`_ModeStrategy`) is private to the facade. Every mode computes only what a call needs (the
facade's rules: the backbone once per image, the global heads only for the global estimate, the hourglass only when
pixels are asked for, the sun decoder only for images with a sun, a shadowed pixel's panorama without the sun, the
pixels of a call through the renderer in batches (of up to RENDER_BATCH, fewer for wide renderers: larger batches
were slower on the measured CPUs), every per-image intermediate cached on :class:`~model.facade.ImageFeatures`),
and every mode evaluates the M_vis head in an exact polyphase form (:mod:`model.nets.fast_vis`, ~2.6x fewer
multiply-adds). They differ in:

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
(:data:`model.runtime.MEASURED`), elsewhere fp32. Only the networks run under autocast: every tensor a mode
returns is float32, and the SPEC-exact quantities (unit sun direction, probabilities, energies, clamps) are
computed in float32 outside it. ``compile`` (off by default, ``URBANLIGHT_COMPILE=1`` in the service, ``--compile``
in the bench) wraps the backbone, hourglass, renderer and silhouette decoder in ``torch.compile`` and falls back to
eager, with the reason in the model's ``identity["compiled"]``, if compiling fails.

Example:
    >>> from model import LightingModel
    >>> m = LightingModel.build("tiny").with_mode("balanced")
    >>> out = m.estimate(torch.rand(1, 3, 240, 320), torch.tensor([[100.0, 120.0]]))
    >>> out["P_local"].shape, m.identity["visibility"]
    (torch.Size([1, 1, 3, 64, 128]), 'pixels')
"""

from __future__ import annotations

import dataclasses
import logging
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.config import F_GLOBAL_H, F_GLOBAL_W, IMAGE_H, IMAGE_W, PANO_H, PANO_W
from model.errors import CheckpointError
from model.lighting.compose import compose_local_sun
from model.lighting.sh_order import eval_sh_grid
from model.lighting.tonemap import inverse_tonemap, tonemap
from model.nets.fast_vis import FastVisibility
from model.nets.sh_head import SKY_CLIP, SHHead
from model.runtime import autocast, base_mode, choose_precision

if TYPE_CHECKING:
    from model.facade import DomeParts

__all__ = ["QualityMode", "MODES", "DEFAULT_MODE", "sh_panoramas", "fast_visibility",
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


def fast_visibility(m: nn.Module) -> FastVisibility:
    """The polyphase / windowed M_vis evaluator of a model (built once per visibility head, shared by every mode
    of the model)."""
    head = m.estimator.visibility_head
    fv = _FAST_VIS.get(head)
    if fv is None:
        fv = FastVisibility(head).to(m.device)
        _FAST_VIS[head] = fv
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


class _ModeStrategy:
    """How a :class:`~model.facade.LightingModel` view runs its :class:`QualityMode` (private to the facade).

    The facade does the computation (one implementation of every step); this object supplies what a mode changes:
    the precision context, the backbone at the mode's input size (BatchNorms folded), the polyphase / windowed
    visibility evaluator, the (optionally compiled) hourglass, renderer and silhouette decoder, the renderer's batch
    size and the SH add-on head. It holds modules of the model, never copies of its weights."""

    def __init__(self, model: nn.Module, mode: QualityMode, sh_head: SHHead | None = None,
                 sh_info: dict | None = None, sh_error: str | None = None):
        self.mode = mode
        self.device = model.device
        self.precision = choose_precision(mode.precision, model.device, base_mode(mode.name))
        self.fast_vis = fast_visibility(model)
        self.sh_head = sh_head if mode.local_decoder == "sh" else None
        self.sh_info = sh_info if self.sh_head is not None else None
        if mode.local_decoder == "sh" and sh_head is None:
            self.local_decoder = "renderer"
            self.note = f"SH add-on not available ({sh_error or 'no file'}): the renderer decodes the panoramas"
        else:
            self.local_decoder = "sh_head" if self.sh_head is not None else "renderer"
            self.note = None
        on = bool(mode.compile)
        # BatchNorms folded into the convs (exact); compiled, the folded copy of now (a compiled graph is fixed)
        self.backbone = _MaybeCompiled(model.inference_backbone() if on else
                                       (lambda x: model.inference_backbone()(x)), on, "backbone")
        self.hourglass = _MaybeCompiled(model.estimator.local_feature, on, "hourglass")
        self.renderer = _MaybeCompiled(model.appearance_renderer, on, "appearance_renderer")
        self.silhouette = _MaybeCompiled(model.silhouette_decoder, on, "silhouette_decoder")
        self.render_batch = render_batch_size(model.appearance_renderer)

    @classmethod
    def create(cls, model: nn.Module, mode: QualityMode | str, sh_path: str | Path | None = None,
               weights_path: str | Path | None = None, sh_head: SHHead | None = None) -> _ModeStrategy:
        """The strategy of a mode name or object. For a mode with ``local_decoder="sh"`` the head is ``sh_head``
        if given (an untrained one, for timing), else the add-on loaded from ``sh_path`` (default: ``NAME-sh.pt``
        beside ``weights_path``, the model's checkpoint; None = the shipped default) if it exists and matches."""
        if isinstance(mode, str):
            if mode not in MODES:
                raise ValueError(f"mode must be one of {list(MODES)} or a QualityMode, got {mode!r}")
            mode = MODES[mode]
        if sh_head is not None:
            return cls(model, mode, sh_head, {"sha256": None, "untrained": True})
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

    def ctx(self):
        return autocast(self.precision, self.device)

    @property
    def compiled(self) -> dict | bool:
        if not self.mode.compile:
            return False
        failed = {m.name: m.failed for m in (self.backbone, self.hourglass, self.renderer, self.silhouette)
                  if m.failed}
        return {"failed": failed} if failed else True

    def identity(self) -> dict:
        """The mode's entries of the model's identity."""
        out = {"quality": self.mode.name, "precision": self.precision, "local_decoder": self.local_decoder,
               "visibility": self.mode.visibility, "input_size": list(self.mode.input_size),
               "compiled": self.compiled, "sun_mirror": self.mode.sun_mirror}
        if self.sh_info is not None:
            out["sh_addon_sha256"] = self.sh_info["sha256"]
        if self.note:
            out["note"] = self.note
        return out

    def features(self, image: Tensor) -> Tensor:
        """F_global (B, C, 30, 40) of photos (B, 3, 240, 320) in [0, 1], the backbone at the mode's input size."""
        x = image
        if tuple(self.mode.input_size) != (IMAGE_H, IMAGE_W):
            x = F.interpolate(x, size=self.mode.input_size, mode="bilinear", align_corners=False, antialias=True)
        with self.ctx():
            F_global = self.backbone(x).float()  # cached and returned: float32 in every precision
        if tuple(F_global.shape[-2:]) != (F_GLOBAL_H, F_GLOBAL_W):
            F_global = F.interpolate(F_global, size=(F_GLOBAL_H, F_GLOBAL_W), mode="bilinear", align_corners=False)
        return F_global

    def window_visibility(self, F_global: Tensor, extras: dict, xy_net: Tensor, have_map: bool) -> Tensor | None:
        """M_vis patches (B, N, 7, 7) from windows around the pixels (the visibility head's statistics cached in
        ``extras``, the image's :attr:`~model.facade.ImageFeatures.extras`); None where the full map is to be used
        (mode "map", the map already computed, or more than WINDOW_MAX_PIXELS pixels)."""
        how = self.mode.visibility
        if have_map or how == "map" or xy_net.shape[1] > WINDOW_MAX_PIXELS[how]:
            return None
        key = ("vis_windows", how)
        cached = extras.get(key)
        with self.ctx():
            if cached is None:
                R = self.fast_vis.res(F_global)
                stats = self.fast_vis.phase_stats(R) if how == "pixels" else self.fast_vis.proxy_stats(R)
                extras[key] = cached = (R, stats)
            R, stats = cached
            return self.fast_vis.at_pixels(F_global, xy_net, stats=stats, R=R).float()

    def render(self, z_local: Tensor, z_sky: Tensor, z_sun: Tensor, M_cos: Tensor) -> tuple[Tensor, Tensor]:
        """R_app's tone-mapped output and D_sil's silhouette (float32) of at most ``render_batch`` pixels; compiled,
        the batch is padded to 1, 4 or ``render_batch`` pixels (at most two compiled shapes)."""
        N = z_local.shape[0]
        n = min(_bucket(N), self.render_batch) if self.mode.compile else N  # a pair is not padded to 4
        pad = (lambda t: torch.cat([t, t[-1:].expand(n - N, *t.shape[1:])])) if n > N else (lambda t: t)  # noqa: E731
        with self.ctx():
            T_app = self.renderer(pad(z_local), pad(z_sky), pad(z_sun), pad(M_cos))[:N].float()
            M_sil = self.silhouette(pad(z_local))[:N].float()
        return T_app, M_sil
