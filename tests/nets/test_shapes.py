"""Every network: shapes over batch sizes, finite outputs, a gradient for every parameter (STYLE §12),
and the pixel-aligned patch conventions of SPEC §2.4.

The quick tests use the ``tiny`` preset on CPU; other presets are exercised on the meta device.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from model.config import PRESETS, get_config
from model.errors import ShapeError
from model.nets import EstimatorNet, build_info_encoders, build_networks, gather_patches, pixel_cells
from model.nets.estimator_net import EstimatorOutput

CORNERS = [[0.0, 0.0], [319.0, 0.0], [0.0, 239.0], [319.0, 239.0]]


def _inputs(name: str, b: int, device: str = "cpu") -> tuple[tuple[torch.Tensor, ...], dict[str, tuple[int, ...]]]:
    """Random inputs for network ``name`` at batch ``b`` and the expected output shapes."""
    g = torch.Generator().manual_seed(b)

    def r(*shape):
        return torch.rand(*shape, generator=g).to(device) if device != "meta" else torch.empty(*shape, device="meta")

    if name in ("sky_encoder", "sky_info_encoder"):
        return (r(b, 3, 32, 128),), {"out": (b, 16)}
    if name in ("sun_encoder", "sun_info_encoder"):
        return (r(b, 3, 32, 128),), {"out": (b, 45)}
    if name == "local_encoder":
        return (r(b, 3, 64, 128),), {"out": (b, 64)}
    if name == "sky_decoder":
        return (r(b, 16),), {"out": (b, 3, 32, 128)}
    if name == "sun_decoder":
        return (r(b, 45), r(b, 1, 32, 128)), {"out": (b, 3, 32, 128)}
    if name == "silhouette_decoder":
        return (r(b, 64),), {"out": (b, 1, 64, 128)}
    if name == "appearance_renderer":
        return (r(b, 64), r(b, 16), r(b, 45), r(b, 1, 64, 128)), {"out": (b, 3, 64, 128)}
    if name == "estimator":
        xy = torch.tensor([CORNERS + [[160.0, 120.0]]] * b).to(device)
        return (r(b, 3, 240, 320), xy), {
            "M_vis": (b, 1, 240, 320), "z_sky": (b, 16), "z_sun": (b, 45), "sun_logits": (b, 257),
            "z_local": (b, 5, 64),
        }
    raise KeyError(name)


def _outputs(out) -> dict[str, torch.Tensor]:
    return dict(vars(out)) if isinstance(out, EstimatorOutput) else {"out": out}


@pytest.fixture(scope="module")
def tiny_nets():
    torch.manual_seed(0)
    cfg = get_config("tiny")
    return {**build_networks(cfg), **build_info_encoders(cfg)}


NET_NAMES = [
    "sky_encoder", "sun_encoder", "local_encoder", "sky_decoder", "sun_decoder", "silhouette_decoder",
    "appearance_renderer", "estimator", "sky_info_encoder", "sun_info_encoder",
]


class TestNetworks:
    @pytest.mark.parametrize("b", [1, 2])
    @pytest.mark.parametrize("name", NET_NAMES)
    def test_cardinality_and_backward(self, tiny_nets, name, b):
        net = tiny_nets[name]
        args, expected = _inputs(name, b)
        net.zero_grad(set_to_none=True)
        outs = _outputs(net(*args))
        assert {k: tuple(v.shape) for k, v in outs.items()} == expected
        assert all(torch.isfinite(v).all() for v in outs.values())
        g = torch.Generator().manual_seed(1)
        loss = sum((v * torch.randn(v.shape, generator=g)).sum() for v in outs.values())
        loss.backward()
        params = dict(net.named_parameters())
        missing = [n for n, p in params.items() if p.grad is None]
        assert not missing, f"{name}: no gradient for {missing[:5]}"
        assert all(torch.isfinite(p.grad).all() for p in params.values())

    @torch.no_grad()
    def test_probabilities(self, tiny_nets):
        (z,), _ = _inputs("silhouette_decoder", 2)
        M_sil = tiny_nets["silhouette_decoder"](z * 10)
        assert ((M_sil > 0) & (M_sil < 1)).all()
        (image, xy), _ = _inputs("estimator", 1)
        out = tiny_nets["estimator"](image, xy)
        assert ((out.M_vis >= 0) & (out.M_vis <= 1)).all()
        assert not torch.allclose(out.sun_logits.sum(1), torch.ones(1))  # logits, not probabilities

    def test_split_methods_match_forward(self, tiny_nets):
        est: EstimatorNet = tiny_nets["estimator"]
        (image, xy), _ = _inputs("estimator", 1)
        with torch.no_grad():
            out = est(image, xy)
            F_global = est.forward_features(image)
            assert F_global.shape == (1, 64, 30, 40)
            z_sky, z_sun, logits = est.global_codes(F_global)
            F_local = est.local_features(F_global)
            assert F_local.shape == (1, 16, 60, 80)
            torch.testing.assert_close(est.visibility(F_global), out.M_vis)
            torch.testing.assert_close((z_sky, z_sun, logits), (out.z_sky, out.z_sun, out.sun_logits))
            torch.testing.assert_close(est.local_codes(F_local, xy), out.z_local)
            assert est(image).z_local is None

    def test_submodule_names(self, tiny_nets):
        assert [n for n, _ in tiny_nets["estimator"].named_children()] == [
            "backbone", "visibility_head", "sky_code_head", "sun_code_head", "sun_position_head", "local_feature",
            "local_code_head",
        ]

    def test_init(self, tiny_nets):
        # Kaiming (fan_in, gain sqrt 2) with zero biases in E_sky/E_sun/E_local/D_sky/D_sun; defaults elsewhere.
        conv = tiny_nets["sky_encoder"].layers.conv1_1.conv
        fan_in = conv.weight[0].numel()
        assert abs(conv.weight.std().item() / math.sqrt(2 / fan_in) - 1) < 0.1
        for name in ("sky_encoder", "sun_encoder", "local_encoder", "sky_decoder", "sun_decoder"):
            for m in tiny_nets[name].modules():
                if isinstance(m, torch.nn.Conv2d) and m.bias is not None:
                    assert not m.bias.any(), name
        assert tiny_nets["appearance_renderer"].shading.conv5.conv.bias.any()

    def test_exception_shapes(self, tiny_nets):
        with pytest.raises(ShapeError):
            tiny_nets["sky_encoder"](torch.zeros(1, 3, 64, 128))
        with pytest.raises(ShapeError):
            tiny_nets["sun_decoder"](torch.zeros(2, 45), torch.zeros(1, 1, 32, 128))
        with pytest.raises(ShapeError):
            tiny_nets["estimator"].forward_features(torch.zeros(1, 3, 240, 321))
        with pytest.raises(ValueError):
            tiny_nets["appearance_renderer"](torch.zeros(1, 64), torch.zeros(1, 16), torch.zeros(1, 45),
                                             torch.zeros(1, 1, 32, 128))


class TestEveryPreset:
    @pytest.mark.parametrize("preset", list(PRESETS))
    def test_builds_and_forwards_on_meta(self, preset):
        cfg = get_config(preset)
        nets = {**build_networks(cfg, device="meta"), **build_info_encoders(cfg, device="meta")}
        for name, net in nets.items():
            args, expected = _inputs(name, 2, device="meta")
            outs = _outputs(net(*args))
            assert {k: tuple(v.shape) for k, v in outs.items()} == expected, (preset, name)

    def test_more_res_build(self):
        cfg = get_config("small", estimator={"n_res_backbone": 2, "n_res_vis": 2, "hourglass_stacks": 3})
        net = EstimatorNet(cfg.estimator, device="meta")
        (image, xy), expected = _inputs("estimator", 1, device="meta")
        assert tuple(net(image, xy).z_local.shape) == expected["z_local"]


class TestSunHeads:
    def test_compact_head_builds_with_the_same_output_and_other_parts(self):
        paper = EstimatorNet(get_config("small").estimator, device="meta")
        compact = EstimatorNet(get_config("small", estimator={"sun_head": "compact"}).estimator, device="meta")
        assert type(compact.sun_position_head).__name__ == "CompactSunPositionHead"
        F_global = torch.empty(2, compact.backbone.out_channels, 30, 40, device="meta")
        assert tuple(compact.sun_position_head(F_global).shape) == (2, 257)
        # the rest of the estimator is unchanged
        other = {k for k in paper.state_dict() if not k.startswith("sun_position_head.")}
        assert other == {k for k in compact.state_dict() if not k.startswith("sun_position_head.")}

    def test_unknown_head_is_refused(self):
        with pytest.raises(ValueError, match="sun_head"):
            get_config("small", estimator={"sun_head": "huge"})


def _reference_patches(F_local: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Per-pixel loop, written independently from SPEC §2.4: the slow reference."""
    B, C, H, W = F_local.shape
    out = torch.empty(B, xy.shape[1], C * 9)
    for b in range(B):
        for n in range(xy.shape[1]):
            x, y = xy[b, n].tolist()
            col = min(max(math.floor((x + 0.5) / 4), 0), W - 1)
            row = min(max(math.floor((y + 0.5) / 4), 0), H - 1)
            c0 = min(max(col - 1, 0), W - 3)
            r0 = min(max(row - 1, 0), H - 3)
            out[b, n] = F_local[b, :, r0:r0 + 3, c0:c0 + 3].reshape(-1)
    return out


