"""ResNet (18/34/50/101, with a width multiplier) + FPN P2-P6, one set of weights for both images.

Parameter names of the ResNet follow torchvision's ``resnet*`` state_dict (``conv1``, ``bn1``,
``layer1.0.conv1`` ...), so :func:`load_backbone_weights` maps an ImageNet file by a prefix.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

_BLOCKS = {18: ("basic", (2, 2, 2, 2)), 34: ("basic", (3, 4, 6, 3)),
           50: ("bottleneck", (3, 4, 6, 3)), 101: ("bottleneck", (3, 4, 23, 3))}


class FrozenBatchNorm2d(nn.Module):
    """BatchNorm with fixed statistics and affine parameters (buffers, not parameters), as for
    detection fine-tuning from ImageNet weights with 1-2 images per batch."""

    def __init__(self, num_features: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.register_buffer("weight", torch.ones(num_features))
        self.register_buffer("bias", torch.zeros(num_features))
        self.register_buffer("running_mean", torch.zeros(num_features))
        self.register_buffer("running_var", torch.ones(num_features))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        state_dict.pop(prefix + "num_batches_tracked", None)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, x: Tensor) -> Tensor:
        scale = self.weight * (self.running_var + self.eps).rsqrt()
        shift = self.bias - self.running_mean * scale
        return x * scale.reshape(1, -1, 1, 1) + shift.reshape(1, -1, 1, 1)


class ChannelAffine(nn.Module):
    """A trained per-channel scale and shift, no statistics: a GroupNorm frozen into what it does to
    typical inputs (:mod:`model.freeze_norm`). The output no longer depends on the image size or
    its padding, and the exported graph folds it into the convolution before it."""

    def __init__(self, num_features: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(num_features))
        self.bias = nn.Parameter(torch.zeros(num_features))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.weight.reshape(1, -1, 1, 1) + self.bias.reshape(1, -1, 1, 1)


def make_norm(kind: str, channels: int) -> nn.Module:
    """``frozen_bn`` | ``bn`` | ``gn`` (groups of about 8 channels, at most 32 groups) | ``affine``."""
    if kind == "frozen_bn":
        return FrozenBatchNorm2d(channels)
    if kind == "affine":
        return ChannelAffine(channels)
    if kind == "bn":
        return nn.BatchNorm2d(channels)
    if kind == "gn":
        return nn.GroupNorm(max(1, min(32, channels // 8)), channels)
    raise ValueError(f"unknown norm {kind!r}")


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int, norm: str) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = make_norm(norm, planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = make_norm(norm, planes)
        self.downsample = None
        if stride != 1 or inplanes != planes:
            self.downsample = nn.Sequential(nn.Conv2d(inplanes, planes, 1, stride, bias=False),
                                            make_norm(norm, planes))

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return F.relu(out + identity)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int, norm: str) -> None:
        super().__init__()
        out_ch = planes * self.expansion
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = make_norm(norm, planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, 1, bias=False)  # stride on 3x3 (torchvision v1.5)
        self.bn2 = make_norm(norm, planes)
        self.conv3 = nn.Conv2d(planes, out_ch, 1, bias=False)
        self.bn3 = make_norm(norm, out_ch)
        self.downsample = None
        if stride != 1 or inplanes != out_ch:
            self.downsample = nn.Sequential(nn.Conv2d(inplanes, out_ch, 1, stride, bias=False),
                                            make_norm(norm, out_ch))

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = F.relu(self.bn1(self.conv1(x)))
        out = F.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return F.relu(out + identity)


class ResNet(nn.Module):
    """ResNet body returning C2..C5 (strides 4, 8, 16, 32).

    Args:
        depth: 18, 34, 50 or 101.
        width_multiplier: channels of every stage times this (1.0 = torchvision's widths).
        norm: ``frozen_bn``, ``bn`` or ``gn``.
    """

    def __init__(self, depth: int, width_multiplier: float = 1.0, norm: str = "frozen_bn") -> None:
        super().__init__()
        kind, layers = _BLOCKS[depth]
        block = BasicBlock if kind == "basic" else Bottleneck
        stem = max(8, int(round(64 * width_multiplier)))
        self.conv1 = nn.Conv2d(3, stem, 7, 2, 3, bias=False)
        self.bn1 = make_norm(norm, stem)
        inplanes = stem
        self.out_channels: list[int] = []
        for i, (n, stride) in enumerate(zip(layers, (1, 2, 2, 2))):
            planes = max(8, int(round(64 * 2 ** i * width_multiplier)))
            blocks = []
            for j in range(n):
                blocks.append(block(inplanes, planes, stride if j == 0 else 1, norm))
                inplanes = planes * block.expansion
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
            self.out_channels.append(inplanes)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        # zero-init the last norm of each residual branch: from scratch, blocks start as identities
        for m in self.modules():
            last = getattr(m, "bn3", None) if isinstance(m, Bottleneck) else getattr(m, "bn2", None)
            if isinstance(m, (BasicBlock, Bottleneck)) and isinstance(last, (nn.GroupNorm, nn.BatchNorm2d)):
                nn.init.zeros_(last.weight)

    def forward(self, x: Tensor) -> list[Tensor]:
        x = F.relu(self.bn1(self.conv1(x)))
        x = F.max_pool2d(x, 3, 2, 1)
        c2 = self.layer1(x)
        c3 = self.layer2(c2)
        c4 = self.layer3(c3)
        c5 = self.layer4(c4)
        return [c2, c3, c4, c5]


class FPN(nn.Module):
    """Feature pyramid P2-P5 from C2-C5 (1x1 lateral + top-down nearest upsampling + 3x3 output)
    and P6 as the stride-2 subsample of P5 (as the original)."""

    def __init__(self, in_channels: list[int], out_channels: int) -> None:
        super().__init__()
        self.lateral = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in in_channels)
        self.output = nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, padding=1) for _ in in_channels)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_uniform_(m.weight, a=1)
                nn.init.zeros_(m.bias)

    def forward(self, feats: list[Tensor]) -> list[Tensor]:
        last = self.lateral[-1](feats[-1])
        outs = [self.output[-1](last)]
        for i in range(len(feats) - 2, -1, -1):
            lat = self.lateral[i](feats[i])
            last = lat + F.interpolate(last, size=lat.shape[-2:], mode="nearest")
            outs.insert(0, self.output[i](last))
        outs.append(F.max_pool2d(outs[-1], 1, 2))
        return outs


class ResNetFPN(nn.Module):
    """``body`` (ResNet) + ``fpn``; ``forward`` maps (N, 3, H, W) normalised images to
    [P2, P3, P4, P5, P6], each (N, out_channels, ceil(H / s), ceil(W / s)) for s = 4..64."""

    strides = (4, 8, 16, 32, 64)

    def __init__(self, depth: int, width_multiplier: float, norm: str, fpn_channels: int) -> None:
        super().__init__()
        self.body = ResNet(depth, width_multiplier, norm)
        self.fpn = FPN(self.body.out_channels, fpn_channels)
        self.out_channels = fpn_channels

    def forward(self, x: Tensor) -> list[Tensor]:
        return self.fpn(self.body(x))


class BackboneWeightsError(ValueError):
    """An ImageNet weight file that does not fit the backbone."""


def load_backbone_weights(backbone: ResNetFPN, path: str | Path) -> int:
    """Load a torchvision ``resnet*`` state_dict file (``torch.save(model.state_dict())``) into
    ``backbone.body``. ``fc.*`` is dropped; with GroupNorm, BN running statistics are dropped.

    Every remaining tensor must exist in the backbone with the same shape, and every backbone
    parameter must be covered: anything else raises :class:`BackboneWeightsError`.
    Returns the number of tensors loaded.
    """
    path = Path(path)
    if not path.is_file():
        raise BackboneWeightsError(f"backbone weights {path}: no such file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is a bad input
        raise BackboneWeightsError(f"backbone weights {path}: cannot read ({exc})") from None
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise BackboneWeightsError(f"backbone weights {path}: not a state_dict")
    own = backbone.body.state_dict()
    mapped = {}
    for key, value in state.items():
        key = key.removeprefix("module.")
        if key.startswith("fc.") or key.endswith("num_batches_tracked"):
            continue
        if key not in own:
            if key.endswith(("running_mean", "running_var")):
                continue  # GroupNorm keeps no statistics
            raise BackboneWeightsError(f"backbone weights {path}: unexpected tensor {key!r}")
        if tuple(own[key].shape) != tuple(value.shape):
            raise BackboneWeightsError(
                f"backbone weights {path}: {key} has shape {tuple(value.shape)}, the backbone "
                f"needs {tuple(own[key].shape)} (depth/width multiplier mismatch?)")
        mapped[key] = value
    missing = sorted(k for k in own if k not in mapped and not k.endswith("num_batches_tracked"))
    if missing:
        raise BackboneWeightsError(f"backbone weights {path}: missing {missing[:3]} "
                                   f"({len(missing)} tensors)")
    backbone.body.load_state_dict(mapped, strict=False)
    return len(mapped)
