"""The facade ``LightingModel`` (SPEC §6): the one model object the service, CLI, evaluation, bench and users hold.

It composes the estimator and the frozen decoders as in SPEC §1 and computes only what a call asks for:
``encode`` runs the backbone once per image; ``global_lighting`` runs the code and sun heads; the visibility map
and the hourglass local features are computed lazily and cached on the :class:`ImageFeatures`; the sun decoder
runs only for images with a sun.

A model runs either the reference path (``mode=None``: the networks as trained, fp32, the visibility head's full
map, every pixel of a call through the renderer as one batch; what training and evaluation use) or a quality mode
of :mod:`model.modes` (``LightingModel.load(path, mode="balanced")``, ``m.with_mode("fast")``): the same
computation with the mode's precision, input size, visibility evaluation, renderer batches and local decoder. A
mode's model is a view: it shares the modules, and so the weights, of the model it was made from.
"""

from __future__ import annotations

import contextlib
import copy
import itertools
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor, nn

from model import __version__
from model.checkpoint import file_sha256, load_checkpoint, save_checkpoint
from model.config import UrbanLightConfig, config_from_dict, config_to_dict, get_config
from model.errors import CheckpointError, InputError, check_shape
from model.lighting.compose import compose_local_sun
from model.lighting.frame import dir_to_elaz
from model.lighting.panorama import DOME_H, solid_angle
from model.lighting.sun import (LOG_IRRADIANCE_RANGE, NO_SUN, cos_mask, mean_sun_direction, mirror_sun_probs,
                                sun_mask, sun_radiance, sun_rgb_irradiance, sun_splat, top_k_cells)
from model.lighting.tonemap import inverse_tonemap
from model.modes import QualityMode, _ModeStrategy, sh_panoramas
from model.nets import ESTIMATOR_PARTS, OPTIONAL_ESTIMATOR_PARTS, build_networks
from model.nets.estimator_net import gather_patches
from model.nets.fold import count_batchnorm, fold_batchnorm

__all__ = ["LightingModel", "ImageFeatures", "GlobalLighting", "LocalLighting", "DomeParts", "DEFAULT_WEIGHTS",
           "SUN_IRRADIANCE_MAX", "map_patches", "classify_patches"]

DEFAULT_WEIGHTS = Path(__file__).parent / "weights" / "urbanlight-small.pt"
ENCODER_PARTS = ("sky_encoder", "sun_encoder", "local_encoder")
DECODER_PARTS = ("sky_decoder", "sun_decoder", "silhouette_decoder", "appearance_renderer")
VIS_PATCH = 7
"""Side of the M_vis patch around a pixel that decides lit / shadowed / uncertain."""
VIS_LIT, VIS_SHADOW = 0.75, 0.25
"""A pixel is lit when its whole patch is >= VIS_LIT, shadowed when it is all <= VIS_SHADOW."""
NO_SUN_THRESHOLD = 0.5
"""An image has no sun when the no-sun class has at least this probability."""
SUN_IRRADIANCE_MAX = 1e6
"""Largest sun irradiance decode_dome accepts (train_s10's brightest sun: about 68): far brighter suns would
overflow float32 in the patch and in what is rendered from it."""
CODE_LIMIT = 1e6
"""Codes are clamped to [-CODE_LIMIT, CODE_LIMIT] before decoding: trained codes are O(1) to O(10), and a code
near the float32 maximum (legal JSON for /v1/render) would overflow the decoders' first layer into NaN."""


@dataclass
class ImageFeatures:
    """Per-image features; lazily extended (visibility map, local features) and reusable across calls."""

    image: Tensor
    """(B, 3, 240, 320) in [0, 1]."""
    F_global: Tensor
    """(B, C, 30, 40)."""
    F_local: Tensor | None = None
    M_vis: Tensor | None = None
    global_: "GlobalLighting | None" = None
    extras: dict = field(default_factory=dict)
    """Further per-image intermediates kept by a quality mode (model.modes), e.g. the visibility head's
    statistics for windowed visibility; reused, like the fields above, by every later call on the same image."""


