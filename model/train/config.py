"""Training-stage configs and the stage presets of ``python -m model.train``.

Four stages: ``stage1`` (the sky/sun autoencoder on domes), ``stage2`` (the local autoencoder), ``stage3`` (the
estimator), ``finetune`` (some networks of a built model, configured by what trains, what it reads and named loss
weights). Each stage has named presets (:data:`STAGE_PRESETS`); a preset's config holds its steps, optimiser and
loss weights (defaults: reference notes §4, re-derived for SPEC §2.5's units where they depended on the original's
x4 scale and [0, 2000] clamp); ``--set KEY=VALUE`` changes one. The architecture is the built model's: no preset
adds, removes or replaces a network."""

from __future__ import annotations

import importlib
from dataclasses import asdict, dataclass, fields, replace

__all__ = ["Stage1Config", "Stage1PlateauConfig", "Stage1SunDecoderConfig", "Stage2Config", "Stage2PlateauConfig", "Stage3Config",
           "Stage3TrunkConfig", "Stage3GlobalConfig", "Stage3SunConfig", "Stage3SunCodeConfig", "Stage3VisConfig",
           "Stage3IrradianceConfig", "SHHeadConfig", "Preset", "STAGES", "STAGE_PRESETS", "READS", "get_preset",
           "stage_config", "to_dict"]


@dataclass(frozen=True)
class _Common:
    steps: int = 20000
    """Optimiser steps of the stage."""
    batch: int = 16
    """Samples per step (per process under torchrun)."""
    lr: float = 2e-4
    """Adam learning rate; cosine-decayed to lr_final_frac * lr over the steps."""
    lr_final_frac: float = 0.05
    weight_decay: float = 0.0
    ckpt_minutes: float = 5.0
    """Write a resumable training checkpoint at least this often."""
    log_every: int = 10
    seed: int = 0
    precision: str = "auto"
    """"fp32", "bf16" (autocast) or "auto": an interleaved probe at the start of a run picks bf16 only where it is
    >= 1.2x faster (model.train.loop.decide_precision, model.runtime.probe_training)."""


@dataclass(frozen=True)
class Stage1Config(_Common):
    """Global autoencoder on sky domes (reference notes §4.1); the sky clip is the model's
    (``GlobalAEConfig.sky_clip``)."""

    lr: float = 2e-4
    info_lr_mult: float = 5.0
    """The info encoders E'_sky, E'_sun train at lr x 5 (original)."""
    distort_p: float = 0.5
    w_sky: float = 10.0
    """L1 in log space between D_sky and the clipped sky, outside the sun mask."""
    w_sun: float = 10.0
    """L1 in log space between D_sun and the dome inside the sun mask."""
    w_hdr: float = 10.0
    """L1 in log space of the composite dome (replaces the original's linear L1, dominated by the sun pixel)."""
    w_energy: float = 1.0
    """|log(1+E_pred) - log(1+E_true)| of the sun's integrated energy (sunny domes): the sun's brightness."""
    w_sun_out: float = 1.0
    """L2 of D_sun outside the sun mask (the paper's L_sun)."""
    w_info: float = 0.1
    """L2 code consistency through the info encoders (each of sky and sun)."""


@dataclass(frozen=True)
class Stage1SunDecoderConfig(_Common):
    """Stage 1, preset ``sun-energy``: D_sun alone refitted on sky domes, every other network frozen (E_sun's codes keep their meaning, so
    the estimator's code heads and the appearance renderer that take z_sun stay valid).

    Stage 1's energy term compares the sun mask's raw sum with the decoder's; the evaluation (and a user) measures
    the sun as the 9x9 window's excess over the ring just outside it on the composed dome (model.eval.metrics
    sun_energy). This stage trains D_sun for that quantity, in log ratio, on a mix of generator domes and the sky
    domes of scene samples (whose exposure spans a wider range than the generator's).
    """

    steps: int = 1200
    batch: int = 16
    """The shipped D_sun: 1,200 x 16 (640 s on a 2-core AMD EPYC, 30 samples/s)."""
    lr: float = 2e-4
    distort_p: float = 0.5
    scene_fraction: float = 0.5
    """Share of each batch drawn from the scene samples' sky domes (when --data is given)."""
    w_energy: float = 1.0
    """|ln((E_pred + eps) / (E_true + eps))| per channel, E measured as the evaluation does."""
    energy_eps: float = 1e-2
    energy_measure: str = "window"
    """Which energy of the decoded sun the term compares with the true dome's measured one: "window" (the 9x9 window's
    excess over its ring on the dome composed with D_sun's patch) or "splat" (the energy the service's sun splat
    carries, :func:`model.lighting.sun.sun_rgb_irradiance`: the patch's excess over D_sky's whole dome)."""
    w_sun: float = 10.0
    w_hdr: float = 10.0
    w_sun_out: float = 1.0


