"""Training-stage configs: steps, optimiser and loss coefficients (defaults: reference notes §4, re-derived
for SPEC §2.5's units where they depended on the original's x4 scale and [0, 2000] clamp)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

__all__ = ["Stage1Config", "Stage1SunDecoderConfig", "Stage2Config", "Stage3Config", "Stage3TrunkConfig", "STAGE_CONFIGS", "stage_config"]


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
    """Global autoencoder on sky domes (reference notes §4.1)."""

    lr: float = 2e-4
    info_lr_mult: float = 5.0
    """The info encoders E'_sky, E'_sun train at lr x 5 (original)."""
    distort_p: float = 0.5
    sky_clip: float = 50.0
    """E_sky sees and D_sky reconstructs min(H, sky_clip): the sky with the sun clipped off. The original's 1.0 was
    in its x4 units; in ours (1 = the photo's white point) overcast skies are 1-4 and the splatted sun 10^3-10^4,
    so 50 removes the sun but keeps every sky (measured on 60 held-out domes: 90th pct of the 20th-brightest pixel 13)."""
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
    """Stage 1d: D_sun alone refitted on sky domes, every other network frozen (E_sun's codes keep their meaning, so
    the estimator's code heads and the appearance renderer that take z_sun stay valid).

    Stage 1's energy term compares the sun mask's raw sum with the decoder's; the evaluation (and a user) measures
    the sun as the 9x9 window's excess over the ring just outside it on the composed dome (model.eval.metrics
    sun_energy). This stage trains D_sun for that quantity, in log ratio, on a mix of generator domes and the sky
    domes of scene samples (whose exposure spans a wider range than the generator's).
    """

    steps: int = 1200
    batch: int = 16
    """v5's D_sun: 1,200 x 16 (640 s on a 2-core AMD EPYC, 30 samples/s)."""
    lr: float = 2e-4
    distort_p: float = 0.5
    sky_clip: float = 50.0
    scene_fraction: float = 0.5
    """Share of each batch drawn from the scene samples' sky domes (when --data is given)."""
    w_energy: float = 1.0
    """|ln((E_pred + eps) / (E_true + eps))| per channel, E measured as the evaluation does."""
    energy_eps: float = 1e-2
    w_sun: float = 10.0
    w_hdr: float = 10.0
    w_sun_out: float = 1.0
    solid_angle_norm: bool = False
    """Switch the model's D_sun to the solid-angle-normalised patch (GlobalAEConfig.sun_solid_angle_norm) before
    refitting it: the decoded sun's energy then no longer falls with the elevation it is decoded at, so an
    elevation error (or a user moving the sun) does not change the sun's irradiance."""


@dataclass(frozen=True)
class Stage2Config(_Common):
    """Local autoencoder on probe pairs (reference notes §4.2)."""

    steps: int = 8000
    batch: int = 16
    """Probes per step: batch/2 pairs (same scene and pixel, two lightings)."""
    lr: float = 2e-4
    rotate_p: float = 0.6
    """Probability of a random azimuth roll of the batch (paper 0.6, original command 0.8)."""
    distort_p: float = 0.5
    local_clip: float = 4.0
    """Local content (silhouette pixels) is clipped to this before the log map, for the encoder and the target."""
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
    """Weight of the expected-direction cosine term on the sun-position head (as stage 3s; 0 = the paper's loss)."""
    w_irradiance: float = 0.0
    """Weight of L1 on ln(E + irradiance_eps) for the explicit sun-irradiance head, where the model has one (as
    stage 3i: sunny photos whose measured sun is at least min_irradiance)."""
    irradiance_eps: float = 1e-3
    min_irradiance: float = 1e-2


@dataclass(frozen=True)
class Stage3TrunkConfig(Stage3Config):
    """Stage 3t: the full stage 3 with the frozen pretrained trunk fine-tuned too (its BN statistics kept), from a
    trained model (e.g. the shipped one): every estimator network trains at once, so the fusion and heads follow the
    trunk. Defaults fit a fine-tune of a model whose heads came from the cached-feature stages: a lower learning
    rate, the trunk at a tenth of it, and the sun-position and irradiance losses those stages trained with
    (stage 3s's wide soft target and cosine term, stage 3i's L1). Meant for a GPU: a step of 16 photos costs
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
    """Stage 3g: the global heads (sky code, sun code, sun position) and the trunk fusion on cached features.

    Runs before the full stage 3 when the backbone is a frozen pretrained trunk (model.train.trunk_cache): the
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
    """Weight of the sun-energy term: |ln((E_pred + eps)/(E_true + eps))| per channel, E the sun's energy in the dome
    decoded from the predicted codes at the true sun, measured as the evaluation does (0: not computed)."""
    energy_eps: float = 1e-2
    energy_dir: str = "true"
    """Where the energy term decodes and measures the predicted sun: "true" (the true sun) or "reported" (where the
    model's own, frozen sun-position head puts it, as the evaluation and every user see it: D_sun's patch depends on
    the position, and a code learnt at the true sun comes out weaker at the hedged, higher reported one)."""

    def __post_init__(self) -> None:  # refused when the stage is configured, before any feature cache is built
        if self.energy_dir not in ("true", "reported"):
            raise ValueError(f"energy_dir must be 'true' or 'reported', got {self.energy_dir!r}")


@dataclass(frozen=True)
class Stage3SunConfig(Stage3GlobalConfig):
    """Stage 3s: only the sun-position head, on cached F_global (after stage 3 or 3h; everything else frozen).

    With ``new_head``, a model whose head is of another kind gets a freshly initialised one of that kind first
    (``sun_head`` of the estimator config, e.g. "compact", recorded in the model's config); a head of that kind
    already is fine-tuned. Defaults are those that measured
    best on held-out seeds (wide soft target, the cosine term, a larger batch: the head is cheap).
    """

    steps: int = 2000
    batch: int = 64
    lr: float = 1e-3
    sun_sigma_deg: float = 15.0
    w_sun_cos: float = 1.0
    new_head: str = "compact"
    """"" keeps the model's current sun-position head, whatever its kind, and fine-tunes it."""


@dataclass(frozen=True)
class Stage3SunCodeConfig(Stage3GlobalConfig):
    """Stage 3e: only the sun-code head, on cached F_global, with the measured sun energy as a loss beside the code
    and patch terms (the code's 45 numbers weigh alike in L2, the sun's energy hangs on a few of them)."""

    steps: int = 600
    batch: int = 32
    lr: float = 2e-4
    w_pos: float = 0.0
    w_sky_code: float = 0.0
    w_pano_sky: float = 0.0
    w_sun_energy: float = 1.0
    energy_dir: str = "reported"
    """v7's setting: on val_s5 + val_std it beat "true" on the sun's energy in all four conditions (clean and
    camera-shifted; card sun_energy_study_v7)."""


@dataclass(frozen=True)
class Stage3VisConfig(_Common):
    """Stage 3v: only the sun-visibility head M_vis, on cached F_global (after stage 3; everything else frozen).

    The full stage 3 sees each photo a few times at most on a CPU; with F_global cached (clean and camera-shifted
    photos, each mirrored with its mirrored visibility map) the head alone gets many more passes. Same L2 loss as
    stage 3's L_vis.
    """

    steps: int = 1500
    batch: int = 16
    lr: float = 2e-4
    w_vis: float = 2.0
    n_shift: int = 2
    """Camera-shifted variants per photo in the cache (as stage 3g/3h: the same cache is reused)."""


@dataclass(frozen=True)
class Stage3IrradianceConfig(_Common):
    """Stage 3i: the explicit sun-irradiance head alone, on cached F_global (sunny photos; everything else frozen).

    Target: ln(E + eps), E the sun's irradiance in the true dome as the evaluation measures it (the 9x9 window's
    excess over the ring around it, mean RGB; :func:`model.eval.metrics.sun_energy`); L1. A fresh head starts from
    the sun-code head's layers (the same layout; they already read the sun from F_global), with a new output layer.
    """

    steps: int = 1500
    batch: int = 64
    lr: float = 3e-4
    eps: float = 1e-3
    min_irradiance: float = 1e-2
    """Sunny photos whose measured sun is below this (a sun at the horizon behind haze) are left out."""
    n_shift: int = 2
    """Camera-shifted variants per photo in the cache (as stages 3g/3h/3s/3e/3v: the same cache is reused)."""


STAGE_CONFIGS = {"stage1": Stage1Config, "stage1d": Stage1SunDecoderConfig, "stage2": Stage2Config, "stage3": Stage3Config, "stage3t": Stage3TrunkConfig,
                 "stage3g": Stage3GlobalConfig, "stage3h": Stage3GlobalConfig, "stage3s": Stage3SunConfig, "stage3e": Stage3SunCodeConfig, "stage3v": Stage3VisConfig,
                 "stage3i": Stage3IrradianceConfig}


def stage_config(stage: str, **overrides) -> _Common:
    cls = STAGE_CONFIGS[stage]
    names = {f.name for f in fields(cls)}
    bad = sorted(set(overrides) - names)
    if bad:
        raise ValueError(f"{stage}: unknown settings {bad}; valid: {sorted(names)}")
    return replace(cls(), **overrides)


def to_dict(cfg) -> dict:
    return asdict(cfg)
