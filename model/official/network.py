"""``OfficialStereoRCNN``: the network of the authors' released KITTI weights, for inference.

Module names and tensor layouts are the release's (lib/model/stereo_rcnn/{resnet,stereo_rcnn}.py,
lib/model/rpn/stereo_rpn.py), so its state_dict maps key for key (model/official/importer.py);
the release's conventions live in the forward pass, where the parity tests check them:

- Caffe ResNet-101 (stride in each block's first 1x1 conv; 3x3 max-pool, stride 2, no padding,
  ceil mode), frozen BatchNorm; input BGR minus the Caffe means, no std.
- FPN: P5 = 1x1 top layer (no 3x3 on it); P4..P2 = 3x3 smooth of (bilinear upsample of the
  *smoothed* level above, align_corners=True as PyTorch 0.3 did, + the lateral 1x1); P6 =
  1x1 max-pool with stride 2 of P5.
- Stereo RPN: a shared 3x3 conv per image, the two ReLU maps concatenated; 6 score channels
  read as the release reads them (its softmax pairs channel c with c + 3, then takes channels
  1, 3, 5 as the three anchors' foreground); 18 delta channels, 6 per anchor in the order
  ``[dx_l, dy, dw_l, dh, dx_r, dw_r]``. Top 6000 by score over all levels, "+1" NMS 0.7 on the
  left and on the right boxes, the pairs both keep, top 300.
- R-CNN: RoIAlign of the release (model/official/ops.py) 7x7 on the left and the right maps,
  each RoI at its own level, concatenated; ``RCNN_top`` (7x7 conv 512 -> 2048, 1x1 conv, ReLUs),
  spatial mean; class-specific outputs (2 classes: background, Car). Boxes: deltas times
  (0.1, 0.1, 0.2, 0.2) from the proposals; dimensions and viewpoint: ``0.5 p + (1.6, 1.5, 4.0,
  0, 0)`` = (w, h, l, sin alpha, cos alpha).
- Keypoints (left maps, the proposal box): RoIAlign 14x14, six 3x3 convs, a 2x2 deconvolution
  (256 channels), ReLU, the 1x1 ``kpts_class`` to 6 channels, summed over the height. Argmax
  bin ``b`` of a proposal ``x1..x2`` decodes to ``u = x1 + b (x2 - x1 + 1) / 28`` (bin starts, as
  the release); the perspective channel ``k`` (release corner order) becomes the project's
  corner ``(k + 3) % 4`` (:data:`RELEASE_TO_PROJECT_CORNER`); ``keypoint_score`` is the perspective
  softmax at its argmax (test_net.py's ``max_prob``).
- Test time (test_net.py): score > 0.05, "+1" NMS 0.3 on the clipped left boxes.

Deliberate differences from test_net.py (docs/MODEL.md): padded zero proposals (when fewer than
300 survive) are not sent through the heads, and the optional occlusion-border correction from
2D boxes (``infer_boundary``) is not applied.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.backbone import FrozenBatchNorm2d
from model.config import StereoRCNNConfig
from model.official.ops import (clip_inclusive, decode_stereo, inclusive_to_continuous, level_anchors,
                                pyramid_roi_align)
from model.ops import nms
from model.stereo_rpn import kept_by_both_nms
from model.structures import StereoBoxes

# release corner k (object frame, yaw ry + pi/2: (-w,-l), (-w,+l), (+w,+l), (+w,-l) halves) is
# geometry.boxes3d's corner RELEASE_TO_PROJECT_CORNER[k]
RELEASE_TO_PROJECT_CORNER = (3, 0, 1, 2)
RPN_STRIDES = (4, 8, 16, 32, 64)
BOX_STDS = (0.1, 0.1, 0.2, 0.2)
DIM_STD = 0.5


class CaffeBottleneck(nn.Module):
    """ResNet bottleneck with the stride in ``conv1`` (the release's "# change")."""

    def __init__(self, inplanes: int, planes: int, stride: int, downsample: nn.Module | None) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, stride, bias=False)
        self.bn1 = FrozenBatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = FrozenBatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = FrozenBatchNorm2d(planes * 4)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        out = F.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        identity = x if self.downsample is None else self.downsample(x)
        return F.relu(out + identity)