@dataclass
class GlobalLighting:
    """Global lighting of each image: codes and the sun distribution."""

    z_sky: Tensor  # (B, 16)
    z_sun: Tensor  # (B, 45)
    sun_probs: Tensor  # (B, 257)
    no_sun_prob: Tensor  # (B,)
    has_sun: Tensor  # (B,) bool
    sun_dir: Tensor  # (B, 3) unit, toward the sun (meaningful where has_sun)
    sun_el: Tensor  # (B,) radians
    sun_az: Tensor  # (B,) radians
    sun_irradiance: Tensor | None = None
    """(B,) the sun's irradiance (mean RGB, SPEC §2.5 units x sr) from the explicit head, which the decoded sun is
    scaled to; None for weights without ``sun_irradiance_head`` (the sun's energy is then what z_sun decodes to)."""

    def top_k(self, k: int = 3) -> list[list[tuple[float, float, float]]]:
        """Per image, the k most probable sun cells as (el_rad, az_rad, probability)."""
        el, az, p = top_k_cells(self.sun_probs, k)
        return [list(zip(el[b].tolist(), az[b].tolist(), p[b].tolist())) for b in range(el.shape[0])]


@dataclass
class LocalLighting:
    """Per-pixel local lighting: content codes and sun visibility."""

    xy_net: Tensor  # (B, N, 2)
    z_local: Tensor  # (B, N, 64)
    sun_visibility: Tensor  # (B, N) in [0, 1]
    visibility_class: list[list[str]] = field(default_factory=list)  # (B, N) of "lit" | "shadowed" | "uncertain"
    sh_log: Tensor | None = None
    """(B, N, 36, 3) order-5 SH of the log-space panorama from the SH add-on head (a mode with
    ``local_decoder="sh"`` and the add-on), else None."""

    @property
    def sun_on(self) -> Tensor:
        """(B, N) bool: whether any direct sun stays in the pixel's panorama (not confidently shadowed)."""
        return torch.tensor([[c != "shadowed" for c in row] for row in self.visibility_class], dtype=torch.bool)

    @property
    def sun_weight(self) -> Tensor:
        """(B, N) float: the fraction ``w`` of the sun's irradiance that the pixel's panorama carries (SPEC §2.3):
        1 for "lit", 0 for "shadowed", and for "uncertain" the probability that the point is lit,
        ``sun_visibility`` (the expected sun; no validation split chose another rule)."""
        vis = self.sun_visibility.detach().float().cpu().clamp(0.0, 1.0)
        rows = [[1.0 if c == "lit" else 0.0 if c == "shadowed" else float(vis[b, n]) for n, c in enumerate(row)]
                for b, row in enumerate(self.visibility_class)]
        return torch.tensor(rows, dtype=torch.float32).reshape(vis.shape)


@dataclass
class DomeParts:
    """A decoded sky dome and its parts (linear HDR): ``P_global = P_sky + P_sun``."""

    P_sky: Tensor
    """(B, 3, 32, 128) the sky decoder's dome: the dome without the sun (P0 of SPEC §2.3)."""
    P_sun: Tensor
    """(B, 3, 32, 128) the sun alone, the sub-pixel splat of :func:`model.lighting.sun.sun_splat`; zeros without
    sun."""
    M_sun: Tensor
    """(B, 1, 32, 128) the 8x8 patch D_sun decoded (SPEC §2.3), zeros without sun."""
    P_global: Tensor
    """(B, 3, 32, 128) the dome: P_sky + P_sun."""


def _finite(x: Tensor, name: str) -> Tensor:
    if not torch.isfinite(x).all():
        raise InputError(f"{name}: contains NaN or infinite values (in float32: |v| > 3.4e38 is infinite)")
    return x


