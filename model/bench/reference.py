"""The reference path: what the original SOLD-Net code does per request, for the bench's speed-up ratios.

fp32 eager, every head of the estimator on every image (the full M_vis map through the original head, the sky,
sun and position heads, the hourglass), the dome decoded, and the pixels' panoramas rendered **one by one** through
D_sil and R_app (the original's test scripts loop over pixels). No cache, no batching, no polyphase.
"""

from __future__ import annotations

import torch
from torch import Tensor

from model.facade import DomeParts, ImageFeatures, LightingModel

__all__ = ["reference_request"]


@torch.no_grad()
def reference_request(m: LightingModel, image: Tensor, xy_net: Tensor | None = None) -> dict:
    """One request the original way. image: (1, 3, 240, 320); xy_net: (N, 2) or None. Returns the parts."""
    est = m.estimator
    F_global = est.forward_features(image)
    f = ImageFeatures(image=image, F_global=F_global, M_vis=est.visibility(F_global).float(),
                      F_local=est.local_features(F_global))
    g = m.global_lighting(f)
    dome = m.decode_dome(g.z_sky, g.z_sun, g.sun_dir, g.has_sun, g.sun_irradiance)
    out = {"global": g, "dome": dome, "M_vis": f.M_vis}
    if xy_net is not None and xy_net.shape[0]:
        loc = m.local_lighting(f, xy_net)
        pans = []
        for i in range(xy_net.shape[0]):  # one pixel at a time, as the original
            P, _ = m.render_local(loc.z_local[0, i:i + 1], g.z_sky, g.z_sun, g.sun_dir, g.has_sun,
                                  loc.sun_on[0, i:i + 1], dome=DomeParts(dome.P_sky, dome.P_sun, dome.M_sun,
                                                                         dome.P_global))
            pans.append(P)
        out["P_local"] = torch.cat(pans)
    return out
