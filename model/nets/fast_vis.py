"""Faster evaluations of a trained M_vis head (:class:`~model.nets.estimator_net.VisibilityHead`), same weights.

The head is R×n at 30×40, then three [nearest ×2 → Conv5×5 → IN → ReLU] stages and a Conv7×7 to one channel.
Two re-arrangements, both built from the head's own weights at run time (nothing is trained or stored):

- :meth:`FastVisibility.full` — the whole 240×320 map, **exact** (float rounding only). A nearest ×2 up-sampling
  followed by a 5×5 convolution equals four 3×3 convolutions on the low-resolution input, one per output phase
  (polyphase form), stacked as one 3×3 convolution with 4·C_out outputs and a pixel shuffle: 9/25 of the
  multiply-adds. The last 7×7 convolution to a single channel (slow in oneDNN for wide inputs: ~5 GFLOP/s at
  paper width) is a 1×1 convolution to 49 channels followed by 49 shifted adds where that is faster (≥ 32 inputs).
- :meth:`FastVisibility.at_pixels` — only the 7×7 patches of M_vis around given pixels. InstanceNorm makes the
  head non-local (each IN uses its whole map's mean and variance), so a window alone cannot be exact: the R×n
  block runs on the full 30×40 map (exact), the three up-sampling stages take their IN statistics from
  :meth:`FastVisibility.phase_stats` (nearly exact, ~3/4 of the map's cost) or :meth:`FastVisibility.proxy_stats`
  (approximate, ~1/4), and only a window around each pixel is computed at full resolution. The window is sized
  by the receptive field: 7×7 cells of F_global around the pixel's cell; each stage's outer ring (wrong because of
  the window's zero padding) is cut off before the next one, and positions outside the image are zeroed as the full
  map's zero padding would. With the exact statistics (``stats=`` from :meth:`full_stats`) the patch equals the full map
  within float rounding — the test of the windowing.

Shape:
    F_global (B, C, 30, 40) -> M_vis (B, 1, 240, 320); at_pixels: xy_net (B, N, 2) -> (B, N, 7, 7).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.config import F_GLOBAL_W, IMAGE_H, IMAGE_W
from model.errors import check_shape

__all__ = ["FastVisibility", "polyphase_up_weights", "PATCH", "WINDOW_CELLS"]

PATCH = 7
"""Side of the M_vis patch returned per pixel (the facade's lit / shadowed rule reads a 7×7 patch)."""
WINDOW_CELLS = 7
"""Side, in F_global cells, of the window computed per pixel (receptive field of a 7×7 patch: see module doc)."""
_HALF_CELLS = WINDOW_CELLS // 2
_STRIDE = IMAGE_W // F_GLOBAL_W  # 8 image pixels per F_global cell


def polyphase_up_weights(w: Tensor, b: Tensor | None) -> tuple[Tensor, Tensor | None]:
    """Weights of ``Conv5×5(pad 2) ∘ nearest×2`` as one low-resolution ``Conv3×3(pad 1)`` with 4·C_out outputs.

    Output channel ``4c + 2a + b`` is phase (a, b) of channel c, so ``pixel_shuffle(conv, 2)`` restores the
    high-resolution map. Tap d ∈ −2..2 of output row 2i + a reads up-sampled row 2i + a + d, i.e. input row
    i + ⌊(a + d)/2⌋ ∈ {i − 1, i, i + 1}; zero padding maps to zero padding.

    Args:
        w: (C_out, C_in, 5, 5).  b: (C_out,) or None.
    Returns:
        (4·C_out, C_in, 3, 3) weights and (4·C_out,) bias (or None).
    """
    check_shape(w, ["O", "I", 5, 5], "up-conv weight")
    O, I = w.shape[:2]
    out = w.new_zeros(O, 2, 2, I, 3, 3)
    for a in range(2):
        for c in range(2):
            for dy in range(-2, 3):
                for dx in range(-2, 3):
                    out[:, a, c, :, (a + dy) // 2 + 1, (c + dx) // 2 + 1] += w[:, :, dy + 2, dx + 2]
    return out.reshape(4 * O, I, 3, 3), (None if b is None else b.repeat_interleave(4))


def _single_out_conv(x: Tensor, w1: Tensor, b: Tensor | None, k: int) -> Tensor:
    """Conv k×k (pad k//2) to ONE channel as a 1×1 conv to k² channels plus k² shifted adds (exact)."""
    H, W = x.shape[-2:]
    y = F.pad(F.conv2d(x, w1).float(), (k // 2,) * 4)  # (B, k², H + k - 1, W + k - 1), summed in fp32
    out = y[:, 0:1, 0:H, 0:W].clone()
    for t in range(1, k * k):
        ky, kx = divmod(t, k)
        out += y[:, t:t + 1, ky:ky + H, kx:kx + W]
    return out if b is None else out + b.view(1, -1, 1, 1)


def _in_stats(y: Tensor, eps: float) -> tuple[Tensor, Tensor]:
    """InstanceNorm's per-channel mean and 1/std (biased variance, as nn.InstanceNorm2d), in float32."""
    var, mean = torch.var_mean(y.float(), dim=(2, 3), keepdim=True, unbiased=False)
    return mean, torch.rsqrt(var + eps)


class FastVisibility(nn.Module):
    """Polyphase / windowed evaluation of a trained ``VisibilityHead`` (see the module docstring)."""

    def __init__(self, head: nn.Module, stats_pool: int = 2) -> None:
        super().__init__()
        L = head.layers
        self.res = L.res
        self.stats_pool = int(stats_pool)
        self.eps = []
        for i, up in enumerate((L.up1, L.up2, L.up3), start=1):
            conv = up.conv.conv
            if conv.kernel_size != (5, 5) or not isinstance(up.conv.norm, nn.InstanceNorm2d):
                raise ValueError("FastVisibility expects [nearest x2, Conv5x5, InstanceNorm, ReLU] up-sampling stages")
            w, b = polyphase_up_weights(conv.weight.detach(), None if conv.bias is None else conv.bias.detach())
            self.register_buffer(f"w{i}", w, persistent=False)
            self.register_buffer(f"b{i}", b, persistent=False)
            self.eps.append(up.conv.norm.eps)
        out = L.out.conv
        k = out.kernel_size[0]
        if out.out_channels != 1 or out.kernel_size != (k, k) or k % 2 == 0:
            raise ValueError("FastVisibility expects a single-channel odd-kernel output convolution")
        self.k = k
        # oneDNN is fast on a thin single-output conv (16 input channels, the small preset) but ~5 GFLOP/s on a wide
        # one (64 at paper width: 89 ms of 0.5 GFLOP); there the 1x1-conv-plus-shifts form is ~3x faster.
        self.out_direct = out.in_channels < 32
        self.register_buffer("w_out_direct", out.weight.detach().clone(), persistent=False)
        self.register_buffer("w_out", out.weight.detach().permute(2, 3, 0, 1).reshape(k * k, -1, 1, 1).contiguous(),
                             persistent=False)
        self.register_buffer("b_out", None if out.bias is None else out.bias.detach().clone(), persistent=False)

    def _up(self, i: int, x: Tensor) -> Tensor:
        """Stage i's convolution at high resolution, before IN (polyphase, pad 1 at the low resolution)."""
        return F.pixel_shuffle(F.conv2d(x, getattr(self, f"w{i}"), getattr(self, f"b{i}"), padding=1), 2)

    # ------------------------------------------------------------------ full map (exact)
    def full(self, F_global: Tensor) -> Tensor:
        """M_vis (B, 1, 240, 320), equal to ``head(F_global)`` within float rounding."""
        x = self.res(F_global)
        for i in range(3):
            y = self._up(i + 1, x)
            m, r = _in_stats(y, self.eps[i])
            x = torch.relu((y - m.to(y.dtype)) * r.to(y.dtype))
        if self.out_direct:
            logit = F.conv2d(x, self.w_out_direct.to(x.dtype), self.b_out, padding=self.k // 2)
        else:
            logit = _single_out_conv(x, self.w_out.to(x.dtype), self.b_out, self.k)
        return torch.sigmoid(logit.float())

    def full_stats(self, F_global: Tensor) -> list[tuple[Tensor, Tensor]]:
        """The exact IN statistics (mean, 1/std) of the three up-sampling stages (for tests of the windowing)."""
        x, stats = self.res(F_global), []
        for i in range(3):
            y = self._up(i + 1, x)
            m, r = _in_stats(y, self.eps[i])
            stats.append((m, r))
            x = torch.relu((y - m) * r)
        return stats

    def proxy_stats(self, R: Tensor) -> list[tuple[Tensor, Tensor]]:
        """Cheap approximate IN statistics: the up-sampling stages run on R sub-sampled by ``stats_pool``
        (every ``stats_pool``-th cell; measured slightly closer than average pooling), about 1/4 of their cost."""
        x = R[:, :, ::self.stats_pool, ::self.stats_pool] if self.stats_pool > 1 else R
        stats = []
        for i in range(3):
            y = self._up(i + 1, x)
            m, r = _in_stats(y, self.eps[i])
            stats.append((m, r))
            x = torch.relu((y - m) * r)
        return stats

    def phase_stats(self, R: Tensor) -> list[tuple[Tensor, Tensor]]:
        """Nearly exact IN statistics: stages 1 and 2 on the full map (exact), stage 3's from one of its four
        output phases (the even rows and columns), a quarter of its cost. Measured on the shipped model: patch
        values within 2e-3 of the full map, lit / shadowed / uncertain verdicts equal for 99.8 % of pixels."""
        x, stats = R, []
        for i in range(2):
            y = self._up(i + 1, x)
            m, r = _in_stats(y, self.eps[i])
            stats.append((m, r))
            x = torch.relu((y - m) * r)
        w, b = self.w3.view(-1, 4, *self.w3.shape[1:])[:, 0], None if self.b3 is None else self.b3.view(-1, 4)[:, 0]
        stats.append(_in_stats(F.conv2d(x, w, b, padding=1), self.eps[2]))
        return stats

    # ------------------------------------------------------------------ patches at pixels (approximate)
    def at_pixels(self, F_global: Tensor, xy_net: Tensor, stats: list[tuple[Tensor, Tensor]] | None = None,
                  R: Tensor | None = None) -> Tensor:
        """M_vis patches (B, N, 7, 7) centred on the pixels (shifted inward at the image borders).

        Args:
            F_global: (B, C, 30, 40).  xy_net: (B, N, 2), x right, y down on the 320×240 grid (SPEC §2.4).
            stats: IN statistics per up-sampling stage; None = :meth:`proxy_stats` (approximate).
            R: the R×n output if already computed.
        """
        B, N = xy_net.shape[:2]
        check_shape(xy_net, [F_global.shape[0], "N", 2], "xy_net")
        if R is None:
            R = self.res(F_global)
        if stats is None:
            stats = self.proxy_stats(R)
        if N == 0:
            return R.new_zeros(B, 0, PATCH, PATCH)
        half = PATCH // 2
        cx = torch.round(xy_net[..., 0]).long().clamp(half, IMAGE_W - 1 - half)  # patch centre, as the facade's
        cy = torch.round(xy_net[..., 1]).long().clamp(half, IMAGE_H - 1 - half)
        sx, sy = cx // _STRIDE, cy // _STRIDE  # F_global cell of the centre
        h = _HALF_CELLS
        Rp = F.pad(R, (h, h, h, h))
        bidx = torch.arange(B, device=R.device).repeat_interleave(N)
        sxf, syf = sx.reshape(-1), sy.reshape(-1)
        off = torch.arange(WINDOW_CELLS, device=R.device)
        rows = (syf[:, None] + off)[:, :, None]  # padded coords: cell s - h + t  ->  s + t
        cols = (sxf[:, None] + off)[:, None, :]
        x = Rp[bidx[:, None, None], :, rows, cols].permute(0, 3, 1, 2)  # (B·N, C, 7, 7)
        # origin (top-left) of the current window in the current level's full-resolution coordinates
        oy, ox = (syf - h), (sxf - h)
        size = (IMAGE_H // _STRIDE, IMAGE_W // _STRIDE)
        for i in range(3):
            y = self._up(i + 1, x)  # window 2n, outer ring of 2 wrong (zero padding inside the image)
            y = y[:, :, 2:-2, 2:-2]
            oy, ox = 2 * oy + 2, 2 * ox + 2
            size = (size[0] * 2, size[1] * 2)
            m, r = stats[i]
            y = torch.relu((y - m[bidx]) * r[bidx])
            x = y * self._inside(oy, ox, y.shape[-2:], size, y.dtype)
        # x: up3 output window (B·N, C, n, n) at 240×320, origin (oy, ox); out conv without padding there
        k = self.k
        n = x.shape[-1] - (k - 1)
        if self.out_direct:
            logit = F.conv2d(x, self.w_out_direct.to(x.dtype), self.b_out).float()  # valid: (B·N, 1, n, n)
        else:
            z = F.conv2d(x, self.w_out.to(x.dtype)).float()  # (B·N, k², n + k - 1, ...), summed in fp32
            logit = z[:, 0:1, 0:n, 0:n].clone()
            for t in range(1, k * k):
                ky, kx = divmod(t, k)
                logit += z[:, t:t + 1, ky:ky + n, kx:kx + n]
            if self.b_out is not None:
                logit = logit + self.b_out.view(1, -1, 1, 1)
        oy, ox = oy + k // 2, ox + k // 2  # origin of the logit window
        py = (cy.reshape(-1) - half - oy)
        px = (cx.reshape(-1) - half - ox)
        if int(py.min()) < 0 or int(px.min()) < 0 or int((py + PATCH).max()) > n or int((px + PATCH).max()) > n:
            raise AssertionError("visibility window too small for the patch (a bug)")
        offp = torch.arange(PATCH, device=R.device)
        pr = (py[:, None] + offp)[:, :, None]
        pc = (px[:, None] + offp)[:, None, :]
        ii = torch.arange(B * N, device=R.device)[:, None, None]
        patch = torch.sigmoid(logit[:, 0][ii, pr, pc])
        return patch.view(B, N, PATCH, PATCH)

    @staticmethod
    def _inside(oy: Tensor, ox: Tensor, hw, size, dtype) -> Tensor:
        """(B·N, 1, h, w) mask: 1 where the window position lies inside the level's full map."""
        h, w = hw
        r = oy[:, None] + torch.arange(h, device=oy.device)
        c = ox[:, None] + torch.arange(w, device=ox.device)
        mr = ((r >= 0) & (r < size[0])).to(dtype)
        mc = ((c >= 0) & (c < size[1])).to(dtype)
        return (mr[:, :, None] * mc[:, None, :])[:, None]