class LightingModel(nn.Module):
    """SOLD-Net-style disentangled lighting estimator with its frozen decoders (SPEC §1, §6).

    ``mode`` is None on the reference path, else the :class:`~model.modes.QualityMode` this model runs
    (:meth:`with_mode`)."""

    def __init__(self, cfg: UrbanLightConfig, meta: dict | None = None, sha256: str | None = None,
                 path: Path | None = None):
        super().__init__()
        self.cfg = cfg
        nets = build_networks(cfg)
        for name in ENCODER_PARTS + DECODER_PARTS:
            self.add_module(name, nets[name])
        self.estimator = nets["estimator"]
        self.meta = dict(meta or {})
        self.sha256 = sha256
        self.path = path
        """The checkpoint file the weights were loaded from (None: built, or the shipped default's location is
        assumed for add-ons)."""
        self._inference_cache: dict = {}  # a plain dict: its modules are not submodules (nor in the state dict)
        self._mode: _ModeStrategy | None = None
        self.eval()
        for p in self.parameters():
            p.requires_grad_(False)

    # ---------------------------------------------------------------- construction and files
    @classmethod
    def build(cls, preset: str = "tiny", seed: int = 0, **overrides) -> LightingModel:
        """A model of a preset with random weights (tests, speed references)."""
        torch.manual_seed(seed)
        m = cls(get_config(preset, **overrides), meta={"random_weights": True, "seed": seed})
        return m

    @classmethod
    def load(cls, path: str | Path | None = None, device: str = "cpu", mode: str | QualityMode | None = None,
             sh_path: str | Path | None = None) -> LightingModel:
        """Load a checkpoint (None = the shipped default weights); a wrong or corrupt file raises CheckpointError.

        ``mode``: None = the reference path, else a quality mode ("fast", "balanced", "best" or a
        :class:`~model.modes.QualityMode`; see :meth:`with_mode`, and ``sh_path`` there)."""
        path = Path(path) if path is not None else DEFAULT_WEIGHTS
        if not path.is_file():
            raise CheckpointError(f"{path}: no such checkpoint file (train one with `python -m model.train`, "
                                  "or use LightingModel.build(preset) for random weights)")
        ck = load_checkpoint(path, required=ENCODER_PARTS + DECODER_PARTS + ESTIMATOR_PARTS)
        try:
            cfg = config_from_dict(ck["config"])
        except Exception as e:
            raise CheckpointError(f"{path}: bad config ({type(e).__name__}: {e})") from None
        m = cls(cfg, meta=ck["meta"], sha256=file_sha256(path), path=path)
        m.load_state_dicts(ck["state_dicts"], source=str(path))
        m = m.to(device)
        return m if mode is None else m.with_mode(mode, sh_path=sh_path)

    def with_mode(self, mode: str | QualityMode | None, sh_path: str | Path | None = None,
                  sh_head: nn.Module | None = None) -> LightingModel:
        """This model run another way: a view that shares every module (the weights are not copied), on the
        reference path (``mode=None``) or in a quality mode (a name of :data:`model.modes.MODES` or a
        :class:`~model.modes.QualityMode`).

        A mode with ``local_decoder="sh"`` uses ``sh_head`` if given (e.g. an untrained head, for timing), else
        the SH add-on ``sh_path`` (default: ``NAME-sh.pt`` beside this model's checkpoint, :attr:`path`) when it
        exists and was trained on these features; without it the renderer decodes the panoramas and
        ``identity["note"]`` says why. Raises ValueError for an unknown mode name."""
        view = copy.copy(self)  # a shallow copy: the same submodules, parameters and caches
        view._mode = None if mode is None else _ModeStrategy.create(self, mode, sh_path=sh_path, weights_path=self.path,
                                                                    sh_head=sh_head)
        return view

    @property
    def mode(self) -> QualityMode | None:
        """The quality mode this model runs; None on the reference path."""
        return None if self._mode is None else self._mode.mode

    @property
    def render_batch(self) -> int | None:
        """Most pixels per renderer call in this mode (:func:`model.modes.render_batch_size`); None on the reference
        path (every pixel of a call in one batch)."""
        return None if self._mode is None else self._mode.render_batch

    @property
    def precision(self) -> str:
        """"fp32" or "bf16": the precision the networks run in (the reference path: fp32)."""
        return "fp32" if self._mode is None else self._mode.precision

    def _optional_parts(self) -> tuple[str, ...]:
        return tuple(n for n in OPTIONAL_ESTIMATOR_PARTS if hasattr(self.estimator, n))

    def state_dicts(self) -> dict[str, dict]:
        """One state dict per network, by the names of ``python -m model info`` (and the optional heads present)."""
        out = {n: getattr(self, n).state_dict() for n in ENCODER_PARTS + DECODER_PARTS}
        out.update({n: getattr(self.estimator, n).state_dict() for n in ESTIMATOR_PARTS + self._optional_parts()})
        return out

    def load_state_dicts(self, sds: dict[str, dict], source: str = "checkpoint", strict_parts: bool = False) -> None:
        """Load per-network state dicts; parts absent from ``sds`` keep their weights unless ``strict_parts``."""
        stray = sorted(n for n in OPTIONAL_ESTIMATOR_PARTS if n in sds and not hasattr(self.estimator, n))
        if stray:
            raise CheckpointError(f"{source}: weights for {stray}, which the config does not have "
                                  f"(EstimatorNetConfig.{stray[0]} is off)")
        for name in ENCODER_PARTS + DECODER_PARTS + ESTIMATOR_PARTS + self._optional_parts():
            mod = getattr(self, name) if name in ENCODER_PARTS + DECODER_PARTS else getattr(self.estimator, name)
            if name not in sds:
                if strict_parts:
                    raise CheckpointError(f"{source}: no weights for network {name!r}")
                continue
            try:
                mod.load_state_dict(sds[name], strict=True)
            except RuntimeError as e:
                msg = str(e).splitlines()
                raise CheckpointError(f"{source}: weights of {name!r} do not match the config "
                                      f"(preset {self.cfg.name!r}): {' '.join(msg[:3])}") from None

    def save(self, path: str | Path, meta: dict | None = None, fp16_parts: tuple[str, ...] = ()) -> None:
        """Write the SPEC §6 checkpoint (config, every network's weights, meta).

        ``fp16_parts``: networks whose floating-point tensors are stored as float16 (to fit a file-size limit);
        loading casts them back to the parameters' float32, and ``meta["stored_fp16"]`` lists them.
        """
        m = dict(self.meta)
        m.update(meta or {})
        m.setdefault("version", __version__)
        sds = self.state_dicts()
        unknown = sorted(set(fp16_parts) - set(sds))
        if unknown:
            raise ValueError(f"fp16_parts: unknown networks {unknown}; known: {sorted(sds)}")
        for name in fp16_parts:
            sds[name] = {k: v.half() if v.is_floating_point() else v for k, v in sds[name].items()}
        if fp16_parts:
            m["stored_fp16"] = list(fp16_parts)
        save_checkpoint(path, config_to_dict(self.cfg), sds, m)

    @property
    def preset(self) -> str:
        return self.cfg.name

    @property
    def identity(self) -> dict:
        """Name, preset, version, checkpoint sha256 and, in a quality mode, how it runs (quality, precision,
        local_decoder, visibility, input_size, compiled, sun_mirror, and a ``note`` where it falls back)."""
        out = {"name": self.meta.get("name", f"urbanlight-{self.cfg.name}"), "preset": self.cfg.name,
               "version": self.meta.get("version", __version__), "sha256": self.sha256,
               "random_weights": bool(self.meta.get("random_weights", False))}
        if self._mode is not None:
            out.update(self._mode.identity())
        return out

    @property
    def card(self) -> dict:
        return {**self.identity, "meta": self.meta, "config": config_to_dict(self.cfg)}

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def inference_backbone(self) -> nn.Module:
        """The estimator's backbone with its BatchNorms folded into the convolutions (:mod:`model.nets.fold`: the
        same function, one pass per activation map fewer), for inference; rebuilt whenever the backbone's tensors
        change (a checkpoint load, an optimiser step, a device move: their storage or version counter moves). The
        backbone itself where it has no BatchNorm. The check walks the tensors listed when the copy was made (walking
        the module tree took ~1 ms a call, 2 % of ``fast``'s global estimate on a 2-core AMD EPYC): a parameter
        *replaced* by another object (``load_state_dict(assign=True)``, which this project never does) goes unseen."""
        hit = self._inference_cache.get("backbone")  # (tensors, their key, the folded copy)
        if hit is not None and hit[1] == tuple((t.data_ptr(), t._version) for t in hit[0]):
            return hit[2]
        bb = self.estimator.backbone
        tensors = list(itertools.chain(bb.parameters(), bb.buffers()))
        hit = (tensors, tuple((t.data_ptr(), t._version) for t in tensors),
               fold_batchnorm(bb) if count_batchnorm(bb) else bb)
        self._inference_cache["backbone"] = hit
        return hit[2]

    # ---------------------------------------------------------------- estimation
    def _ctx(self):
        """The precision context of this model's networks (bf16 autocast in a bf16 mode; none on the reference path,
        so a caller's own autocast applies)."""
        return contextlib.nullcontext() if self._mode is None else self._mode.ctx()

    def _features(self, image: Tensor) -> Tensor:
        """F_global (B, C, 30, 40) of validated photos (B, 3, 240, 320)."""
        if self._mode is None:
            return self.estimator.forward_features(image)
        return self._mode.features(image)

    @torch.no_grad()
    def encode(self, image: Tensor) -> ImageFeatures:
        """Run the backbone once per image. image: (B, 3, 240, 320) or (3, 240, 320), values in [0, 1]."""
        if image.dim() == 3:
            image = image[None]
        check_shape(image, ["B", 3, 240, 320], "image")
        image = _finite(image.to(self.device, torch.float32), "image").clamp(0.0, 1.0)
        return ImageFeatures(image=image, F_global=self._features(image))

    @torch.no_grad()
    def global_lighting(self, f: ImageFeatures) -> GlobalLighting:
        """Codes, sun distribution and sun direction (cached on ``f``). With the mode's ``sun_mirror`` the sun
        distribution is the mean of the photo's and the left-right mirrored photo's (mirrored back)."""
        if f.global_ is None:
            with self._ctx():
                z_sky, z_sun, logits = self.estimator.global_codes(f.F_global)
                log_e = self.estimator.sun_log_irradiance(f.F_global)
                irr = None if log_e is None else torch.exp(log_e.float().nan_to_num(0.0).clamp(*LOG_IRRADIANCE_RANGE))
                probs = torch.softmax(logits.float(), dim=1)
                if self.mode is not None and self.mode.sun_mirror:
                    F_mirror = self._features(f.image.flip(-1))
                    p_mirror = torch.softmax(self.estimator.sun_position_head(F_mirror).float(), dim=1)
                    probs = 0.5 * (probs + mirror_sun_probs(p_mirror))
            f.global_ = GlobalLighting(z_sky=z_sky.float(), z_sun=z_sun.float(), **_sun_fields(probs),
                                       sun_irradiance=irr)
        return f.global_

    @torch.no_grad()
    def visibility(self, f: ImageFeatures) -> Tensor:
        """Sun visibility map M_vis (B, 1, 240, 320), 1 = lit (cached on ``f``); in a mode the head's exact
        polyphase form."""
        if f.M_vis is None:
            with self._ctx():
                F_global = f.F_global
                f.M_vis = (self.estimator.visibility(F_global) if self._mode is None else
                           self._mode.fast_vis.full(F_global)).float()
        return f.M_vis

    @torch.no_grad()
    def local_lighting(self, f: ImageFeatures, xy_net: Tensor) -> LocalLighting:
        """Local codes and sun visibility (and, with the SH add-on head, log-space SH) at pixels xy_net (B, N, 2) or
        (N, 2) of the 320x240 grid."""
        xy_net = _prepare_pixels(xy_net, f.F_global.shape[0], self.device)
        g = self.global_lighting(f)
        if xy_net.shape[1] == 0:
            return _empty_local(xy_net)
        s = self._mode
        with self._ctx():
            if f.F_local is None:
                f.F_local = self.estimator.local_features(f.F_global) if s is None else s.hourglass(f.F_global)
            patches = gather_patches(f.F_local, xy_net)
            z_local = self.estimator.local_code_head(patches).float()
            sh = s.sh_head(patches).float() if s is not None and s.sh_head is not None else None
        vis, cls = classify_patches(self._visibility_patches(f, xy_net), g)
        return LocalLighting(xy_net=xy_net, z_local=z_local, sun_visibility=vis, visibility_class=cls, sh_log=sh)

    def _visibility_patches(self, f: ImageFeatures, xy_net: Tensor) -> Tensor:
        """M_vis patches (B, N, 7, 7) at the pixels: from the full map, or from windows where the mode says."""
        if self._mode is not None:
            p = self._mode.window_visibility(f.F_global, f.extras, xy_net, have_map=f.M_vis is not None)
            if p is not None:
                return p
        return map_patches(self.visibility(f), xy_net)

    # ---------------------------------------------------------------- decoding (edits use these directly)
    def _check_codes(self, z_sky: Tensor, z_sun: Tensor) -> tuple[Tensor, Tensor]:
        check_shape(z_sky, ["B", 16], "sky_code")
        check_shape(z_sun, [z_sky.shape[0], 45], "sun_code")
        return (_finite(z_sky.to(self.device, torch.float32), "sky_code").clamp(-CODE_LIMIT, CODE_LIMIT),
                _finite(z_sun.to(self.device, torch.float32), "sun_code").clamp(-CODE_LIMIT, CODE_LIMIT))

    @torch.no_grad()
    def decode_dome(self, z_sky: Tensor, z_sun: Tensor, sun_dir: Tensor | None, has_sun: Tensor | None = None,
                    sun_irradiance: Tensor | None = None) -> DomeParts:
        """Sky dome from codes and a sun position: ``P_global = P_sky + P_sun`` (SPEC §2.3, "The sun in a panorama").

        ``P_sky`` is the sky decoder's dome (a sphere decoder draws it around ``sun_dir``: moving the sun moves the
        circumsolar sky with it; the paper's decoder does not take the sun). The sun ``P_sun`` is one sub-pixel splat (:func:`model.lighting.sun.
        sun_splat`) at ``sun_dir`` carrying the sun's RGB irradiance: its colour is that of D_sun's decoded patch
        (the patch's excess over ``P_sky``, :func:`model.lighting.sun.sun_rgb_irradiance`), its mean over RGB is
        ``sun_irradiance`` where given, else the decoded patch's excess. D_sun's decoded patch itself (its glow) is
        not drawn: its energy is the splat's.

        Args:
            z_sky: (B, 16).  z_sun: (B, 45).  sun_dir: (B, 3) toward the sun, or None for no sun.
            has_sun: (B,) bool; None = every image with a given sun_dir has one. The sun decoder runs only for those.
            sun_irradiance: (B,) finite, >= 0, or None. Given, the sun carries this irradiance (mean RGB, SPEC §2.5
                units x sr) wherever it is placed (``GlobalLighting.sun_irradiance``, or a user's own value);
                None leaves the energy to z_sun and the position, as D_sun decodes it.
        """
        with self._ctx():
            return self._decode_dome(z_sky, z_sun, sun_dir, has_sun, sun_irradiance)

    def _decode_dome(self, z_sky: Tensor, z_sun: Tensor, sun_dir: Tensor | None, has_sun: Tensor | None,
                     sun_irradiance: Tensor | None) -> DomeParts:
        z_sky, z_sun = self._check_codes(z_sky, z_sun)
        B = z_sky.shape[0]
        if sun_irradiance is not None:
            check_shape(sun_irradiance, [B], "sun_irradiance")
            sun_irradiance = _finite(sun_irradiance.to(self.device, torch.float32), "sun_irradiance")
            if bool(((sun_irradiance < 0) | (sun_irradiance > SUN_IRRADIANCE_MAX)).any()):
                raise InputError(f"sun_irradiance: must be in [0, {SUN_IRRADIANCE_MAX:g}]")
        has = None
        if sun_dir is not None:
            check_shape(sun_dir, [B, 3], "sun_dir")
            sun_dir = _finite(sun_dir.to(self.device, torch.float32), "sun_dir")
            has = torch.ones(B, dtype=torch.bool, device=self.device) if has_sun is None else has_sun.to(self.device)
            has = has & (sun_dir[:, 2] > -1e-6)
        P_sky = inverse_tonemap(self.sky_decoder(z_sky, sun_dir, has).float())
        P_sun = torch.zeros_like(P_sky)
        M_sun = torch.zeros(B, 1, DOME_H, 128, device=self.device)
        if sun_dir is not None:
            idx = has.nonzero().flatten()
            if idx.numel():
                M = sun_mask(sun_dir[idx])
                M_sun[idx] = M
                decoded = sun_radiance(self.sun_decoder(z_sun[idx], M), sun_dir[idx],
                                       self.cfg.global_ae.sun_solid_angle_norm)
                E = sun_rgb_irradiance(decoded, P_sky[idx], M, None if sun_irradiance is None else sun_irradiance[idx])
                P_sun[idx] = sun_splat(sun_dir[idx], E, DOME_H, P_sky.dtype)
        return DomeParts(P_sky=P_sky, P_sun=P_sun, M_sun=M_sun, P_global=P_sky + P_sun)

    @torch.no_grad()
    def render_local(self, z_local: Tensor, z_sky: Tensor, z_sun: Tensor, sun_dir: Tensor | None,
                     has_sun: Tensor | None = None, sun_on: Tensor | None = None,
                     dome: DomeParts | None = None) -> tuple[Tensor, Tensor]:
        """Local panoramas from codes: ``pad(P_sky)(1 - M_sil) + P_app M_sil + w pad(P_sun)`` (SPEC §1, §2.3).

        The direct sun follows the point's verdict, not the silhouette: the panorama carries ``w`` times the dome's
        sun splat at the sun's direction whatever ``M_sil`` is there
        (:func:`model.lighting.compose.compose_local_sun`). The reference path renders every pixel in one batch, a
        mode in batches of its renderer batch size (:func:`model.modes.render_batch_size`).

        Args:
            z_local: (N, 64).  z_sky: (N, 16).  z_sun: (N, 45).  sun_dir: (N, 3) or None.
            has_sun: (N,) bool, whether the scene has a sun (M_cos and the decoded sun).
            sun_on: (N,) the sun's weight ``w``: bool (True = 1, the whole sun; False = 0, none) or float in [0, 1]
                (``LocalLighting.sun_weight``, ``/v1/render``'s ``sun_weight``); None = 1.
            dome: the decoded dome per pixel if already computed.

        Returns:
            (P_local (N, 3, 64, 128) linear HDR, M_sil (N, 1, 64, 128)).
        """
        check_shape(z_local, ["N", 64], "local_code")
        N = z_local.shape[0]
        B = N if self._mode is None else self._mode.render_batch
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
        with self._ctx():
            z_local = _finite(z_local.to(self.device, torch.float32), "local_code").clamp(-CODE_LIMIT, CODE_LIMIT)
            z_sky, z_sun = self._check_codes(z_sky, z_sun)
            check_shape(z_sky, [N, 16], "sky_code")
            if dome is None:
                dome = self.decode_dome(z_sky, z_sun, sun_dir, has_sun)
            has = dome.M_sun.flatten(1).amax(1) > 0
            if sun_dir is None:
                sun_dir = torch.zeros(N, 3, device=self.device)
            M_cos = cos_mask(sun_dir.to(self.device, torch.float32), present=has)
            if self._mode is None:
                T_app = self.appearance_renderer(z_local, z_sky, z_sun, M_cos).float()
                M_sil = self.silhouette_decoder(z_local).float()
            else:
                T_app, M_sil = self._mode.render(z_local, z_sky, z_sun, M_cos)
            P_app = inverse_tonemap(T_app)
            w = None if sun_on is None else _finite(sun_on.float(), "sun_on")
            return compose_local_sun(dome.P_sky, dome.P_sun, P_app, M_sil, w), M_sil

    @torch.no_grad()
    def sun_light(self, dome: DomeParts, has_sun: Tensor | None = None) -> Tensor:
        """RGB irradiance (B, 3) of a decoded dome's sun: ``sum max(P_global - P_sky, 0) * Omega`` over the dome, the
        sun's energy of SPEC §2.3 (the splat's irradiance; its mean over RGB is the decoded ``sun_irradiance``);
        zero where ``has_sun`` (B,) is False."""
        if not isinstance(dome, DomeParts):
            raise InputError("sun_light needs the decoded dome (call decode_dome first)")
        om = solid_angle(DOME_H, device=dome.P_global.device, dtype=torch.float64)
        E = ((dome.P_global.double() - dome.P_sky.double()).clamp_min(0.0) * om).sum(dim=(-2, -1)).float()
        if has_sun is not None:
            E = E * has_sun.to(E.dtype)[:, None].to(E.device)
        return E

    @torch.no_grad()
    def local_panoramas(self, loc: LocalLighting, g: GlobalLighting, dome: DomeParts, b: int = 0) -> Tensor:
        """Image ``b``'s local panoramas (N, 3, 64, 128), linear HDR: from the SH add-on head's coefficients where
        ``local_lighting`` computed them (``loc.sh_log``), else through the renderer; each pixel's sun weighted by
        ``loc.sun_weight``. ``dome`` is the decoded dome of the image batch (or of image ``b`` alone)."""
        return self._local_panoramas(loc, g, dome, b)[0]

    def _local_panoramas(self, loc: LocalLighting, g: GlobalLighting, dome: DomeParts, b: int) -> tuple[Tensor, Tensor]:
        N = loc.z_local.shape[1]
        on = loc.sun_weight[b].to(self.device)
        one = DomeParts(*(t[b:b + 1] if t.shape[0] > 1 else t for t in (dome.P_sky, dome.P_sun, dome.M_sun,
                                                                         dome.P_global)))
        if loc.sh_log is not None:
            with self._ctx():
                M_sil = (self.silhouette_decoder(loc.z_local[b]) if self._mode is None else
                         self._mode.silhouette(loc.z_local[b])).float()
            return sh_panoramas(loc.sh_log[b], one, on, M_sil), M_sil
        rep = lambda t: t[:1].expand(N, *t.shape[1:]).contiguous()  # noqa: E731
        return self.render_local(loc.z_local[b], rep(g.z_sky[b:b + 1]), rep(g.z_sun[b:b + 1]),
                                 rep(g.sun_dir[b:b + 1]), rep(g.has_sun[b:b + 1]), on,
                                 dome=DomeParts(*(rep(t) for t in (one.P_sky, one.P_sun, one.M_sun, one.P_global))))

    # ---------------------------------------------------------------- convenience
    @torch.no_grad()
    def estimate(self, image: Tensor, xy_net: Tensor | None = None, visibility_map: bool = False) -> dict:
        """Everything for one batch: keys ``features``, ``global``, ``dome`` and, with pixels, ``local``,
        ``P_local`` (B, N, 3, 64, 128) and ``M_sil`` (B, N, 1, 64, 128); ``visibility_map`` adds ``M_vis`` (in a
        mode, otherwise only what the pixels need is computed). The reference path renders all B x N pixels in
        one batch, a mode each image's pixels in its renderer batches."""
        f = self.encode(image)
        g = self.global_lighting(f)
        dome = self.decode_dome(g.z_sky, g.z_sun, g.sun_dir, g.has_sun, g.sun_irradiance)
        out = {"features": f, "global": g, "dome": dome}
        if visibility_map:
            out["M_vis"] = self.visibility(f)
        if xy_net is not None:
            loc = self.local_lighting(f, xy_net)
            B, N = loc.z_local.shape[:2]
            if self._mode is None:
                rep = lambda t: t.repeat_interleave(N, dim=0)  # noqa: E731
                dome_px = DomeParts(*(rep(t) for t in (dome.P_sky, dome.P_sun, dome.M_sun, dome.P_global)))
                P, M_sil = self.render_local(loc.z_local.reshape(B * N, 64), rep(g.z_sky), rep(g.z_sun),
                                             rep(g.sun_dir), rep(g.has_sun), loc.sun_weight.reshape(B * N).to(self.device),
                                             dome=dome_px)
                P, M_sil = P.reshape(B, N, 3, 64, 128), M_sil.reshape(B, N, 1, 64, 128)
            else:
                parts = [self._local_panoramas(loc, g, dome, b) for b in range(B)]
                P, M_sil = torch.stack([p[0] for p in parts]), torch.stack([p[1] for p in parts])
            out.update(local=loc, P_local=P, M_sil=M_sil)
        return out