@dataclass(frozen=True)
class Stage2Config(_Common):
    """Local autoencoder on probe pairs (reference notes §4.2); the local clip is the model's
    (``LocalAEConfig.local_clip``)."""

    steps: int = 8000
    batch: int = 16
    """Probes per step: batch/2 pairs (same scene and pixel, two lightings)."""
    lr: float = 2e-4
    rotate_p: float = 0.6
    """Probability of a random azimuth roll of the batch (paper 0.6, original command 0.8)."""
    distort_p: float = 0.5
    w_app: float = 1.0
    w_app_l2: float = 1.0
    w_sil: float = 0.05
    w_sil_l2: float = 0.05
    w_id: float = 0.1
    w_cross: float = 0.5
    w_cross_l2: float = 0.5


@dataclass(frozen=True)
class Stage3Config(_Common):
    """The estimator on photos, code labels and panoramas (reference notes §4.3)."""

    steps: int = 30000
    batch: int = 8
    lr: float = 4e-4
    w_vis: float = 2.0
    w_pos: float = 1.0
    """Softmax cross-entropy over 257 classes (256 cells + no sun)."""
    sun_sigma_deg: float = 0.0
    """Soft sun-position target width (model.train.stages.soft_sun_targets); 0 = the paper's one-hot."""
    w_sky_code: float = 1.0
    w_sun_code: float = 2.0
    w_local_code: float = 1.0
    w_pano_sky: float = 0.5
    w_pano_sun: float = 0.5
    w_pano_app: float = 2.0
    w_pano_sil: float = 0.5
    pano_probes: int = 2
    """Probes per image that go through the frozen renderer for L_pano (all probes get L_code)."""
    predicted_codes_p: float = 0.5
    """Fraction of the batch whose renderer input uses the predicted global codes and sun (exposure bias)."""
    photo_aug_p: float = 0.8
    """Probability of a camera-pipeline perturbation of the input photo (tone curve, WB, noise, JPEG-like blur)."""
    w_sun_cos: float = 0.0
    """Weight of the expected-direction cosine term on the sun-position head (as finetune ``sun-position``; 0 = the
    paper's loss)."""
    w_irradiance: float = 0.0
    """Weight of L1 on ln(E + irradiance_eps) for the explicit sun-irradiance head, where the model has one (as
    finetune ``irradiance``: sunny photos whose measured sun is at least min_irradiance); 0 leaves the head frozen."""
    irradiance_eps: float = 1e-3
    min_irradiance: float = 1e-2


@dataclass(frozen=True)
class Stage3TrunkConfig(Stage3Config):
    """Finetune ``estimator-trunk``: stage 3's losses with the frozen pretrained trunk fine-tuned too (its BN statistics kept), from a
    trained model (e.g. the shipped one): every estimator network trains at once, so the fusion and heads follow the
    trunk. Defaults fit a fine-tune of a model whose heads came from the cached-feature stages: a lower learning
    rate, the trunk at a tenth of it, and the sun-position and irradiance losses those presets train with
    (``sun-position``'s wide soft target and cosine term, ``irradiance``'s L1). Meant for a GPU: a step of 16 photos costs
    several seconds on a 2-core CPU."""

    steps: int = 20000
    batch: int = 16
    lr: float = 1e-4
    trunk_lr_mult: float = 0.1
    """The trunk's learning rate is lr x this (pretrained features move slowly)."""
    sun_sigma_deg: float = 15.0
    w_sun_cos: float = 1.0
    w_irradiance: float = 1.0


@dataclass(frozen=True)
class Stage3GlobalConfig(_Common):
    """Finetune ``global-heads`` (and ``heads``): the global heads (sky code, sun code, sun position) and, reading
    cached trunk features, the trunk fusion.

    ``global-heads`` runs before stage 3 when the backbone is a frozen pretrained trunk (model.train.trunk_cache): the
    trunk's features of every photo variant (clean / camera-shifted, each also mirrored) are computed once, so a
    step costs only the fusion and the global heads, and many more epochs fit the same budget.
    """

    steps: int = 3000
    batch: int = 32
    lr: float = 4e-4
    w_pos: float = 1.0
    w_sky_code: float = 1.0
    w_sun_code: float = 2.0
    w_pano_sky: float = 0.5
    w_pano_sun: float = 0.5
    n_shift: int = 2
    """Camera-shifted variants per photo in the cache (plus the clean one; all also mirrored)."""
    sun_sigma_deg: float = 6.0
    """Angular width of the soft sun-position target over the cell centres (0: the paper's one-hot target)."""
    w_sun_cos: float = 0.0
    """Weight of 1 − cos(angle) between the true sun and the probability-weighted mean of the cell centres (sunny
    samples): a dense signal that neighbouring cells share, beside the cross-entropy."""
    w_sun_energy: float = 0.0
    """Weight of the sun-energy term: |ln((E_pred + eps)/(E_true + eps))| per channel, E_pred the sun's energy in the
    dome decoded from the predicted codes where the model's own, frozen sun-position head puts the sun (as the
    evaluation and every user see it: D_sun's patch depends on the position), E_true the true dome's at the true sun,
    both measured as the evaluation does (0: not computed)."""
    energy_eps: float = 1e-2
