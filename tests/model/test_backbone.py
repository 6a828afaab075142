"""model.backbone: FPN level shapes, torchvision-compatible parameter names, ImageNet weight loading."""

from __future__ import annotations

import pytest
import torch

from model.backbone import BackboneWeightsError, ResNet, ResNetFPN, load_backbone_weights


@pytest.mark.parametrize("norm", ["gn", "frozen_bn", "bn"])
def test_fpn_levels_p2_to_p6(norm):
    net = ResNetFPN(18, 0.25, norm, 16).eval()
    feats = net(torch.randn(2, 3, 64, 96))
    assert [tuple(f.shape) for f in feats] == [(2, 16, 16, 24), (2, 16, 8, 12), (2, 16, 4, 6), (2, 16, 2, 3),
                                               (2, 16, 1, 2)]
    assert all(f.dtype == torch.float32 for f in feats)


def test_parameter_names_and_shapes_follow_torchvision():
    # shapes of torchvision's resnet18 / resnet50 state_dict entries
    r18 = ResNet(18, 1.0, "frozen_bn").state_dict()
    assert tuple(r18["conv1.weight"].shape) == (64, 3, 7, 7)
    assert tuple(r18["bn1.running_var"].shape) == (64,)
    assert tuple(r18["layer2.0.downsample.0.weight"].shape) == (128, 64, 1, 1)
    assert tuple(r18["layer2.0.downsample.1.weight"].shape) == (128,)
    assert tuple(r18["layer4.1.conv2.weight"].shape) == (512, 512, 3, 3)
    r50 = ResNet(50, 1.0, "frozen_bn").state_dict()
    assert tuple(r50["layer1.0.conv3.weight"].shape) == (256, 64, 1, 1)
    assert tuple(r50["layer3.5.conv2.weight"].shape) == (256, 256, 3, 3)
    assert tuple(r50["layer4.2.conv3.weight"].shape) == (2048, 512, 1, 1)
    assert len(ResNet(101, 1.0, "frozen_bn").layer3) == 23


def _imagenet_file(tmp_path, depth=18):
    torch.manual_seed(1)
    state = {k: torch.randn_like(v) if v.is_floating_point() else v
             for k, v in ResNet(depth, 1.0, "frozen_bn").state_dict().items()}
    state["fc.weight"] = torch.randn(1000, 512)
    state["fc.bias"] = torch.randn(1000)
    state["bn1.num_batches_tracked"] = torch.tensor(0)
    path = tmp_path / "resnet.pth"
    torch.save(state, path)
    return path, state


def test_load_imagenet_weights_maps_every_tensor(tmp_path):
    path, state = _imagenet_file(tmp_path)
    net = ResNetFPN(18, 1.0, "frozen_bn", 32)
    n = load_backbone_weights(net, path)
    own = net.body.state_dict()
    assert n == len(own)
    for k, v in own.items():
        torch.testing.assert_close(v, state[k])
    # GroupNorm keeps the affine parameters and drops the BN statistics
    gn = ResNetFPN(18, 1.0, "gn", 32)
    load_backbone_weights(gn, path)
    torch.testing.assert_close(gn.body.bn1.weight.detach(), state["bn1.weight"])


def test_mismatched_weights_are_an_error(tmp_path):
    path, state = _imagenet_file(tmp_path)
    with pytest.raises(BackboneWeightsError, match="shape"):
        load_backbone_weights(ResNetFPN(18, 0.5, "frozen_bn", 32), path)
    with pytest.raises(BackboneWeightsError, match="layer1.0.conv1.weight has shape"):
        load_backbone_weights(ResNetFPN(50, 1.0, "frozen_bn", 32), path)
    with pytest.raises(BackboneWeightsError, match="missing"):
        load_backbone_weights(ResNetFPN(34, 1.0, "frozen_bn", 32), path)
    torch.save({**state, "layer5.0.conv1.weight": torch.zeros(1)}, path)
    with pytest.raises(BackboneWeightsError, match="unexpected"):
        load_backbone_weights(ResNetFPN(18, 1.0, "frozen_bn", 32), path)
    del state["layer1.0.conv1.weight"]
    torch.save(state, path)
    with pytest.raises(BackboneWeightsError, match="missing"):
        load_backbone_weights(ResNetFPN(18, 1.0, "frozen_bn", 32), path)
    with pytest.raises(BackboneWeightsError, match="no such file"):
        load_backbone_weights(ResNetFPN(18, 1.0, "frozen_bn", 32), tmp_path / "nope.pth")
