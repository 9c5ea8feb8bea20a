"""BatchNorm folded into the preceding convolution (``model.nets.fold``) and the facade's folded backbone."""

from __future__ import annotations

from collections import OrderedDict

import pytest
import torch
from torch import nn

from model.facade import LightingModel
from model.nets.effnet import Conv2dSame
from model.nets.fold import count_batchnorm, fold_batchnorm


def _randomise_bn(module: nn.Module, seed: int = 0) -> nn.Module:
    """Running statistics and affine parameters far from the identity, as after training."""
    g = torch.Generator().manual_seed(seed)
    for m in module.modules():
        if isinstance(m, nn.BatchNorm2d):
            with torch.no_grad():
                m.running_mean.copy_(torch.randn(m.num_features, generator=g))
                m.running_var.copy_(torch.rand(m.num_features, generator=g) * 3 + 0.05)
                if m.affine:
                    m.weight.copy_(torch.randn(m.num_features, generator=g))
                    m.bias.copy_(torch.randn(m.num_features, generator=g))
    return module.eval()


def _net(affine: bool = True, bias: bool = False) -> nn.Module:
    torch.manual_seed(0)
    return _randomise_bn(nn.Sequential(OrderedDict([
        ("stem", nn.Sequential(OrderedDict([("conv", Conv2dSame(3, 8, 3, 2)),
                                            ("bn", nn.BatchNorm2d(8, affine=affine)), ("act", nn.ReLU6())]))),
        ("dw", nn.Sequential(nn.Conv2d(8, 8, 3, padding=1, groups=8, bias=bias), nn.BatchNorm2d(8, affine=affine))),
        ("inorm", nn.Sequential(nn.Conv2d(8, 4, 1), nn.InstanceNorm2d(4, affine=True))),
        ("bn_first", nn.Sequential(nn.BatchNorm2d(4), nn.Conv2d(4, 4, 1))),
    ])))


@pytest.mark.parametrize("affine,bias", [(True, False), (True, True), (False, False)])
def test_folded_net_computes_the_same_function(affine, bias):
    net = _net(affine, bias)
    x = torch.randn(2, 3, 17, 23)
    with torch.no_grad():
        want = net(x)
        got = fold_batchnorm(net)(x)
    assert torch.allclose(got, want, rtol=1e-4, atol=1e-5), (got - want).abs().max()


def test_only_conv_bn_pairs_fold_and_the_original_is_untouched():
    net = _net()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    f = fold_batchnorm(net)
    assert count_batchnorm(net) == 3 and count_batchnorm(f) == 1  # the BN before a conv stays
    assert isinstance(f.stem.conv, Conv2dSame)  # its "same" padding kept
    assert isinstance(f.stem.bn, nn.Identity) and isinstance(f.inorm[1], nn.InstanceNorm2d)
    assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())
    assert not any(p.requires_grad for p in f.parameters())


def test_training_mode_bn_is_folded_with_its_running_statistics():
    net = _net().train()  # a module left in training mode: the fold is for inference, on running statistics
    x = torch.randn(2, 3, 16, 16)
    f = fold_batchnorm(net)
    with torch.no_grad():
        assert torch.allclose(f(x), net.eval()(x), rtol=1e-4, atol=1e-5)


@pytest.fixture(scope="module")
def effnet_model():
    m = LightingModel.build("tiny", estimator={"backbone": "effnet_lite0"})
    _randomise_bn(m.estimator.backbone, seed=1)
    return m


def test_inference_backbone_matches_and_is_rebuilt_when_weights_change(effnet_model):
    m = effnet_model
    bb = m.estimator.backbone
    fb = m.inference_backbone()
    assert count_batchnorm(bb) > 40 and count_batchnorm(fb) == 0
    assert m.inference_backbone() is fb  # cached while the weights stay
    x = torch.rand(1, 3, 240, 320)
    with torch.no_grad():
        assert torch.allclose(fb(x), bb(x), rtol=1e-3, atol=1e-4)
        bn = next(mod for mod in bb.modules() if isinstance(mod, nn.BatchNorm2d))
        bn.running_mean += 0.5  # an in-place change (optimiser step, running statistics, a load)
    fb2 = m.inference_backbone()
    assert fb2 is not fb
    with torch.no_grad():
        assert torch.allclose(fb2(x), bb(x), rtol=1e-3, atol=1e-4)
    sd = {k: v.clone() for k, v in m.estimator.state_dict().items()}
    m.load_state_dicts({"backbone": {k[len("backbone."):]: v for k, v in sd.items() if k.startswith("backbone.")}})
    assert m.inference_backbone() is not fb2


def test_inference_cache_is_not_part_of_the_state_dict(effnet_model):
    m = effnet_model
    m.inference_backbone()
    assert not any("_inference" in k or "fold" in k for k in m.state_dict())


def test_mode_features_use_the_folded_backbone(effnet_model):
    m = effnet_model
    r = m.with_mode("balanced")
    img = torch.rand(1, 3, 240, 320)
    with torch.no_grad():
        want = m.estimator.forward_features(img)
    got = r.encode(img).F_global
    assert torch.allclose(got, want, rtol=1e-3, atol=1e-4), (got - want).abs().max()
    assert m.inference_backbone() is m._inference_cache["backbone"][-1]
