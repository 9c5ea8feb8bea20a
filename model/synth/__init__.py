"""Procedural synthetic urban-lighting data (SPEC §3): scenes, skies, Mitsuba 3 renders, datasets.

``city``, ``camera`` and ``sky`` are pure numpy (no mitsuba); ``render`` alone imports mitsuba;
``cli`` drives ``python -m model.synth``.
"""

GENERATOR_VERSION = "0.5.0"
"""Bumped whenever a seed would render differently (0.1.0: held-out set of the first session;
0.2.0: tree crowns at eye level keep the camera out; 0.3.0: quality "default" is chosen per CPU class, 8/16 spp
on AVX-512, and the old 16/32 spp default is "standard"; 0.3.1: the sun's and the clear sky's RGB clipped at 0, which changes only
suns within ~3 degrees of the horizon, whose blue was negative; 0.4.0: clean photos (OIDN with albedo/normal AOVs),
views with sky and street (camera ranges of SPEC §3, roll), randomised auto-exposure, photo-only samples, and the
out-of-domain settings for the seeds of model.splits.OOD_SPLITS; 0.5.0: the local-panorama labels of the clean
qualities denoised on their surfaces before the sun is splatted, which ``python -m model.synth denoise-probes``
applies to a 0.4.0 set in place)."""

__all__ = ["GENERATOR_VERSION"]
