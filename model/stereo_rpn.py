"""Stereo RPN: objectness on union boxes and six stereo deltas per anchor, per FPN level.

Head: a shared 3x3 conv (+ReLU) on the left and on the right feature map of a level, the two results
concatenated, then two sibling 1x1 convs: ``A`` objectness logits and ``6A`` deltas
``[du, dw, du', dw', dv, dh]`` (A anchors per location). Weights are shared across levels.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.box_coder import AnchorGenerator, BalancedPositiveNegativeSampler, Matcher, StereoBoxCoder
from model.ops import nms, nms_kept_by_both
from model.structures import StereoBoxes, box_ioa, box_iou, clip_boxes


class StereoRPNHead(nn.Module):
    def __init__(self, in_channels: int, mid_channels: int, num_anchors: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, mid_channels, 3, padding=1)
        self.cls_logits = nn.Conv2d(2 * mid_channels, num_anchors, 1)
        self.bbox_pred = nn.Conv2d(2 * mid_channels, 6 * num_anchors, 1)
        for layer in (self.conv, self.cls_logits, self.bbox_pred):
            nn.init.normal_(layer.weight, std=0.01)
            nn.init.zeros_(layer.bias)

    def forward(self, feats_left: list[Tensor], feats_right: list[Tensor]) -> tuple[list[Tensor], list[Tensor]]:
        """Per level: logits (N, A, Hi, Wi) and deltas (N, 6A, Hi, Wi)."""
        logits, deltas = [], []
        for fl, fr in zip(feats_left, feats_right):
            t = torch.cat([F.relu(self.conv(fl)), F.relu(self.conv(fr))], dim=1)
            logits.append(self.cls_logits(t))
            deltas.append(self.bbox_pred(t))
        return logits, deltas


def _flatten(logits: Tensor, deltas: Tensor) -> tuple[Tensor, Tensor]:
    """(N, A, H, W), (N, 6A, H, W) -> (N, H*W*A), (N, H*W*A, 6), ordered (y, x, a) like the anchors."""
    n, a, h, w = logits.shape
    logits = logits.permute(0, 2, 3, 1).reshape(n, -1)
    deltas = deltas.reshape(n, a, 6, h, w).permute(0, 3, 4, 1, 2).reshape(n, -1, 6)
    return logits, deltas


def kept_by_both_nms(boxes: StereoBoxes, scores: Tensor, iou_threshold: float, top_n: int,
                     score_threshold: float = 0.0, eager: bool = False) -> Tensor:
    """NMS on the left boxes and, separately, on the right boxes; a pair survives when both runs keep
    it. Returns (M,) int64 indices by decreasing score, M <= top_n; scores <= score_threshold
    (and at least <= 0) are dropped.

    ``eager`` (training): the same indices from :func:`model.ops.nms_kept_by_both`, which stops
    both runs once ``top_n`` pairs survive; the default goes through the exportable ``nms`` op."""
    thresh = max(0.0, float(score_threshold))
    order = scores.argsort(descending=True)
    sorted_boxes, sorted_scores = boxes[order], scores[order]
    if eager:
        return order[nms_kept_by_both(sorted_boxes.left, sorted_boxes.right, sorted_scores, iou_threshold,
                                      thresh, top_n)]
    n = sorted_scores.shape[0]
    keep_left = nms(sorted_boxes.left, sorted_scores, iou_threshold, thresh, n)
    keep_right = nms(sorted_boxes.right, sorted_scores, iou_threshold, thresh, n)
    kept = torch.zeros(n, dtype=torch.bool, device=scores.device)
    both = kept.index_fill(0, keep_left, True) & kept.index_fill(0, keep_right, True)
    # nonzero() lists positions in ascending order, i.e. by decreasing score
    return order[torch.nonzero(both).flatten()[:top_n]]


class StereoRPN(nn.Module):
    """Proposals (left/right box pairs from the same anchor) and, in training, the RPN losses.

    Args:
        anchor_generator, head: the parts above.
        box_coder: :class:`StereoBoxCoder` for the six deltas.
        fg_iou, bg_iou: anchor vs union-GT IoU for positives (>=) and negatives (<).
        batch_size_per_image, positive_fraction: anchor sampling for the losses.
        pre_nms_top_n, post_nms_top_n: dicts ``{"training": n, "testing": n}``; pre is per level.
        nms_iou: IoU threshold of the left and of the right NMS.
        min_size: proposals narrower/shorter than this (pixels) in either view are dropped.
        ignore_ioa: a negative anchor inside an ignored region by more than this is not sampled.
        score_thresh: proposals with objectness probability <= this are dropped before NMS.
    """

    def __init__(self, anchor_generator: AnchorGenerator, head: StereoRPNHead, box_coder: StereoBoxCoder, *,
                 fg_iou: float, bg_iou: float, batch_size_per_image: int, positive_fraction: float,
                 pre_nms_top_n: dict[str, int], post_nms_top_n: dict[str, int], nms_iou: float,
                 min_size: float, ignore_ioa: float, score_thresh: float = 0.0) -> None:
        super().__init__()
        self.anchor_generator = anchor_generator
        self.head = head
        self.box_coder = box_coder
        self.matcher = Matcher(fg_iou, bg_iou, allow_low_quality_matches=True)
        self.sampler = BalancedPositiveNegativeSampler(batch_size_per_image, positive_fraction)
        self._pre_nms_top_n = pre_nms_top_n
        self._post_nms_top_n = post_nms_top_n
        self.nms_iou = nms_iou
        self.min_size = min_size
        self.ignore_ioa = ignore_ioa
        self.score_thresh = score_thresh

    def pre_nms_top_n(self) -> int:
        return self._pre_nms_top_n["training" if self.training else "testing"]

    def post_nms_top_n(self) -> int:
        return self._post_nms_top_n["training" if self.training else "testing"]

    # ------------------------------------------------------------------------------------------
    def forward(self, feats_left: list[Tensor], feats_right: list[Tensor], image_size: tuple[int, int],
                targets: list[dict[str, Tensor]] | None = None,
                generator: torch.Generator | None = None) -> tuple[list[StereoBoxes], dict[str, Tensor]]:
        """``image_size`` = (H, W) of the (padded) input batch. Returns per image the proposals
        (P, 4) left and right, sorted by objectness, and the losses (empty in eval)."""
        logits_per_level, deltas_per_level = self.head(feats_left, feats_right)
        shapes = [(int(f.shape[-2]), int(f.shape[-1])) for f in feats_left]
        # anchors (and so the decoded proposals) at least float32, also under bf16 autocast
        anchor_dtype = torch.promote_types(feats_left[0].dtype, torch.float32)
        anchors_per_level = self.anchor_generator(shapes, anchor_dtype, feats_left[0].device)
        flat = [_flatten(lg, dl) for lg, dl in zip(logits_per_level, deltas_per_level)]
        proposals = self._proposals(flat, anchors_per_level, image_size)
        losses: dict[str, Tensor] = {}
        if self.training:
            if targets is None:
                raise ValueError("targets are needed in training")
            logits = torch.cat([f[0] for f in flat], dim=1)
            deltas = torch.cat([f[1] for f in flat], dim=1)
            anchors = torch.cat(anchors_per_level, dim=0)
            losses = self.losses(logits, deltas, anchors, targets, generator)
        return proposals, losses

    def _proposals(self, flat: list[tuple[Tensor, Tensor]], anchors_per_level: list[Tensor],
                   image_size: tuple[int, int]) -> list[StereoBoxes]:
        num_images = flat[0][0].shape[0]
        out = []
        for i in range(num_images):
            scores_l, left_l, right_l = [], [], []
            for (logits, deltas), anchors in zip(flat, anchors_per_level):
                # proposals never get gradients (as in Faster R-CNN's approximate joint training)
                lg = logits[i].detach()
                k = min(self.pre_nms_top_n(), lg.shape[0])
                top, idx = lg.topk(k)
                left, right = self.box_coder.decode(anchors[idx], anchors[idx], deltas[i, idx].detach())
                scores_l.append(torch.sigmoid(top))
                left_l.append(clip_boxes(left, image_size))
                right_l.append(clip_boxes(right, image_size))
            scores = torch.cat(scores_l)
            boxes = StereoBoxes(torch.cat(left_l), torch.cat(right_l))
            # degenerate boxes get score -1: below NMS's score threshold, so dropped without a
            # data-dependent filter
            scores = torch.where(boxes.nonempty(self.min_size), scores, torch.full_like(scores, -1.0))
            keep = kept_by_both_nms(boxes, scores, self.nms_iou, self.post_nms_top_n(), self.score_thresh,
                                    eager=self.training)
            out.append(boxes[keep])
        return out

    # ------------------------------------------------------------------------------------------
    def assign_targets(self, anchors: Tensor, target: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """For one image: labels (A,) float (1 fg, 0 bg, -1 ignored) and deltas (A, 6) targets.

        Objectness: IoU of the anchor with the union of each GT's left and right box. Negatives
        that lie inside an ignored region (DontCare, Van) by more than ``ignore_ioa`` are ignored.
        """
        gt = StereoBoxes(target["boxes_left"], target["boxes_right"])
        num = anchors.shape[0]
        if len(gt) == 0:
            labels = torch.zeros(num, dtype=torch.float32, device=anchors.device)
            matched = torch.zeros(num, dtype=torch.int64, device=anchors.device)
            reg = torch.zeros((num, 6), dtype=anchors.dtype, device=anchors.device)
        else:
            iou = box_iou(gt.union(), anchors)  # (G, A)
            m = self.matcher(iou)
            labels = (m >= 0).float()
            labels[m == Matcher.BETWEEN] = -1.0
            matched = m.clamp(min=0)
            reg = self.box_coder.encode(anchors, anchors, gt.left[matched], gt.right[matched])
        ignore = target.get("ignore_left")
        if ignore is not None and ignore.shape[0] > 0:
            inside = box_ioa(anchors, ignore).max(dim=1).values > self.ignore_ioa
            labels[inside & (labels == 0)] = -1.0
        return labels, reg

    def losses(self, logits: Tensor, deltas: Tensor, anchors: Tensor, targets: list[dict[str, Tensor]],
               generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """``rpn_cls``: BCE over the sampled anchors; ``rpn_box``: smooth L1 (beta 1/9) of the six
        deltas over the sampled positives, normalised by the number sampled (as torchvision)."""
        cls_losses, box_losses, counts = [], [], []
        for i, target in enumerate(targets):
            labels, reg = self.assign_targets(anchors, target)
            pos, neg = self.sampler(labels, generator)
            sampled = pos | neg
            counts.append(sampled.sum())
            cls_losses.append(F.binary_cross_entropy_with_logits(
                logits[i][sampled], labels[sampled], reduction="sum"))
            box_losses.append(F.smooth_l1_loss(deltas[i][pos], reg[pos], beta=1.0 / 9, reduction="sum"))
        total = torch.stack(counts).sum().clamp(min=1).to(logits.dtype)
        return {"rpn_cls": torch.stack(cls_losses).sum() / total,
                "rpn_box": torch.stack(box_losses).sum() / total}
