"""Stereo R-CNN heads: stereo RoIAlign, the box head (class, six stereo deltas, dimensions,
viewpoint) and the keypoint head, with their targets, losses and the eval postprocessing.

Tensors per head (K RoIs, C foreground classes, B keypoint bins):

- box head: ``class_logits`` (K, C+1), ``box_deltas`` (K, 6C), ``dim_deltas`` (K, 3C) as
  log(d / prior) for h w l, ``viewpoint`` (K, 2C) as (sin alpha, cos alpha) (not normalised);
  with ``projected_boxes`` also ``projected_deltas`` (K, 6C): the same six stereo deltas towards
  the projected 3D boxes (config ``box_target="both"``).
- keypoint head: ``keypoint_logits`` (K, 6, B) after summing the (K, 6, B, B) map over its height:
  channels 0-3 the perspective keypoint (one softmax over the 4B values: which bottom corner and
  at which u bin), channels 4, 5 the left and right boundary keypoints (a softmax over B each).
  The eval path also returns ``keypoint_score``, the perspective softmax's probability at its argmax.
  Bin b of a RoI ``x1..x2`` covers u in ``x1 + [b, b+1) * (x2 - x1) / B``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.box_coder import BalancedPositiveNegativeSampler, StereoBoxCoder
from model.ops import nms, roi_align
from model.structures import StereoBoxes, box_ioa, box_iou, clip_boxes


class MultiScaleRoIAlign(nn.Module):
    """RoIAlign on P2-P5 at the level chosen by the RoI size:
    ``k = floor(4 + log2(sqrt(w h) / canonical_size))`` clamped to 2..5 (log2, not the original's ln).

    Each RoI is pooled on its own level only: the RoIs are split by level (``nonzero``, which
    exports as ONNX ``NonZero`` + ``Gather``), pooled level by level and put back in their order.
    Pooling every RoI on every level and keeping one by a one-hot weight (the static-shape form)
    gave the same numbers at four times the RoIAlign work (17 % of the lite graph's onnxruntime time).
    """

    def __init__(self, output_size: int, sampling_ratio: int, canonical_size: float,
                 strides: tuple[int, ...] = (4, 8, 16, 32)) -> None:
        super().__init__()
        self.output_size = output_size
        self.sampling_ratio = sampling_ratio
        self.canonical_size = canonical_size
        self.strides = strides

    def levels(self, boxes: Tensor) -> Tensor:
        """(K, 4) -> (K,) int64 level index 0..len(strides)-1 (0 = P2)."""
        wh = ((boxes[:, 2] - boxes[:, 0]).clamp(min=1e-3) * (boxes[:, 3] - boxes[:, 1]).clamp(min=1e-3))
        k = torch.floor(4 + torch.log2(torch.sqrt(wh) / self.canonical_size + 1e-8))
        return (k.clamp(min=2, max=1 + len(self.strides)) - 2).to(torch.int64)

    def forward(self, feats: list[Tensor], boxes_per_image: list[Tensor],
                level_boxes_per_image: list[Tensor] | None = None) -> Tensor:
        """``feats``: per level (N, Ch, Hi, Wi); ``boxes_per_image``: N tensors (K_i, 4) in input
        pixels; ``level_boxes_per_image``: boxes that choose the level (default: the boxes
        themselves; the right RoIs use their left partners so a pair shares a level).
        Returns (sum K_i, Ch, S, S)."""
        rois = torch.cat([torch.cat([torch.full_like(b[:, :1], float(i)), b], dim=1)
                          for i, b in enumerate(boxes_per_image)], dim=0)
        ref = torch.cat(level_boxes_per_image if level_boxes_per_image is not None else boxes_per_image, dim=0)
        levels = self.levels(ref)
        chunks, order = [], []
        for lvl, stride in enumerate(self.strides):
            idx = torch.nonzero(levels == lvl).flatten()
            chunks.append(roi_align(feats[lvl], rois[idx], self.output_size, 1.0 / stride, self.sampling_ratio, True))
            order.append(idx)
        inverse = torch.argsort(torch.cat(order))
        return torch.cat(chunks)[inverse]


NUM_BOX_GEOMETRY = 4


def box_geometry_features(left: Tensor, right: Tensor) -> Tensor:
    """(K, 4) left and (K, 4) right RoI boxes -> (K, 4) what RoIAlign's fixed-size crop discards:
    log aspect ratio of the left box, log width ratio right / left, and the left box's log height
    and log width per pixel of disparity (the disparity of the box centres). For a box that fits
    its object the last two are metric: height / baseline and extent / baseline, whatever the
    distance or the input scale."""
    w_l = (left[:, 2] - left[:, 0]).clamp(min=1.0)
    h_l = (left[:, 3] - left[:, 1]).clamp(min=1.0)
    w_r = (right[:, 2] - right[:, 0]).clamp(min=1.0)
    disparity = (0.5 * (left[:, 0] + left[:, 2] - right[:, 0] - right[:, 2])).clamp(min=0.5)
    return torch.stack([torch.log(w_l / h_l), torch.log(w_r / w_l), torch.log(h_l / disparity),
                        torch.log(w_l / disparity)], dim=1)


class StereoBoxHead(nn.Module):
    """Two FC layers (ReLU) on the concatenated left and right pooled features, then the four
    sibling outputs.

    With ``geometry_features`` a third branch sees the fc7 features together with the RoI pair's
    :func:`box_geometry_features` and adds to the dimension and viewpoint outputs: a crop resized
    to ``roi_size`` shows a car's proportions but not its size, which the box sizes per pixel of
    disparity measure. Its output layers start at zero, so a network trained without the branch
    starts from the same outputs.

    With ``projected_boxes`` a second box regressor (``projected_pred``) learns the projected 3D
    boxes beside the label boxes (:meth:`init_projected_from_label_boxes` starts it as a copy of
    the label regressor when it joins a trained network)."""

    def __init__(self, in_channels: int, roi_size: int, fc_dim: int, num_classes: int,
                 geometry_features: bool = False, projected_boxes: bool = False) -> None:
        super().__init__()
        self.fc6 = nn.Linear(2 * in_channels * roi_size * roi_size, fc_dim)
        self.fc7 = nn.Linear(fc_dim, fc_dim)
        self.cls_score = nn.Linear(fc_dim, num_classes + 1)
        self.bbox_pred = nn.Linear(fc_dim, 6 * num_classes)
        self.dim_pred = nn.Linear(fc_dim, 3 * num_classes)
        self.viewpoint_pred = nn.Linear(fc_dim, 2 * num_classes)
        for layer, std in ((self.cls_score, 0.01), (self.bbox_pred, 0.001), (self.dim_pred, 0.001),
                           (self.viewpoint_pred, 0.001)):
            nn.init.normal_(layer.weight, std=std)
            nn.init.zeros_(layer.bias)
        self.projected_pred: nn.Linear | None = None
        if projected_boxes:
            self.projected_pred = nn.Linear(fc_dim, 6 * num_classes)
            self.init_projected_from_label_boxes()
        self.geometry: nn.Module | None = None
        if geometry_features:
            self.geometry = nn.Sequential(nn.Linear(fc_dim + NUM_BOX_GEOMETRY, fc_dim // 2), nn.ReLU())
            self.geometry_dim = nn.Linear(fc_dim // 2, 3 * num_classes)
            self.geometry_viewpoint = nn.Linear(fc_dim // 2, 2 * num_classes)
            for layer in (self.geometry_dim, self.geometry_viewpoint):
                nn.init.zeros_(layer.weight)
                nn.init.zeros_(layer.bias)

    def forward(self, pooled_left: Tensor, pooled_right: Tensor, rois_left: Tensor | None = None,
                rois_right: Tensor | None = None) -> dict[str, Tensor]:
        x = torch.cat([pooled_left, pooled_right], dim=1).flatten(1)
        x = F.relu(self.fc7(F.relu(self.fc6(x))))
        dims, viewpoint = self.dim_pred(x), self.viewpoint_pred(x)
        if self.geometry is not None:
            if rois_left is None or rois_right is None:
                raise ValueError("this box head needs the RoI boxes (geometry_features)")
            g = box_geometry_features(rois_left, rois_right).to(x.dtype)
            t = self.geometry(torch.cat([x, g], dim=1))
            dims = dims + self.geometry_dim(t)
            viewpoint = viewpoint + self.geometry_viewpoint(t)
        out = {"class_logits": self.cls_score(x), "box_deltas": self.bbox_pred(x),
               "dim_deltas": dims, "viewpoint": viewpoint}
        if self.projected_pred is not None:
            out["projected_deltas"] = self.projected_pred(x)
        return out

    @torch.no_grad()
    def init_projected_from_label_boxes(self) -> None:
        """Copy the label-box regressor into the projected-box one: both boxes start equal and
        the projected one learns the widening (the two targets differ by a few pixels)."""
        if self.projected_pred is None:
            raise ValueError("this box head has no projected-box regressor")
        self.projected_pred.weight.copy_(self.bbox_pred.weight)
        self.projected_pred.bias.copy_(self.bbox_pred.bias)


class KeypointHead(nn.Module):
    """``num_convs`` 3x3 convs (ReLU) on the left RoI features, a 2x2 stride-2 deconvolution to 6
    channels, summed over the height: (K, Ch, S, S) -> (K, 6, 2S)."""

    def __init__(self, in_channels: int, channels: int, num_convs: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for _ in range(num_convs):
            layers += [nn.Conv2d(c, channels, 3, padding=1), nn.ReLU(inplace=True)]
            c = channels
        self.convs = nn.Sequential(*layers)
        self.deconv = nn.ConvTranspose2d(c, 6, 2, stride=2)
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                nn.init.zeros_(m.bias)
        # the height sum adds 2S values: start from near-uniform softmaxes
        nn.init.normal_(self.deconv.weight, std=0.001)

    def forward(self, pooled_left: Tensor) -> Tensor:
        return self.deconv(self.convs(pooled_left)).sum(dim=2)


def keypoint_bins(u: Tensor, boxes: Tensor, num_bins: int) -> Tensor:
    """(K,) u and (K, 4) boxes -> (K,) int64 bin index (may fall outside 0..B-1)."""
    w = (boxes[:, 2] - boxes[:, 0]).clamp(min=1e-3)
    return torch.floor((u - boxes[:, 0]) / w * num_bins).to(torch.int64)


def decode_keypoints(logits: Tensor, boxes: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(K, 6, B) keypoint logits and (K, 4) left boxes -> keypoint_u (K,), keypoint_corner (K,)
    int64, boundary_u (K, 2): bin centres of the argmax bins; keypoint_score (K,): the softmax
    probability (over the 4B perspective bins) of the chosen one, which the 3D estimator gates on."""
    num, _, bins = logits.shape
    x1 = boxes[:, 0]
    w = boxes[:, 2] - boxes[:, 0]
    persp_logits = logits[:, :4, :].reshape(num, 4 * bins)
    score, persp = F.softmax(persp_logits, dim=1).max(dim=1)
    corner = torch.div(persp, bins, rounding_mode="floor")
    pbin = persp - corner * bins
    keypoint_u = x1 + (pbin.to(boxes.dtype) + 0.5) * w / bins
    bbin = logits[:, 4:, :].argmax(dim=2).to(boxes.dtype)  # (K, 2)
    boundary_u = x1[:, None] + (bbin + 0.5) * w[:, None] / bins
    return keypoint_u, corner, boundary_u, score


class StereoRoIHeads(nn.Module):
    """Sampling, the box and keypoint heads, their losses and the eval postprocessing.

    Args:
        box_roi_pool, box_head, keypoint_roi_pool, keypoint_head: the parts above.
        box_coder: :class:`StereoBoxCoder` (R-CNN deltas relative to the proposal's two boxes).
        dimension_priors: (C, 3) h w l metres per foreground class.
        fg_iou: a RoI pair is foreground when its left and its right box both have IoU >= this
            with the same GT; bg_iou_lo: background when that pair IoU is in [bg_iou_lo, fg_iou).
        batch_size_per_image, positive_fraction: RoI sampling.
        score_thresh, nms_iou, detections_per_image: eval postprocessing (NMS on left boxes).
        ignore_ioa: background RoIs inside ignored regions by more than this are not sampled.
        label_silhouette: (C, 4) for a box head trained on projected 3D boxes (config
            ``box_target="projected"``): the postprocess maps its final boxes to label-style boxes
            with these fractions (:func:`geometry.pipeline.silhouette.to_label_boxes`), the form every model
            outputs. None: the boxes are label-style already.
    """

    def __init__(self, box_roi_pool: MultiScaleRoIAlign, box_head: StereoBoxHead,
                 keypoint_roi_pool: MultiScaleRoIAlign, keypoint_head: KeypointHead,
                 box_coder: StereoBoxCoder, *, dimension_priors: Tensor, fg_iou: float, bg_iou_lo: float,
                 batch_size_per_image: int, positive_fraction: float, score_thresh: float, nms_iou: float,
                 detections_per_image: int, ignore_ioa: float, keypoint_bins: int,
                 label_silhouette: Tensor | None = None) -> None:
        super().__init__()
        self.box_roi_pool = box_roi_pool
        self.box_head = box_head
        self.keypoint_roi_pool = keypoint_roi_pool
        self.keypoint_head = keypoint_head
        self.box_coder = box_coder
        self.register_buffer("dimension_priors", torch.as_tensor(dimension_priors, dtype=torch.float32))
        self.fg_iou, self.bg_iou_lo = fg_iou, bg_iou_lo
        self.sampler = BalancedPositiveNegativeSampler(batch_size_per_image, positive_fraction)
        self.score_thresh, self.nms_iou = score_thresh, nms_iou
        self.detections_per_image = detections_per_image
        self.ignore_ioa = ignore_ioa
        self.num_bins = keypoint_bins
        self.maps_to_label_boxes = label_silhouette is not None
        # not persistent: it comes from the config, and state dicts stay those of label-box models
        self.register_buffer("label_silhouette", torch.zeros(len(dimension_priors), 4) if label_silhouette is None
                             else torch.as_tensor(label_silhouette, dtype=torch.float32).reshape(-1, 4),
                             persistent=False)

    @property
    def num_classes(self) -> int:
        return int(self.dimension_priors.shape[0])

    # ------------------------------------------------------------------------------------------
    def select_training_samples(self, proposals: list[StereoBoxes], targets: list[dict[str, Tensor]],
                                generator: torch.Generator | None = None):
        """Add the GT pairs to the proposals, match and sample. Returns per image the sampled
        RoIs (StereoBoxes), their labels (K,) int64 (0 = background) and matched GT index (K,)."""
        rois_out, labels_out, matched_out = [], [], []
        for props, t in zip(proposals, targets):
            gt = StereoBoxes(t["boxes_left"], t["boxes_right"])
            rois = StereoBoxes.cat([props, gt])
            if len(gt) > 0:
                pair_iou = torch.minimum(box_iou(gt.left, rois.left), box_iou(gt.right, rois.right))  # (G, K)
                best, matched = pair_iou.max(dim=0)
                labels = t["labels"][matched].clone()
            else:
                best = torch.zeros(len(rois), device=rois.left.device)
                matched = torch.zeros(len(rois), dtype=torch.int64, device=rois.left.device)
                labels = torch.zeros(len(rois), dtype=torch.int64, device=rois.left.device)
            fg = best >= self.fg_iou
            bg = (best < self.fg_iou) & (best >= self.bg_iou_lo)
            ignore = t.get("ignore_left")
            if ignore is not None and ignore.shape[0] > 0:
                bg &= ~(box_ioa(rois.left, ignore).max(dim=1).values > self.ignore_ioa)
            sample_labels = torch.full_like(labels, -1)
            sample_labels[bg] = 0
            sample_labels[fg] = 1
            pos, neg = self.sampler(sample_labels, generator)
            keep = torch.nonzero(pos | neg).flatten()
            labels = torch.where(pos, labels, torch.zeros_like(labels))
            rois_out.append(rois[keep])
            labels_out.append(labels[keep])
            matched_out.append(matched[keep])
        return rois_out, labels_out, matched_out

    def forward(self, feats_left: list[Tensor], feats_right: list[Tensor], proposals: list[StereoBoxes],
                image_size: tuple[int, int], targets: list[dict[str, Tensor]] | None = None,
                generator: torch.Generator | None = None) -> tuple[list[dict[str, Tensor]], dict[str, Tensor]]:
        if self.training:
            if targets is None:
                raise ValueError("targets are needed in training")
            rois, labels, matched = self.select_training_samples(proposals, targets, generator)
        else:
            rois = proposals
        left = [r.left for r in rois]
        pooled_l = self.box_roi_pool(feats_left, left)
        pooled_r = self.box_roi_pool(feats_right, [r.right for r in rois], left)
        # the RoI boxes as one tensor: for the training targets and the box-geometry branch only
        uses_boxes = self.box_head.geometry is not None
        all_rois = StereoBoxes.cat(rois) if self.training or uses_boxes else None
        preds = self.box_head(pooled_l, pooled_r, *((all_rois.left, all_rois.right) if uses_boxes else ()))
        if self.training:
            losses = self.box_losses(preds, all_rois, labels, matched, targets)
            losses["keypoints"] = self.keypoint_loss(feats_left, rois, labels, matched, targets)
            return [], losses
        return self.postprocess(preds, rois, feats_left, image_size), {}

    # ------------------------------------------------------------------------------------------
    def box_losses(self, preds: dict[str, Tensor], all_rois: StereoBoxes, labels: list[Tensor],
                   matched: list[Tensor], targets: list[dict[str, Tensor]]) -> dict[str, Tensor]:
        """``rcnn_cls`` CE over all sampled RoIs (``all_rois``: every image's, concatenated in
        image order); ``rcnn_box`` smooth L1 of the class's six deltas over foreground RoIs /
        number sampled; ``dimensions`` and ``viewpoint`` smooth L1 means over foreground RoIs only
        (the original also trained them on background: a bug)."""
        lab = torch.cat(labels)
        # GT fields of the foreground RoIs, image by image (an image may have no GT at all)
        fg_per_image = [torch.nonzero(l > 0).flatten() for l in labels]
        def gt_field(key: str) -> Tensor:
            return torch.cat([t[key][m[f]] for t, m, f in zip(targets, matched, fg_per_image)])
        num = max(1, lab.shape[0])
        cls_loss = F.cross_entropy(preds["class_logits"], lab, reduction="sum") / num
        fg = torch.nonzero(lab > 0).flatten()
        cls_idx = lab[fg] - 1
        zero = preds["class_logits"].sum() * 0.0
        if fg.numel() == 0:
            return {"rcnn_cls": cls_loss, "rcnn_box": zero, "dimensions": zero, "viewpoint": zero,
                    **({"rcnn_box_projected": zero} if "projected_deltas" in preds else {})}
        def regression_loss(pred_key: str, gt_left: str, gt_right: str) -> Tensor:
            deltas = preds[pred_key].reshape(-1, self.num_classes, 6)[fg, cls_idx]
            reg = self.box_coder.encode(all_rois.left[fg], all_rois.right[fg], gt_field(gt_left), gt_field(gt_right))
            return F.smooth_l1_loss(deltas, reg, beta=1.0, reduction="sum") / num

        box_loss = regression_loss("box_deltas", "boxes_left", "boxes_right")
        extra = ({"rcnn_box_projected": regression_loss("projected_deltas", "projected_left", "projected_right")}
                 if "projected_deltas" in preds else {})
        gt_dim, gt_alpha = gt_field("dimensions"), gt_field("alpha")
        dims = preds["dim_deltas"].reshape(-1, self.num_classes, 3)[fg, cls_idx]
        dim_target = torch.log(gt_dim.clamp(min=1e-3) / self.dimension_priors[cls_idx])
        dim_loss = F.smooth_l1_loss(dims, dim_target, beta=1.0 / 9, reduction="mean")
        vp = preds["viewpoint"].reshape(-1, self.num_classes, 2)[fg, cls_idx]
        vp_target = torch.stack([torch.sin(gt_alpha), torch.cos(gt_alpha)], dim=1)
        vp_loss = F.smooth_l1_loss(vp, vp_target, beta=1.0 / 9, reduction="mean")
        return {"rcnn_cls": cls_loss, "rcnn_box": box_loss, "dimensions": dim_loss, "viewpoint": vp_loss, **extra}

    def keypoint_loss(self, feats_left: list[Tensor], rois: list[StereoBoxes], labels: list[Tensor],
                      matched: list[Tensor], targets: list[dict[str, Tensor]]) -> Tensor:
        """Mean CE of the perspective keypoint (over 4B; RoIs whose GT has a corner inside the RoI)
        plus the mean CE of the two boundary keypoints (bins clamped to the RoI)."""
        fg_boxes, corner, ku, bu = [], [], [], []
        for r, lab, m, t in zip(rois, labels, matched, targets):
            fg = torch.nonzero(lab > 0).flatten()
            fg_boxes.append(r.left[fg])
            corner.append(t["keypoint_corner"][m[fg]])
            ku.append(t["keypoint_u"][m[fg]])
            bu.append(t["boundary_u"][m[fg]])
        boxes = torch.cat(fg_boxes)
        logits_dummy = sum(p.sum() for p in self.keypoint_head.parameters()) * 0.0
        if boxes.shape[0] == 0:
            return logits_dummy
        logits = self.keypoint_head(self.keypoint_roi_pool(feats_left, fg_boxes))  # (K, 6, B)
        bins = self.num_bins
        corner, ku, bu = torch.cat(corner), torch.cat(ku), torch.cat(bu)
        pbin = keypoint_bins(ku, boxes, bins)
        valid = (corner >= 0) & (pbin >= 0) & (pbin < bins)
        loss = logits_dummy
        if bool(valid.any()):
            target = corner[valid] * bins + pbin[valid]
            loss = loss + F.cross_entropy(logits[valid, :4, :].reshape(-1, 4 * bins), target)
        for j in range(2):
            b = keypoint_bins(bu[:, j], boxes, bins).clamp(0, bins - 1)
            loss = loss + 0.5 * F.cross_entropy(logits[:, 4 + j, :], b)
        return loss

    # ------------------------------------------------------------------------------------------
    def postprocess(self, preds: dict[str, Tensor], proposals: list[StereoBoxes], feats_left: list[Tensor],
                    image_size: tuple[int, int]) -> list[dict[str, Tensor]]:
        """Per image: decoded detections after score threshold + NMS on the left boxes, with the
        keypoint head run on the kept left boxes. Traceable: no value-dependent Python branches."""
        probs = F.softmax(preds["class_logits"], dim=1)
        counts = [len(p) for p in proposals]
        C = self.num_classes
        box_deltas = preds["box_deltas"].reshape(-1, C, 6)
        dims_all = preds["dim_deltas"].reshape(-1, C, 3)
        vp_all = preds["viewpoint"].reshape(-1, C, 2)
        projected = preds.get("projected_deltas")
        projected_all = projected.reshape(-1, C, 6) if projected is not None else None
        results = []
        start = 0
        for props, n in zip(proposals, counts):
            sl = slice(start, start + n)
            start += n
            per_class = []
            for c in range(C):
                left, right = self.box_coder.decode(props.left, props.right, box_deltas[sl, c])
                left, right = clip_boxes(left, image_size), clip_boxes(right, image_size)
                scores = probs[sl, c + 1]
                keep = nms(left, scores, self.nms_iou, self.score_thresh, self.detections_per_image)
                dims = self.dimension_priors[c] * torch.exp(dims_all[sl, c][keep])
                vp = vp_all[sl, c][keep]
                det_c = {"scores": scores[keep], "labels": torch.full_like(keep, c + 1),
                         "boxes_left": left[keep], "boxes_right": right[keep], "dimensions": dims,
                         "alpha": torch.atan2(vp[:, 0], vp[:, 1])}
                if projected_all is not None:
                    # the same kept RoIs, decoded with the projected-box regressor
                    p_left, p_right = self.box_coder.decode(props.left[keep], props.right[keep],
                                                            projected_all[sl, c][keep])
                    det_c["projected_boxes_left"] = clip_boxes(p_left, image_size)
                    det_c["projected_boxes_right"] = clip_boxes(p_right, image_size)
                per_class.append(det_c)
            det = {k: torch.cat([p[k] for p in per_class]) for k in per_class[0]}
            if C > 1:
                order = det["scores"].argsort(descending=True)[: self.detections_per_image]
                det = {k: v[order] for k, v in det.items()}
            results.append(det)
        kp_logits = self.keypoint_head(self.keypoint_roi_pool(feats_left, [d["boxes_left"] for d in results]))
        start = 0
        for det in results:
            n = det["scores"].shape[0]
            ku, kc, bu, ks = decode_keypoints(kp_logits[start:start + n], det["boxes_left"])
            start += n
            det["keypoint_u"], det["keypoint_corner"], det["boundary_u"], det["keypoint_score"] = ku, kc, bu, ks
            for key in ("projected_boxes_left", "projected_boxes_right"):
                if key in det:
                    det[key] = det.pop(key)  # after the keypoints: the order of OUTPUT_NAMES
            if self.maps_to_label_boxes:
                # keypoints were read on the projected boxes the head was trained on; the outputs
                # are label-style like every model's
                sil = self.label_silhouette[det["labels"] - 1]
                det["boxes_left"] = to_label_boxes(det["boxes_left"], sil)
                det["boxes_right"] = to_label_boxes(det["boxes_right"], sil)
        return results


def to_label_boxes(boxes: Tensor, silhouette: Tensor) -> Tensor:
    """(K, 4) projected boxes and (K, 4) per-row fractions (left, top, right, bottom) -> label-style
    boxes (torch twin of :func:`geometry.pipeline.silhouette.to_label_boxes`; tests compare the two)."""
    w = boxes[:, 2] - boxes[:, 0]
    h = boxes[:, 3] - boxes[:, 1]
    return torch.stack([boxes[:, 0] + silhouette[:, 0] * w, boxes[:, 1] + silhouette[:, 1] * h,
                        boxes[:, 2] - silhouette[:, 2] * w, boxes[:, 3] - silhouette[:, 3] * h], dim=1)


def dimension_prior_tensor(priors: tuple[tuple[float, float, float], ...]) -> Tensor:
    return torch.tensor(priors, dtype=torch.float32).reshape(-1, 3)


__all__ = ["MultiScaleRoIAlign", "StereoBoxHead", "box_geometry_features", "KeypointHead", "StereoRoIHeads", "decode_keypoints",
           "keypoint_bins", "dimension_prior_tensor"]
