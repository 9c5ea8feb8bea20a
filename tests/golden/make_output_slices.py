"""Write tests/golden/output_slices.json: slices of the outputs of a fixed input through the random ``tiny`` preset
(seed 1234) and through the shipped weights, in fp32 on 1 thread (tests/test_golden_outputs.py compares them with
rtol = atol = 1e-4).

Rerun after a deliberate change of the numbers (new weights, a changed network or decoder) and say why in the
commit:

    .venv/bin/python tests/golden/make_output_slices.py
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

OUT = Path(__file__).with_name("output_slices.json")
TINY_SEED = 1234
PIXELS = [[100.0, 120.0], [10.0, 200.0], [300.0, 20.0], [160.0, 230.0]]
"""Pixel positions on the 320x240 network grid."""
THREADS = 1


def golden_image() -> torch.Tensor:
    """The fixed input: a (1, 3, 240, 320) sky-over-street photo in [0, 1] from a seeded generator."""
    g = torch.Generator().manual_seed(2024)
    x = torch.rand(1, 3, 240, 320, generator=g) * 0.35
    x[:, :, :90] += torch.tensor([0.35, 0.5, 0.6]).view(1, 3, 1, 1)
    x[:, :, 150:, 40:120] = 0.05
    return x.clamp(0.0, 1.0)


def _r(t: torch.Tensor) -> list:
    return [round(float(v), 7) for v in t.flatten().tolist()]


@torch.no_grad()
def slices(model) -> dict:
    """Fixed slices of the reference path's outputs (fp32, LightingModel.estimate): codes, sun distribution and
    direction, local codes and visibility, features, the sky dome, and the local panoramas' lower half (rows 40-63,
    below the horizon: no sun there)."""
    out = model.estimate(golden_image(), torch.tensor(PIXELS))
    g, loc, dome = out["global"], out["local"], out["dome"]
    p = g.sun_probs[0]
    top = torch.topk(p, 5)
    s = {
        "F_global": _r(out["features"].F_global[0, :4, ::10, ::10]),
        "z_sky": _r(g.z_sky[0]),
        "z_sun": _r(g.z_sun[0, :16]),
        "sun_top5_index": [int(i) for i in top.indices],
        "sun_top5_prob": _r(top.values),
        "no_sun_prob": _r(g.no_sun_prob),
        "sun_dir": _r(g.sun_dir[0]),
        "z_local": _r(loc.z_local[0, :, :16]),
        "sun_visibility": _r(loc.sun_visibility[0]),
        "P_sky": _r(dome.P_sky[0, :, ::8, ::16]),
        "P_local_lower": _r(out["P_local"][0, :, :, 40::6, ::16]),
    }
    if g.sun_irradiance is not None:
        s["sun_irradiance"] = _r(g.sun_irradiance)
    return s


def main() -> int:
    from model.facade import LightingModel

    torch.set_num_threads(THREADS)
    tiny = LightingModel.build("tiny", seed=TINY_SEED)
    shipped = LightingModel.load()
    doc = {"note": "fp32, %d thread; regenerate with tests/golden/make_output_slices.py" % THREADS,
           "torch": torch.__version__, "pixels": PIXELS,
           "tiny": {"seed": TINY_SEED, "slices": slices(tiny)},
           "shipped": {"sha256": shipped.sha256, "slices": slices(shipped)}}
    OUT.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