def _prepare_pixels(xy_net: Tensor, B: int, device) -> Tensor:
    """Pixel positions (N, 2) (the same for every image) or (B, N, 2) → finite float32 (B, N, 2) on ``device``."""
    if xy_net.dim() == 2:
        xy_net = xy_net[None].expand(B, -1, -1)
    check_shape(xy_net, [B, "N", 2], "xy_net")
    return _finite(xy_net.to(device, torch.float32), "xy_net")


def _sun_fields(probs: Tensor) -> dict[str, Tensor]:
    """GlobalLighting's sun fields from a sun distribution (B, 257): the probabilities, the no-sun verdict and the
    direction (:func:`model.lighting.sun.mean_sun_direction`) with its elevation and azimuth."""
    d = mean_sun_direction(probs)
    el, az = dir_to_elaz(d)
    no_sun = probs[:, NO_SUN]
    return {"sun_probs": probs, "no_sun_prob": no_sun, "has_sun": no_sun < NO_SUN_THRESHOLD, "sun_dir": d,
            "sun_el": el, "sun_az": az}


def _empty_local(xy_net: Tensor) -> LocalLighting:
    """The local lighting of a request with no pixels (xy_net (B, 0, 2))."""
    B, dev = xy_net.shape[0], xy_net.device
    return LocalLighting(xy_net, torch.zeros(B, 0, 64, device=dev), torch.zeros(B, 0, device=dev), [[] for _ in range(B)])