class TestPixelCells:
    def test_convention_corners_and_edges(self):
        xy = torch.tensor(CORNERS + [[-0.5, -0.5], [319.5, 239.5], [3.0, 3.0], [3.5, 3.49], [4.0, 4.0]])
        assert pixel_cells(xy).tolist() == [[0, 0], [79, 0], [0, 59], [79, 59], [0, 0], [79, 59], [0, 0], [1, 0],
                                            [1, 1]]

    def test_out_of_range_is_clamped(self):
        xy = torch.tensor([[-1e9, 1e9], [float("nan"), 5.0]])
        cells = pixel_cells(xy)
        assert ((cells >= 0) & (cells <= torch.tensor([79, 59]))).all()


class TestGatherPatches:
    def test_matches_per_pixel_loop(self):
        g = torch.Generator().manual_seed(0)
        F_local = torch.randn(2, 5, 60, 80, generator=g)
        xy = torch.rand(2, 40, 2, generator=g) * torch.tensor([320.0, 240.0]) - 0.5
        xy[:, :8] = torch.tensor(CORNERS + [[-0.5, -0.5], [319.5, 239.5], [1.0, 5.0], [318.0, 6.0]])
        assert torch.equal(gather_patches(F_local, xy), _reference_patches(F_local, xy))

    def test_convention_channel_major(self):
        F_local = torch.arange(2 * 60 * 80, dtype=torch.float32).view(1, 2, 60, 80)
        p = gather_patches(F_local, torch.tensor([[[160.0, 120.0]]]))[0, 0]  # cell (40, 30)
        rows, cols = torch.meshgrid(torch.arange(29, 32), torch.arange(39, 42), indexing="ij")
        expected = torch.cat([(c * 4800 + rows * 80 + cols).flatten() for c in range(2)]).float()
        assert torch.equal(p, expected)

    def test_convention_border_shifts_inward(self):
        F_local = torch.randn(1, 3, 60, 80)
        p = gather_patches(F_local, torch.tensor([CORNERS]))[0].view(4, 3, 3, 3)
        assert torch.equal(p[0], F_local[0, :, 0:3, 0:3])
        assert torch.equal(p[1], F_local[0, :, 0:3, 77:80])
        assert torch.equal(p[2], F_local[0, :, 57:60, 0:3])
        assert torch.equal(p[3], F_local[0, :, 57:60, 77:80])

    def test_one_vectorized_op_for_all_pixels(self):
        class RecordOps(TorchDispatchMode):
            def __init__(self):
                super().__init__()
                self.ops = []

            def __torch_dispatch__(self, func, types, args=(), kwargs=None):
                self.ops.append(func.__name__)
                return func(*args, **(kwargs or {}))

        F_local = torch.randn(2, 4, 60, 80)
        recorded = []
        for n in (8, 64):
            xy = torch.rand(2, n, 2) * 200
            with RecordOps() as rec:
                gather_patches(F_local, xy)
            recorded.append(rec.ops)
        assert recorded[0] == recorded[1]  # the same ops whatever the number of pixels: no loop over pixels
        assert sum(op.startswith("gather") for op in recorded[0]) == 1

    def test_zero_pixels(self):
        assert gather_patches(torch.randn(2, 4, 60, 80), torch.zeros(2, 0, 2)).shape == (2, 0, 36)

    def test_exception(self):
        with pytest.raises(ShapeError):
            gather_patches(torch.randn(1, 4, 30, 40), torch.zeros(1, 1, 2))
        with pytest.raises(ShapeError):
            gather_patches(torch.randn(2, 4, 60, 80), torch.zeros(1, 1, 2))