@dataclass(frozen=True)
class Stage3SunConfig(Stage3GlobalConfig):
    """Finetune ``sun-position``: only the sun-position head (whatever its kind), on cached F_global (after stage
    3; everything else frozen). Defaults are those that measured best on held-out seeds (wide soft target, the cosine
    term, a larger batch: the head is cheap)."""

    steps: int = 2000
    batch: int = 64
    lr: float = 1e-3
    sun_sigma_deg: float = 15.0
    w_sun_cos: float = 1.0


@dataclass(frozen=True)
class Stage3SunCodeConfig(Stage3GlobalConfig):
    """Finetune ``sun-code``: only the sun-code head, on cached F_global, with the measured sun energy as a loss beside the code
    and patch terms (the code's 45 numbers weigh alike in L2, the sun's energy hangs on a few of them)."""

    steps: int = 600
    batch: int = 32
    lr: float = 2e-4
    w_pos: float = 0.0
    w_sky_code: float = 0.0
    w_pano_sky: float = 0.0
    w_sun_energy: float = 1.0
@dataclass(frozen=True)
class Stage3VisConfig(_Common):
    """Finetune ``visibility``: only the sun-visibility head M_vis, on cached F_global (after stage 3; everything
    else frozen).

    The full stage 3 sees each photo a few times at most on a CPU; with F_global cached (clean and camera-shifted
    photos, each mirrored with its mirrored visibility map) the head alone gets many more passes. Same L2 loss as
    stage 3's L_vis.
    """

    steps: int = 1500
    batch: int = 16
    lr: float = 2e-4
    w_vis: float = 2.0
    n_shift: int = 2
    """Camera-shifted variants per photo in the cache (as the other cached-feature presets: the same cache is
    reused)."""


@dataclass(frozen=True)
class Stage3IrradianceConfig(_Common):
    """Finetune ``irradiance``: the explicit sun-irradiance head alone, on cached F_global (sunny photos; everything
    else frozen).

    Target: ln(E + eps), E the sun's irradiance in the true dome as the evaluation measures it (the 9x9 window's
    excess over the ring around it, mean RGB; :func:`model.eval.metrics.sun_energy`); L1. With
    ``init_from_sun_code``, a run's first step starts the head from the sun-code head's layers (the same layout;
    they already read the sun from F_global), with a small output layer whose bias is the mean target.
    """

    steps: int = 1500
    batch: int = 64
    lr: float = 3e-4
    eps: float = 1e-3
    min_irradiance: float = 1e-2
    """Sunny photos whose measured sun is below this (a sun at the horizon behind haze) are left out."""
    n_shift: int = 2
    """Camera-shifted variants per photo in the cache (as the other cached-feature presets: the same cache is
    reused)."""
    init_from_sun_code: bool = True




@dataclass(frozen=True)
class Stage1PlateauConfig(Stage1Config):
    """Stage 1, preset ``plateau``: :class:`Stage1Config`'s loss weights, then validation domes, a plateau schedule,
    a stop rule and a time cap (:func:`model.train.stage1_domes.train_stage1`)."""

    steps: int = 1_000_000
    """Upper bound only: the stop rule or ``max_hours`` ends the run."""
    batch: int = 16
    lr: float = 5e-4
    lr_factor: float = 0.5
    """ReduceLROnPlateau: the learning rate is multiplied by this when the validation figure stalls."""
    lr_patience: int = 1
    """... for more than this many evaluations."""
    lr_min: float = 1e-5
    eval_every: int = 300
    val_n: int = 256
    stop_window: int = 3
    stop_rel: float = 0.01
    max_hours: float = 6.0
    """Cap on the training time in hours of the whole machine's ``threads`` cores: the process CPU time divided by
    the torch thread count (on a shared machine the wall time also counts the waits for the CPU); both are logged."""
    rotate_p: float = 1.0
    """Share of batches rotated in azimuth by a random whole number of columns."""
    ckpt_minutes: float = 5.0
    log_every: int = 20


