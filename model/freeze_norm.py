"""Freeze a trained network's GroupNorms into per-channel scale and shift (``norm="affine"``).

A GroupNorm normalises each image by its own statistics, computed over the whole padded canvas:
its output then depends on the image size and on how much of the canvas is padding, and a model
trained at one camera's size fails at another's. Frozen, each GroupNorm becomes what it does to a
typical training image: ``y = w (x - m) / sqrt(v + eps) + b`` with ``m``, ``v`` the per-image group
mean and variance averaged over training frames, i.e. ``y = a x + c`` per channel
(:class:`model.backbone.ChannelAffine`), which the exported graph folds into the convolution before
it (no normalisation node, no layout reorders around it). Fine-tuning afterwards trains ``a`` and
``c`` with the rest.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import torch
from torch import nn

from model.backbone import ChannelAffine
from model.config import StereoRCNNConfig
from model.stereo_rcnn import StereoRCNN, build_model

# training frames whose statistics a frozen GroupNorm keeps, spread over the split
FREEZE_FRAMES = 64


@torch.no_grad()
def group_norm_statistics(model: StereoRCNN, batches: Iterable[tuple[torch.Tensor, torch.Tensor]]
                          ) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """{GroupNorm module name: (per-channel mean, per-channel variance)}: each image's group
    statistics (as the GroupNorm computes them), expanded to the group's channels and averaged
    over the images of ``batches`` ((left, right) network inputs)."""
    sums: dict[str, list] = {}

    def hook(name: str, groups: int):
        def record(module, inputs, output):
            x = inputs[0].float()
            n, c = x.shape[:2]
            xg = x.reshape(n, groups, -1)
            mean = xg.mean(-1).repeat_interleave(c // groups, dim=1)
            var = xg.var(-1, unbiased=False).repeat_interleave(c // groups, dim=1)
            acc = sums.setdefault(name, [0, torch.zeros(c, dtype=torch.float64), torch.zeros(c, dtype=torch.float64)])
            acc[0] += n
            acc[1] += mean.sum(0).double()
            acc[2] += var.sum(0).double()
        return record

    handles = [m.register_forward_hook(hook(name, m.num_groups))
               for name, m in model.named_modules() if isinstance(m, nn.GroupNorm)]
    was_training = model.training
    model.eval()
    try:
        for left, right in batches:
            model(left, right)
    finally:
        for h in handles:
            h.remove()
        model.train(was_training)
    if not sums:
        raise ValueError("the model has no GroupNorm to freeze")
    return {name: ((s / n).float(), (q / n).float()) for name, (n, s, q) in sums.items()}


def frozen_state_dict(state: dict[str, torch.Tensor], stats: dict[str, tuple[torch.Tensor, torch.Tensor]],
                      eps: float = 1e-5) -> dict[str, torch.Tensor]:
    """A GroupNorm model's state dict with each GroupNorm's ``weight``/``bias`` replaced by the
    scale and shift of :class:`ChannelAffine` that do the same to inputs of statistics ``stats``."""
    out = dict(state)
    for name, (mean, var) in stats.items():
        weight, bias = state[f"{name}.weight"].float(), state[f"{name}.bias"].float()
        scale = weight * torch.rsqrt(var + eps)
        out[f"{name}.weight"] = scale
        out[f"{name}.bias"] = bias - mean * scale
    return out


def freeze_norms(model: StereoRCNN, cfg: StereoRCNNConfig, batches: Iterable[tuple[torch.Tensor, torch.Tensor]]
                 ) -> tuple[StereoRCNN, StereoRCNNConfig]:
    """The network with every GroupNorm frozen (statistics from ``batches``) and its config
    (``norm="affine"``)."""
    if cfg.norm != "gn":
        raise ValueError(f"only GroupNorm models can be frozen, this one has norm={cfg.norm!r}")
    stats = group_norm_statistics(model, batches)
    eps = next(m.eps for m in model.modules() if isinstance(m, nn.GroupNorm))
    frozen_cfg = dataclasses.replace(cfg, norm="affine")
    frozen = build_model(frozen_cfg)
    frozen.load_state_dict(frozen_state_dict(model.state_dict(), stats, eps))
    assert not any(isinstance(m, nn.GroupNorm) for m in frozen.modules())
    assert any(isinstance(m, ChannelAffine) for m in frozen.modules())
    return frozen, frozen_cfg


def freeze_checkpoint_norms(state: dict[str, torch.Tensor], cfg: StereoRCNNConfig, frames, collate,
                            count: int = FREEZE_FRAMES) -> dict[str, torch.Tensor]:
    """The state dict of a GroupNorm model (config ``cfg``) frozen on ``count`` frames spread over
    ``frames`` (a :class:`model.data.kitti.StereoKittiDataset`; ``collate`` pads them as in training)."""
    model = build_model(cfg)
    model.load_state_dict(state)
    picks = sorted({round(i * (len(frames) - 1) / max(1, count - 1)) for i in range(min(count, len(frames)))})
    batches = (collate([frames[i]])[:2] for i in picks)
    frozen, _ = freeze_norms(model, cfg, batches)
    return frozen.state_dict()
