"""Fixtures of the synthetic-data tests: one scalar_rgb Mitsuba renderer at a tiny resolution, shared.

Mitsuba's variant is process-wide; these tests force ``scalar_rgb`` (no LLVM needed) through
URBANLIGHT_MI_VARIANT before model.synth.render is imported.
"""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("URBANLIGHT_MI_VARIANT", "scalar_rgb")

W, H = 40, 30
"""Camera size of the rendered test samples (probes stay 128x64)."""


@pytest.fixture(scope="session")
def renderer():
    pytest.importorskip("mitsuba")
    from model.synth.render import Renderer

    return Renderer("test", width=W, height=H, threads=2, n_probes=4)


@pytest.fixture(scope="session")
def cfg_factory():
    from model.synth.generate import GenConfig

    def make(**kw):
        base = dict(quality="test", lightings=1, width=W, height=H)
        base.update(kw)
        return GenConfig(**base)

    return make


@pytest.fixture(scope="session")
def sunny_sample(renderer, cfg_factory):
    """One clear-sky sample (seed 2000611) with its city in the lighting frame."""
    from model.synth.generate import render_scene

    s = render_scene(renderer, 2_000_611, cfg_factory(condition="clear"))[0]
    assert s["meta"]["sunny"], "a clear sky must be sunny"
    return s


@pytest.fixture(scope="session")
def overcast_sample(renderer, cfg_factory):
    from model.synth.generate import render_scene

    return render_scene(renderer, 2_000_612, cfg_factory(condition="overcast"))[0]
