"""Golden output slices: a fixed input through the random ``tiny`` preset (seed 1234) and through the shipped
weights, fp32 on 1 thread, against tests/golden/output_slices.json (rtol = atol = 1e-4). A failure means the numbers
changed: if that was meant (new weights, a changed network or decoder), regenerate the file with
``python tests/golden/make_output_slices.py`` and say why in the commit."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.golden.make_output_slices import THREADS, TINY_SEED, slices

GOLDEN = json.loads((Path(__file__).parent / "golden" / "output_slices.json").read_text())
TOL = 1e-4


@pytest.fixture()
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(THREADS)
    yield
    torch.set_num_threads(n)


def compare(got: dict, want: dict) -> None:
    assert set(got) == set(want), f"slices differ: {sorted(set(got) ^ set(want))}"
    bad = []
    for k, w in want.items():
        g = np.asarray(got[k], dtype=np.float64)
        w = np.asarray(w, dtype=np.float64)
        if g.shape != w.shape:
            bad.append(f"{k}: shape {g.shape} != {w.shape}")
        elif not np.allclose(g, w, rtol=TOL, atol=TOL):
            i = int(np.argmax(np.abs(g - w) - TOL * np.abs(w)))
            bad.append(f"{k}: max |diff| {np.abs(g - w).max():.3g} (element {i}: {g.flat[i]:.7g} vs {w.flat[i]:.7g})")
    assert not bad, "outputs changed (regenerate tests/golden/output_slices.json if meant):\n" + "\n".join(bad)


def test_tiny_golden_slices(one_thread):
    from model.facade import LightingModel

    assert GOLDEN["tiny"]["seed"] == TINY_SEED
    compare(slices(LightingModel.build("tiny", seed=TINY_SEED)), GOLDEN["tiny"]["slices"])


def test_shipped_golden_slices(one_thread):
    from model.facade import LightingModel

    m = LightingModel.load()
    assert m.sha256 == GOLDEN["shipped"]["sha256"], "shipped weights changed: regenerate the golden slices"
    compare(slices(m), GOLDEN["shipped"]["slices"])


def test_compare_catches_a_change():
    want = GOLDEN["tiny"]["slices"]
    got = {k: list(v) for k, v in want.items()}
    got["sun_dir"] = [v + 3e-4 for v in got["sun_dir"]]
    with pytest.raises(AssertionError, match="sun_dir"):
        compare(got, want)
    compare({k: [v * (1 + 5e-5) for v in vs] for k, vs in want.items()}, want)  # within rtol