class CeilMaxPool(nn.Module):
    """``MaxPool2d(3, 2, padding=0, ceil_mode=True)`` as a -inf pad of one row and column at the
    bottom/right and a floor-mode pool: the same output for every input size (each window still
    starts inside the image), without ceil mode's size guard that breaks torch.export with
    dynamic shapes."""

    def forward(self, x: Tensor) -> Tensor:
        return F.max_pool2d(F.pad(x, (0, 1, 0, 1), value=float("-inf")), 3, 2)


def _layer(inplanes: int, planes: int, blocks: int, stride: int) -> nn.Sequential:
    downsample = nn.Sequential(nn.Conv2d(inplanes, planes * 4, 1, stride, bias=False), FrozenBatchNorm2d(planes * 4))
    layers = [CaffeBottleneck(inplanes, planes, stride, downsample)]
    layers += [CaffeBottleneck(planes * 4, planes, 1, None) for _ in range(1, blocks)]
    return nn.Sequential(*layers)


class OfficialStereoRPNHead(nn.Module):
    """``RCNN_rpn`` of the release (its parameters only)."""

    def __init__(self, in_channels: int, channels: int, num_anchors: int) -> None:
        super().__init__()
        self.RPN_Conv = nn.Conv2d(in_channels, channels, 3, 1, 1)
        self.RPN_cls_score = nn.Conv2d(2 * channels, 2 * num_anchors, 1)
        self.RPN_bbox_pred_left_right = nn.Conv2d(2 * channels, 6 * num_anchors, 1)

    def forward(self, left: Tensor, right: Tensor) -> tuple[Tensor, Tensor]:
        """One level -> foreground scores (N, H W A) and deltas (N, H W A, 6), ordered (y, x, a)."""
        x = torch.cat([F.relu(self.RPN_Conv(left)), F.relu(self.RPN_Conv(right))], dim=1)
        logits = self.RPN_cls_score(x)
        n, c, h, w = logits.shape
        a = c // 2
        # the release's softmax runs over channel pairs (c, c + A); its (N, H W A, 2) view then
        # reads channels 2a + 1 as anchor a's foreground
        prob = F.softmax(logits.reshape(n, 2, a, h, w), dim=1).reshape(n, c, h, w)
        scores = prob[:, 1::2].permute(0, 2, 3, 1).reshape(n, -1)
        deltas = self.RPN_bbox_pred_left_right(x).permute(0, 2, 3, 1).reshape(n, -1, 6)
        return scores, deltas


