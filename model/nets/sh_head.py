"""The ``Ours_SH`` head (supplement §7.5): the estimator's pixel-aligned local features → order-5 SH per pixel.

The paper's SH baseline keeps the estimator and predicts spherical-harmonic coefficients of the local lighting
instead of ``z_local``. Here it is an **add-on** beside the shipped networks: a small MLP on the same 3×3 F_local
patch that feeds the local-code MLP (:func:`~model.nets.estimator_net.gather_patches`), trained alone on frozen
features (``model/train/sh_head.py``) and stored in its own file, so the cheapest quality mode can skip the
50-GFLOP renderer.

Domain (chosen so that an L2 loss is meaningful): the coefficients describe the local panorama in the **log space**
``T = tonemap(min(clip_local(P, M_sil, LOCAL_CLIP), SKY_CLIP))`` of SPEC §2.5 — local content clipped as the
stage-2/3 targets are, and the sun clipped away like the stage-1 sky (linear HDR SH would be dominated by the
sun's one pixel, ~10⁴ against ~1, which order 5 cannot represent anyway). A panorama is reconstructed as
``inverse_tonemap(clamp(Σ c_k Y_k, 0, tonemap(SKY_CLIP)))`` and takes R_app's place in the renderer's composition
``pad(P_global)(1 − M_sil) + P_SH M_sil`` (D_sil and the decoded dome supply the visible sky and the sun:
:func:`model.modes.sh_panoramas`). Basis and ordering: :mod:`model.lighting.sh_order`.
"""

from __future__ import annotations

import itertools

from torch import Tensor, nn

from model.config import LOCAL_CLIP, SKY_CLIP
from model.lighting.sh_order import sh_count

__all__ = ["SH_ORDER", "LOCAL_CLIP", "SKY_CLIP", "SHHead"]

SH_ORDER = 5
"""Order of the predicted SH (36 coefficients per colour channel), as the paper's Ours_SH."""


class SHHead(nn.Module):
    """Ours_SH: F_local patch features (*, 9·C') → order-``order`` SH coefficients (*, (order+1)², 3), log space.

    ``hidden`` widths, LeakyReLU(0.1) between layers, no output activation (log-space coefficients are signed).
    """

    def __init__(self, in_features: int, hidden: tuple[int, ...] = (256, 256), order: int = SH_ORDER,
                 device=None, dtype=None) -> None:
        super().__init__()
        dd = {"device": device, "dtype": dtype}
        self.in_features = int(in_features)
        self.hidden = tuple(int(h) for h in hidden)
        self.order = int(order)
        self.n_coeffs = sh_count(self.order)
        dims = [self.in_features, *self.hidden]
        layers: list[nn.Module] = []
        for a, b in itertools.pairwise(dims):
            layers += [nn.Linear(a, b, **dd), nn.LeakyReLU(0.1, inplace=True)]
        layers.append(nn.Linear(dims[-1], self.n_coeffs * 3, **dd))
        self.layers = nn.Sequential(*layers)

    @property
    def config(self) -> dict:
        """Plain-type constructor arguments (stored in the add-on file)."""
        return {"in_features": self.in_features, "hidden": list(self.hidden), "order": self.order}

    def forward(self, patches: Tensor) -> Tensor:
        out = self.layers(patches)
        return out.view(*patches.shape[:-1], self.n_coeffs, 3)