@pytest.fixture(scope="module")
def nets():
    torch.manual_seed(0)
    return {"centred": EstimatorNet(get_config("tiny").estimator).eval()}


class TestLocalCodes:
    def _codes_after_bump(self, net, row, col):
        F_local = torch.randn(1, 16, 60, 80, generator=torch.Generator().manual_seed(0))
        xy = torch.tensor([[[160.0, 120.0]]])  # cell (column 40, row 30)
        with torch.no_grad():
            before = net.local_codes(F_local, xy)
            F_local[0, :, row, col] += 5.0
            return before, net.local_codes(F_local, xy)

    def test_corners(self, nets):
        F_local = torch.randn(2, 16, 60, 80)
        with torch.no_grad():
            z = nets["centred"].local_codes(F_local, torch.tensor([CORNERS, CORNERS[::-1]]))
        assert z.shape == (2, 4, 64) and torch.isfinite(z).all()

    def test_convention_centred_window(self, nets):
        before, after = self._codes_after_bump(nets["centred"], 30, 40)  # the pixel's own cell
        assert not torch.allclose(before, after)
        before, after = self._codes_after_bump(nets["centred"], 28, 40)  # two cells above
        assert torch.equal(before, after)
        before, after = self._codes_after_bump(nets["centred"], 31, 41)  # diagonal neighbour below
        assert not torch.allclose(before, after)

    def test_last_layer_has_no_activation(self, nets):
        assert isinstance(nets["centred"].local_code_head.layers[-1], torch.nn.Linear)
        z = nets["centred"].local_code_head(torch.randn(256, 16 * 9) * 10)
        assert (z < -1).any()  # a trailing LeakyReLU(0.1) would squash negatives


@pytest.mark.slow
class TestPaperRealWeights:
    def test_forward_paper(self):
        torch.manual_seed(0)
        nets = build_networks(get_config("paper"))
        with torch.no_grad():
            for name, net in nets.items():
                args, expected = _inputs(name, 1)
                outs = _outputs(net.eval()(*args))
                assert {k: tuple(v.shape) for k, v in outs.items()} == expected, name
                assert all(torch.isfinite(v).all() for v in outs.values()), name
