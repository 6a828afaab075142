"""``StereoRCNN``: the wiring of transform, backbone, stereo RPN and R-CNN heads (paper Fig. 2),
and ``build_model(cfg)``, the one place that unpacks a preset into constructor arguments.

``forward(left, right, targets=None)`` takes (N, 3, H, W) float32 RGB images in 0-255 (already
resized and padded per the preset's input policy; H, W multiples of ``pad_multiple``) and returns
``(outputs, losses)``: in training ``([], {name: scalar})``, in eval ``(detections per image,
{})`` with the keys of :mod:`model.structures` (``OUTPUT_KEYS``), in network-input pixels.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from model.backbone import ResNetFPN
from model.box_coder import AnchorGenerator, StereoBoxCoder
from model.config import StereoRCNNConfig
from model.roi_heads import KeypointHead, MultiScaleRoIAlign, StereoBoxHead, StereoRoIHeads
from model.stereo_rpn import StereoRPN, StereoRPNHead


class StereoTransform(nn.Module):
    """RGB 0-255 -> the network's input normalisation, inside the graph: ``caffe_bgr`` (BGR minus
    the original's pixel means, no std division) or ``imagenet_rgb`` (RGB / 255, minus the
    ImageNet mean, divided by its std: torchvision's pretrained weights expect it)."""

    def __init__(self, pixel_mean_bgr: tuple[float, float, float], normalization: str = "caffe_bgr",
                 mean_rgb: tuple[float, float, float] = (0.485, 0.456, 0.406),
                 std_rgb: tuple[float, float, float] = (0.229, 0.224, 0.225)) -> None:
        super().__init__()
        self.normalization = normalization
        self.register_buffer("pixel_mean_bgr", torch.tensor(pixel_mean_bgr, dtype=torch.float32).reshape(1, 3, 1, 1))
        # not persistent: checkpoints written before these existed load unchanged
        self.register_buffer("mean_rgb", torch.tensor(mean_rgb, dtype=torch.float32).reshape(1, 3, 1, 1) * 255.0,
                             persistent=False)
        self.register_buffer("std_rgb", torch.tensor(std_rgb, dtype=torch.float32).reshape(1, 3, 1, 1) * 255.0,
                             persistent=False)

    def forward(self, images_rgb: Tensor) -> Tensor:
        if self.normalization == "imagenet_rgb":
            return (images_rgb - self.mean_rgb) / self.std_rgb
        return images_rgb.flip(1) - self.pixel_mean_bgr


class StereoRCNN(nn.Module):
    def __init__(self, transform: StereoTransform, backbone: ResNetFPN, stereo_rpn: StereoRPN,
                 roi_heads: StereoRoIHeads) -> None:
        super().__init__()
        self.transform = transform
        self.backbone = backbone
        self.stereo_rpn = stereo_rpn
        self.roi_heads = roi_heads

    def forward(self, left: Tensor, right: Tensor, targets: list[dict[str, Tensor]] | None = None,
                generator: torch.Generator | None = None) -> tuple[list[dict[str, Tensor]], dict[str, Tensor]]:
        num = left.shape[0]
        image_size = (int(left.shape[-2]), int(left.shape[-1]))
        # one backbone pass over both views: the same weights, one batch
        feats = self.backbone(self.transform(torch.cat([left, right], dim=0)))
        feats_left = [f[:num] for f in feats]
        feats_right = [f[num:] for f in feats]
        proposals, rpn_losses = self.stereo_rpn(feats_left, feats_right, image_size, targets, generator)
        detections, head_losses = self.roi_heads(feats_left[:4], feats_right[:4], proposals, image_size,
                                                 targets, generator)
        return detections, {**rpn_losses, **head_losses}


def build_model(cfg: StereoRCNNConfig) -> nn.Module:
    """The network of a preset (random init; see ``model.backbone.load_backbone_weights``); the
    ``official`` architecture is model/official/ (inference only)."""
    if cfg.architecture == "official":
        from model.official.network import OfficialStereoRCNN

        return OfficialStereoRCNN(cfg)
    backbone = ResNetFPN(cfg.backbone_depth, cfg.width_multiplier, cfg.norm, cfg.fpn_channels)
    anchors = AnchorGenerator(cfg.anchor_sizes, cfg.anchor_ratios, ResNetFPN.strides)
    rpn = StereoRPN(
        anchors, StereoRPNHead(cfg.fpn_channels, cfg.rpn_channels, anchors.num_anchors_per_location),
        StereoBoxCoder((1.0, 1.0, 1.0, 1.0)),
        fg_iou=cfg.rpn_fg_iou, bg_iou=cfg.rpn_bg_iou, batch_size_per_image=cfg.rpn_batch_per_image,
        positive_fraction=cfg.rpn_positive_fraction,
        pre_nms_top_n={"training": cfg.rpn_pre_nms_top_n_train, "testing": cfg.rpn_pre_nms_top_n_test},
        post_nms_top_n={"training": cfg.rpn_post_nms_top_n_train, "testing": cfg.rpn_post_nms_top_n_test},
        nms_iou=cfg.rpn_nms_iou, min_size=cfg.rpn_min_size, ignore_ioa=cfg.ignore_ioa,
        score_thresh=cfg.rpn_score_thresh)
    heads = StereoRoIHeads(
        MultiScaleRoIAlign(cfg.box_roi_size, cfg.roi_sampling_ratio, cfg.roi_canonical_size),
        StereoBoxHead(cfg.fpn_channels, cfg.box_roi_size, cfg.fc_dim, cfg.num_classes,
                      cfg.box_geometry_features, projected_boxes=cfg.box_target == "both"),
        MultiScaleRoIAlign(cfg.keypoint_roi_size, cfg.roi_sampling_ratio, cfg.roi_canonical_size),
        KeypointHead(cfg.fpn_channels, cfg.keypoint_channels, cfg.keypoint_num_convs),
        StereoBoxCoder(cfg.box_coder_weights),
        dimension_priors=torch.tensor(cfg.dimension_priors, dtype=torch.float32),
        fg_iou=cfg.box_fg_iou, bg_iou_lo=cfg.box_bg_iou_lo, batch_size_per_image=cfg.box_batch_per_image,
        positive_fraction=cfg.box_positive_fraction, score_thresh=cfg.box_score_thresh,
        nms_iou=cfg.box_nms_iou, detections_per_image=cfg.detections_per_image, ignore_ioa=cfg.ignore_ioa,
        keypoint_bins=2 * cfg.keypoint_roi_size,
        label_silhouette=(torch.tensor(cfg.silhouette_array(), dtype=torch.float32)
                          if cfg.box_target == "projected" else None))
    transform = StereoTransform(cfg.pixel_mean_bgr, cfg.normalization, cfg.pixel_mean_rgb, cfg.pixel_std_rgb)
    return StereoRCNN(transform, backbone, rpn, heads)