class OfficialStereoRCNN(nn.Module):
    """The released network; ``forward(left, right)`` as :class:`model.stereo_rcnn.StereoRCNN` in
    eval (one pair, RGB 0-255, (1, 3, H, W), not padded) -> ``([detections], {})``."""

    # the smallest input side the exported graph accepts (the release's RoIAlign reads 2x2
    # neighbourhoods on P5, stride 32); KITTI at 600 px is far above it
    export_min_side = 128
    # no int() of data-dependent sizes in the eval path: torch.export's non-strict tracer suffices
    export_non_strict = True
    # the class-logit bias (export --check pushes it down to force an empty result)
    class_bias_name = "RCNN_cls_score.bias"

    def __init__(self, cfg: StereoRCNNConfig) -> None:
        super().__init__()
        if cfg.backbone_depth != 101:
            raise ValueError("the official architecture is a ResNet-101")
        self.cfg = cfg
        wm = cfg.width_multiplier
        planes = [max(1, int(round(p * wm))) for p in (64, 128, 256, 512)]
        stem = max(1, int(round(64 * wm)))
        fpn = cfg.fpn_channels
        self.register_buffer("pixel_mean_bgr", torch.tensor(cfg.pixel_mean_bgr, dtype=torch.float32)
                             .reshape(1, 3, 1, 1), persistent=False)
        self.RCNN_layer0 = nn.Sequential(nn.Conv2d(3, stem, 7, 2, 3, bias=False), FrozenBatchNorm2d(stem),
                                         nn.ReLU(), CeilMaxPool())
        blocks = (3, 4, 23, 3)
        inplanes = stem
        for i, (p, n, s) in enumerate(zip(planes, blocks, (1, 2, 2, 2))):
            setattr(self, f"RCNN_layer{i + 1}", nn.Sequential(_layer(inplanes, p, n, s)))
            inplanes = p * 4
        c2, c3, c4, c5 = (p * 4 for p in planes)
        self.RCNN_toplayer = nn.Conv2d(c5, fpn, 1)
        self.RCNN_smooth1 = nn.Conv2d(fpn, fpn, 3, 1, 1)
        self.RCNN_smooth2 = nn.Conv2d(fpn, fpn, 3, 1, 1)
        self.RCNN_smooth3 = nn.Conv2d(fpn, fpn, 3, 1, 1)
        self.RCNN_latlayer1 = nn.Conv2d(c4, fpn, 1)
        self.RCNN_latlayer2 = nn.Conv2d(c3, fpn, 1)
        self.RCNN_latlayer3 = nn.Conv2d(c2, fpn, 1)
        self.RCNN_rpn = OfficialStereoRPNHead(fpn, cfg.rpn_channels, len(cfg.anchor_ratios))
        s = cfg.box_roi_size
        self.RCNN_top = nn.Sequential(nn.Conv2d(2 * fpn, cfg.fc_dim, s, s), nn.ReLU(), nn.Dropout(0.2),
                                      nn.Conv2d(cfg.fc_dim, cfg.fc_dim, 1), nn.ReLU(), nn.Dropout(0.2))
        kc = cfg.keypoint_channels
        kpts: list[nn.Module] = []
        c = fpn
        for _ in range(cfg.keypoint_num_convs):
            kpts += [nn.Conv2d(c, kc, 3, 1, 1), nn.ReLU()]
            c = kc
        kpts += [nn.ConvTranspose2d(kc, kc, 2, 2), nn.ReLU()]
        self.RCNN_kpts = nn.Sequential(*kpts)
        n_cls = cfg.num_classes + 1
        self.RCNN_cls_score = nn.Linear(cfg.fc_dim, n_cls)
        self.RCNN_bbox_pred = nn.Linear(cfg.fc_dim, 6 * n_cls)
        self.RCNN_dim_orien_pred = nn.Linear(cfg.fc_dim, 5 * n_cls)
        self.kpts_class = nn.Conv2d(kc, 6, 1)
        dim_mean = [(p[1], p[0], p[2]) for p in cfg.dimension_priors]  # (h, w, l) -> the release's (w, h, l)
        self.register_buffer("dim_mean_whl", torch.tensor(dim_mean, dtype=torch.float32), persistent=False)

    # --- stages (the parity tests compare each) ---------------------------------------------------
    def features(self, images_rgb: Tensor) -> list[Tensor]:
        """(N, 3, H, W) RGB 0-255 -> [P2, P3, P4, P5, P6]."""
        x = images_rgb.flip(1) - self.pixel_mean_bgr
        c2 = self.RCNN_layer1(self.RCNN_layer0(x))
        c3 = self.RCNN_layer2(c2)
        c4 = self.RCNN_layer3(c3)
        c5 = self.RCNN_layer4(c4)
        p5 = self.RCNN_toplayer(c5)
        p4 = self.RCNN_smooth1(self._upsample_add(p5, self.RCNN_latlayer1(c4)))
        p3 = self.RCNN_smooth2(self._upsample_add(p4, self.RCNN_latlayer2(c3)))
        p2 = self.RCNN_smooth3(self._upsample_add(p3, self.RCNN_latlayer3(c2)))
        p6 = F.max_pool2d(p5, 1, 2)
        return [p2, p3, p4, p5, p6]

    @staticmethod
    def _upsample_add(top: Tensor, lateral: Tensor) -> Tensor:
        return F.interpolate(top, size=lateral.shape[-2:], mode="bilinear", align_corners=True) + lateral

    def rpn(self, feats_left: list[Tensor], feats_right: list[Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """Image 0's foreground scores (A,), deltas (A, 6) and anchors (A, 4) over P2..P6."""
        scores, deltas, anchors = [], [], []
        for lvl, (fl, fr) in enumerate(zip(feats_left, feats_right)):
            s, d = self.RCNN_rpn(fl, fr)
            scores.append(s[0])
            deltas.append(d[0])
            anchors.append(level_anchors(fl.shape[2], fl.shape[3], RPN_STRIDES[lvl], self.cfg.anchor_sizes[lvl],
                                         self.cfg.anchor_ratios, fl.dtype, fl.device))
        return torch.cat(scores), torch.cat(deltas), torch.cat(anchors)

    def proposals(self, scores: Tensor, deltas: Tensor, anchors: Tensor, image_hw: tuple) -> tuple[Tensor, Tensor]:
        """``_ProposalLayer`` (test): left and right (M, 4) proposals, M <= 300, by decreasing score."""
        h, w = image_hw
        k = min(self.cfg.rpn_pre_nms_top_n_test, scores.shape[0])
        top, idx = scores.topk(k)
        left, right = decode_stereo(anchors[idx], anchors[idx], deltas[idx])
        left, right = clip_inclusive(left, h, w), clip_inclusive(right, h, w)
        pairs = StereoBoxes(inclusive_to_continuous(left), inclusive_to_continuous(right))
        keep = kept_by_both_nms(pairs, top, self.cfg.rpn_nms_iou, self.cfg.rpn_post_nms_top_n_test)
        return left[keep], right[keep]

    def box_head(self, feats_left: list[Tensor], feats_right: list[Tensor], rois_left: Tensor, rois_right: Tensor,
                 image_h) -> dict[str, Tensor]:
        """(K,) proposals -> ``cls_prob`` (K, 2), ``bbox_pred`` (K, 12), ``dim_orien`` (K, 10) (raw)."""
        s = self.cfg.box_roi_size
        pooled = torch.cat([pyramid_roi_align(feats_left[:4], rois_left, image_h, s),
                            pyramid_roi_align(feats_right[:4], rois_right, image_h, s)], dim=1)
        x = self.RCNN_top(pooled).mean(3).mean(2)
        return {"cls_prob": F.softmax(self.RCNN_cls_score(x), dim=1), "bbox_pred": self.RCNN_bbox_pred(x),
                "dim_orien": self.RCNN_dim_orien_pred(x)}

    def keypoint_logits(self, feats_left: list[Tensor], rois_left: Tensor, image_h) -> Tensor:
        """(K, 4) left proposals -> (K, 6, 28) keypoint logits (summed over the height)."""
        pooled = pyramid_roi_align(feats_left[:4], rois_left, image_h, self.cfg.keypoint_roi_size)
        return self.kpts_class(self.RCNN_kpts(pooled)).sum(dim=2)

    # --- the whole pass ---------------------------------------------------------------------------
    def forward(self, left: Tensor, right: Tensor, targets=None, generator=None):
        if self.training or targets is not None:
            raise ValueError("the official architecture is inference-only (train the 'paper' preset instead)")
        if left.shape[0] != 1:
            raise ValueError(f"the official architecture runs one stereo pair at a time, got {left.shape[0]}")
        image_hw = (left.shape[-2], left.shape[-1])
        feats = self.features(torch.cat([left, right], dim=0))
        feats_left, feats_right = [f[:1] for f in feats], [f[1:] for f in feats]
        rois_left, rois_right = self.proposals(*self.rpn(feats_left, feats_right), image_hw)
        head = self.box_head(feats_left, feats_right, rois_left, rois_right, image_hw[0])
        return [self.postprocess(head, feats_left, rois_left, rois_right, image_hw)], {}

    def postprocess(self, head: dict[str, Tensor], feats_left: list[Tensor], rois_left: Tensor, rois_right: Tensor,
                    image_hw: tuple) -> dict[str, Tensor]:
        """test_net.py for class 1..C: decode, score > thresh, "+1" NMS on the left boxes, then the
        keypoint head on the kept proposals. Keys of :mod:`model.structures` (OUTPUT_KEYS)."""
        h, w = image_hw
        per_class = []
        for c in range(1, self.cfg.num_classes + 1):
            deltas = head["bbox_pred"][:, 6 * c:6 * c + 6]
            left, right = decode_stereo(rois_left, rois_right, deltas, BOX_STDS)
            left, right = clip_inclusive(left, h, w), clip_inclusive(right, h, w)
            scores = head["cls_prob"][:, c]
            keep = nms(inclusive_to_continuous(left), scores, self.cfg.box_nms_iou, self.cfg.box_score_thresh,
                       self.cfg.detections_per_image)
            d = head["dim_orien"][keep, 5 * c:5 * c + 5]
            whl = d[:, :3] * DIM_STD + self.dim_mean_whl[c - 1]
            per_class.append({
                "scores": scores[keep], "labels": torch.full_like(keep, c),
                "boxes_left": left[keep], "boxes_right": right[keep],
                "dimensions": torch.stack([whl[:, 1], whl[:, 0], whl[:, 2]], dim=1),
                "alpha": torch.atan2(d[:, 3] * DIM_STD, d[:, 4] * DIM_STD), "rois": rois_left[keep]})
        det = {k: torch.cat([p[k] for p in per_class]) for k in per_class[0]}
        if len(per_class) > 1:
            order = det["scores"].argsort(descending=True)[: self.cfg.detections_per_image]
            det = {k: v[order] for k, v in det.items()}
        rois = det.pop("rois")
        ku, kc, bu, ks = decode_keypoints(self.keypoint_logits(feats_left, rois, h), rois)
        det["keypoint_u"], det["keypoint_corner"], det["boundary_u"], det["keypoint_score"] = ku, kc, bu, ks
        return det


def decode_keypoints(logits: Tensor, rois: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """test_net.py's ``kpts_transform_inv`` / ``border_transform_inv`` on (K, 6, B) logits and the
    (K, 4) left proposals: argmax bins -> keypoint_u (K,), project corner (K,) int64, boundary_u
    (K, 2), and keypoint_score (K,): the perspective softmax at its argmax (test_net's ``max_prob``)."""
    num, _, bins = logits.shape
    width = rois[:, 2] - rois[:, 0] + 1.0
    flat = logits[:, :4, :].reshape(num, 4 * bins)
    keypoint_score, persp = torch.softmax(flat, dim=1).max(dim=1)
    kind = torch.div(persp, bins, rounding_mode="floor")
    pbin = (persp - kind * bins).to(rois.dtype)
    keypoint_u = pbin * width / bins + rois[:, 0]
    corner = torch.tensor(RELEASE_TO_PROJECT_CORNER, dtype=torch.int64, device=rois.device)[kind]
    bbin = logits[:, 4:, :].argmax(dim=2).to(rois.dtype)
    boundary_u = bbin * width[:, None] / bins + rois[:, :1]
    return keypoint_u, corner, boundary_u, keypoint_score


__all__ = ["OfficialStereoRCNN", "RELEASE_TO_PROJECT_CORNER", "decode_keypoints"]