def map_patches(M_vis: Tensor, xy_net: Tensor) -> Tensor:
    """The VIS_PATCH x VIS_PATCH patches (B, N, 7, 7) of M_vis (B, 1, 240, 320) centred on the pixels' rounded
    positions, shifted inward at the borders."""
    M = M_vis[:, 0]
    B, N = xy_net.shape[:2]
    H, W = M.shape[-2:]
    half = VIS_PATCH // 2
    cx = torch.round(xy_net[..., 0]).long().clamp(half, W - 1 - half)
    cy = torch.round(xy_net[..., 1]).long().clamp(half, H - 1 - half)
    off = torch.arange(-half, half + 1, device=M.device)
    rows = (cy[..., None, None] + off[:, None]).expand(B, N, VIS_PATCH, VIS_PATCH)
    cols = (cx[..., None, None] + off[None, :]).expand(B, N, VIS_PATCH, VIS_PATCH)
    bidx = torch.arange(B, device=M.device).view(B, 1, 1, 1).expand_as(rows)
    return M[bidx, rows, cols]


def classify_patches(patches: Tensor, g: GlobalLighting) -> tuple[Tensor, list[list[str]]]:
    """Sun visibility (B, N) and lit / shadowed / uncertain per pixel from M_vis patches (B, N, 7, 7).

    lit: the whole patch >= VIS_LIT and the image has a sun; shadowed: the whole patch <= VIS_SHADOW, or no sun;
    else uncertain. The visibility is the patch mean times the probability that there is a sun.
    """
    B, N = patches.shape[:2]
    patch = patches.flatten(2).float()  # (B, N, 49)
    p_sun = (1.0 - g.no_sun_prob)[:, None]
    vis = (patch.mean(-1) * p_sun).clamp(0, 1)
    lit = (patch.min(-1).values >= VIS_LIT) & g.has_sun[:, None]
    shadow = (patch.max(-1).values <= VIS_SHADOW) | ~g.has_sun[:, None]
    cls = [["lit" if lit[b, n] else "shadowed" if shadow[b, n] else "uncertain" for n in range(N)]
           for b in range(B)]
    return vis, cls