@dataclass(frozen=True)
class Stage2PlateauConfig(Stage2Config):
    """Stage 2, preset ``plateau``: :class:`Stage2Config`'s loss weights, then validation probes, a plateau schedule,
    a stop rule and a time cap (:func:`model.train.stage2_probes.train_stage2`)."""

    steps: int = 1_000_000
    """Upper bound only: the stop rule or ``max_hours`` ends the run."""
    lr_factor: float = 0.5
    """ReduceLROnPlateau: the learning rate is multiplied by this when the validation figure stalls."""
    lr_patience: int = 1
    """... for more than this many evaluations."""
    lr_min: float = 1e-5
    eval_every: int = 500
    val_n: int = 1000
    """Validation probes: the first this many of the --val samples (name order)."""
    val_batch: int = 64
    """Probes per forward pass of the validation."""
    stop_window: int = 3
    stop_rel: float = 0.01
    max_hours: float = 10.0
    """Cap on the training time in hours of the machine's ``threads`` cores: the process CPU time divided by the
    torch thread count (the wall time, which on a shared machine also counts the waits, is logged beside it)."""
    repack_frac: float = 0.05
    """At an evaluation, the training directory is packed again when its finished samples grew by this share."""
    ckpt_minutes: float = 5.0
    log_every: int = 20


@dataclass(frozen=True)
class SHHeadConfig:
    """Finetune ``sh-head``: the SH add-on head on cached F_local patches of the frozen estimator."""

    steps: int = 4000
    """Optimiser steps."""
    batch: int = 256
    """Probes per step."""
    lr: float = 1e-3
    """Adam learning rate, cosine-decayed to lr_final_frac * lr."""
    lr_final_frac: float = 0.05
    weight_decay: float = 1e-3
    """Adam's L2 penalty; with 400 training samples 1e-3 cut the validation MSE 18 % below the mean predictor where
    1e-5 overfitted above it."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the MLP."""
    val_frac: float = 0.05
    """Fraction of scenes held out for validation (split by scene id, so both lightings of a scene stay together)."""
    extract_batch: int = 8
    """Images per forward pass when extracting the frozen features."""
    log_every: int = 100
    """Training loss logged and validation MSE evaluated every this many steps; the head with the best validation
    MSE is kept (early stopping), the last one when there is no validation split."""
    seed: int = 0


STAGES = ("stage1", "stage2", "stage3", "finetune")
"""The training stages of ``python -m model.train``."""

READS = {
    "domes": "sky domes (--domes; stage 1)",
    "samples": "full samples: photos with their probes' panoramas and code labels (--data)",
    "photos": "photos and their domes and visibility maps (--data: full or photo-only samples)",
    "trunk-features": "cached features of the frozen pretrained trunk for each photo variant (from --data)",
    "global-features": "cached F_global (trunk + fusion) for each photo variant (from --data)",
    "local-features": "cached F_local patches at the probes (from --data: full samples)",
}
"""What a preset reads."""


@dataclass(frozen=True)
class Preset:
    """A named configuration of one stage: what it trains, what it reads, its config (steps, optimiser, named loss
    weights), and the name of its record in the run's ``meta.stages`` (and of its files in the run directory)."""

    stage: str
    name: str
    config: type | str
    """Config dataclass, or "module:Class" imported when the preset is used."""
    trains: tuple[str, ...]
    reads: str
    summary: str
    record: str

    def config_class(self) -> type:
        if isinstance(self.config, str):
            mod, _, cls = self.config.partition(":")
            try:
                return getattr(importlib.import_module(mod), cls)
            except (ImportError, AttributeError) as e:
                raise SystemExit(f"{self.stage} --preset {self.name}: {self.config} is not available ({e})") from None
        return self.config


_GLOBAL_HEADS = ("sky_code_head", "sun_code_head", "sun_position_head")
_P = Preset
STAGE_PRESETS: dict[str, dict[str, Preset]] = {
    "stage1": {
        "default": _P("stage1", "default", Stage1Config, ("sky_encoder", "sun_encoder", "sky_decoder", "sun_decoder"),
                      "domes", "the sky/sun autoencoder (and the info encoders), a fixed number of steps", "stage1"),
        "plateau": _P("stage1", "plateau", Stage1PlateauConfig,
                      ("sky_encoder", "sun_encoder", "sky_decoder", "sun_decoder"), "domes",
                      "the same until it reconstructs: validation domes (--val), plateau schedule, stop rule, "
                      "time cap", "stage1"),
        "sun-energy": _P("stage1", "sun-energy", Stage1SunDecoderConfig, ("sun_decoder",), "domes",
                         "D_sun alone, for the sun's energy as the evaluation measures it (domes and, with --data, "
                         "the samples' domes)", "sun-energy"),
    },
    "stage2": {
        "default": _P("stage2", "default", Stage2Config, ("local_encoder", "silhouette_decoder", "appearance_renderer"),
                      "samples", "the local autoencoder on probe pairs (two lightings of a scene)", "stage2"),
        "plateau": _P("stage2", "plateau", Stage2PlateauConfig,
                      ("local_encoder", "silhouette_decoder", "appearance_renderer"), "samples",
                      "the same until it reconstructs: validation probes (--val), plateau schedule, stop rule, "
                      "time cap", "stage2"),
    },
    "stage3": {
        "default": _P("stage3", "default", Stage3Config, ("estimator",), "samples",
                      "the estimator (a frozen pretrained trunk stays frozen) on code labels and through the "
                      "frozen decoders", "stage3"),
    },
    "finetune": {
        "global-heads": _P("finetune", "global-heads", Stage3GlobalConfig, ("fusion", *_GLOBAL_HEADS),
                           "trunk-features", "the trunk fusion and the global heads (before stage 3)", "global-heads"),
        "heads": _P("finetune", "heads", Stage3GlobalConfig, _GLOBAL_HEADS, "global-features",
                    "the global heads (after stage 3)", "heads"),
        "sun-position": _P("finetune", "sun-position", Stage3SunConfig, ("sun_position_head",), "global-features",
                           "the sun-position head, soft target and cosine term", "sun-position"),
        "sun-code": _P("finetune", "sun-code", Stage3SunCodeConfig, ("sun_code_head",), "global-features",
                       "the sun-code head with the sun-energy term at the reported sun", "sun-code"),
        "irradiance": _P("finetune", "irradiance", Stage3IrradianceConfig, ("sun_irradiance_head",),
                         "global-features", "the sun-irradiance head (sunny photos)", "irradiance"),
        "visibility": _P("finetune", "visibility", Stage3VisConfig, ("visibility_head",), "global-features",
                         "the sun-visibility head", "visibility"),
        "estimator-trunk": _P("finetune", "estimator-trunk", Stage3TrunkConfig, ("estimator", "trunk"), "samples",
                              "stage 3 with the pretrained trunk fine-tuned too (sized for a GPU)", "estimator-trunk"),
        "trunk-sun": _P("finetune", "trunk-sun", "model.train.trunk_sun:TrunkSunConfig",
                        ("trunk (upper stages)", "fusion", *_GLOBAL_HEADS, "sun_irradiance_head", "visibility_head"),
                        "photos", "the upper trunk stages, fusion, global heads and visibility on photos (early "
                        "trunk stages cached; model.train.trunk_sun)", "trunk-sun"),
        "sh-head": _P("finetune", "sh-head", SHHeadConfig, ("sh_head (add-on file)",), "local-features",
                      "the SH add-on head, written beside the run's model as model-sh.pt", "sh-head"),
    },
}
"""Every stage's presets; ``default`` is the one a stage runs without ``--preset`` (finetune needs one)."""


def get_preset(stage: str, name: str | None = None) -> Preset:
    """The preset ``name`` of ``stage`` (``None``: its default); a clear error names the valid ones."""
    if stage not in STAGE_PRESETS:
        raise ValueError(f"unknown stage {stage!r}; valid: {', '.join(STAGES)}")
    presets = STAGE_PRESETS[stage]
    if name is None:
        if "default" not in presets:
            raise ValueError(f"{stage} needs --preset: one of {', '.join(presets)}")
        name = "default"
    if name not in presets:
        raise ValueError(f"{stage}: unknown preset {name!r}; valid: {', '.join(presets)}")
    return presets[name]


def stage_config(stage: str, preset: str | None = None, /, **overrides):
    """The config of ``stage``'s ``preset`` with ``overrides`` (unknown names are refused, naming the valid ones)."""
    cls = get_preset(stage, preset).config_class()
    names = {f.name for f in fields(cls)}
    bad = sorted(set(overrides) - names)
    if bad:
        raise ValueError(f"{stage} {preset or 'default'}: unknown settings {bad}; valid: {sorted(names)}")
    if "hidden" in overrides and isinstance(overrides["hidden"], list):
        overrides = {**overrides, "hidden": tuple(overrides["hidden"])}
    return replace(cls(), **overrides)


def to_dict(cfg) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(cfg).items()}
