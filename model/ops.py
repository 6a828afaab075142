"""RoIAlign and NMS as torch custom ops (namespace ``stereo_rcnn``), with torch implementations.

Both ops are opaque nodes in an exported graph; ``export/onnx_ops.py`` lowers them to the ONNX
``RoiAlign`` (opset 18, ``coordinate_transformation_mode="half_pixel"``, ``mode="avg"``) and
``NonMaxSuppression`` operators. The torch implementations reproduce those ONNX semantics exactly
(as implemented by onnxruntime), so that PyTorch and onnxruntime give the same detections:

- ``roi_align``: a RoI ``(x1, y1, x2, y2)`` in input pixels maps to feature coordinates by
  ``x * spatial_scale - 0.5`` when ``aligned`` (half-pixel), bins are ``roi_size / output_size``,
  ``sampling_ratio`` x ``sampling_ratio`` bilinear samples per bin are averaged; a sample farther than
  one pixel outside the map contributes 0, one within a pixel of the border is clamped to it.
- ``nms``: greedy by decreasing score (ties: lower index first), boxes with ``score <= score_threshold``
  dropped, a box suppressed when its IoU with a kept box is ``> iou_threshold`` (areas without the
  +1), at most ``max_output`` kept.

RoIAlign is differentiable with respect to the features (not the RoIs, as in torchvision).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["roi_align", "nms", "nms_kept_by_both"]


# ----------------------------------------------------------------------------------------------
# RoIAlign
# ----------------------------------------------------------------------------------------------

def _sample_coords(start: Tensor, size: Tensor, num_bins: int, sampling_ratio: int,
                   extent: int) -> tuple[Tensor, Tensor]:
    """Sample positions along one axis for every RoI.

    start, size: (K,) feature-map pixels (RoI start and extent on this axis).
    Returns coords (K, num_bins * sampling_ratio), feature pixels, clamped into [0, extent - 1],
    and valid (K, num_bins * sampling_ratio) bool: False where the sample lies more than one
    pixel outside the map (such samples contribute 0, as in ONNX RoiAlign).
    """
    bin_size = size / num_bins                                                     # (K,)
    # sample (bin p, sub-sample i) at start + p * bin + (i + 0.5) * bin / sampling_ratio, the
    # same arithmetic as onnxruntime, so both round alike
    bins = torch.arange(num_bins, device=start.device, dtype=start.dtype)
    subs = (torch.arange(sampling_ratio, device=start.device, dtype=start.dtype) + 0.5)
    coords = (start[:, None, None] + bins[None, :, None] * bin_size[:, None, None]
              + subs[None, None, :] * bin_size[:, None, None] / sampling_ratio)
    coords = coords.reshape(start.shape[0], num_bins * sampling_ratio)
    valid = (coords >= -1.0) & (coords <= float(extent))
    return coords.clamp(0.0, float(extent - 1)), valid


def _sampling_grid(features: Tensor, rois: Tensor, output_h: int, output_w: int, spatial_scale: float,
                   sampling_ratio: int, aligned: bool) -> tuple[Tensor, Tensor, Tensor]:
    """The bilinear sample positions of all RoIs, as one grid_sample grid.

    Returns grid (1, K * Sh, Sw, 2) normalised for ``align_corners=True`` (Sh = output_h *
    sampling_ratio, Sw = output_w * sampling_ratio), mask (K, 1, Sh, Sw) 0/1 (samples far outside
    the map count as 0) and batch_idx (K,) int64.
    """
    _, _, height, width = features.shape
    num_rois = rois.shape[0]
    rois = rois.to(features.dtype)
    offset = 0.5 if aligned else 0.0
    x1 = rois[:, 1] * spatial_scale - offset
    y1 = rois[:, 2] * spatial_scale - offset
    roi_w = rois[:, 3] * spatial_scale - offset - x1
    roi_h = rois[:, 4] * spatial_scale - offset - y1
    if not aligned:  # legacy mode: RoIs at least one pixel wide
        roi_w = roi_w.clamp(min=1.0)
        roi_h = roi_h.clamp(min=1.0)
    xs, valid_x = _sample_coords(x1, roi_w, output_w, sampling_ratio, width)   # (K, Sw)
    ys, valid_y = _sample_coords(y1, roi_h, output_h, sampling_ratio, height)  # (K, Sh)
    num_sh, num_sw = ys.shape[1], xs.shape[1]
    # grid_sample with align_corners=True maps -1..1 to pixel centres 0..extent-1; the clamp in
    # _sample_coords plus border padding reproduce RoIAlign's interpolation at the map's edges.
    xn = xs * (2.0 / max(width - 1, 1)) - 1.0
    yn = ys * (2.0 / max(height - 1, 1)) - 1.0
    grid = torch.stack((xn[:, None, :].expand(num_rois, num_sh, num_sw),
                        yn[:, :, None].expand(num_rois, num_sh, num_sw)), dim=-1)
    # all RoIs of one image as one tall grid, so that the features are never copied per RoI
    grid = grid.reshape(1, num_rois * num_sh, num_sw, 2)
    mask = (valid_y[:, :, None] & valid_x[:, None, :]).to(features.dtype)[:, None]
    return grid, mask, rois[:, 0].round().long()


def _roi_align_forward(features: Tensor, rois: Tensor, output_h: int, output_w: int,
                       spatial_scale: float, sampling_ratio: int, aligned: bool) -> Tensor:
    """RoIAlign with plain torch ops; see :func:`roi_align` for the arguments."""
    batch, channels, _, _ = features.shape
    num_rois = rois.shape[0]
    if num_rois == 0:
        return features.new_zeros((0, channels, output_h, output_w))
    grid, mask, batch_idx = _sampling_grid(features, rois, output_h, output_w, spatial_scale,
                                           sampling_ratio, aligned)
    num_sh, num_sw = output_h * sampling_ratio, output_w * sampling_ratio
    # mask as (1, 1, K*Sh, Sw): it multiplies the tall sampled map without a permute
    mask_tall = mask.reshape(1, 1, num_rois * num_sh, num_sw)
    pooled = None
    for b in range(batch):  # loop over images; a RoI takes the samples of its own image
        sampled = F.grid_sample(features[b:b + 1], grid, mode="bilinear", padding_mode="border",
                                align_corners=True)                       # (1, C, K*Sh, Sw)
        # Sh is a multiple of sampling_ratio, so pooling the tall map never mixes two RoIs
        pooled_b = F.avg_pool2d(sampled * mask_tall, kernel_size=sampling_ratio,
                                stride=sampling_ratio)                    # (1, C, K*oh, ow)
        if batch > 1:
            pick = (batch_idx == b).to(features.dtype).repeat_interleave(output_h)
            pooled_b = pooled_b * pick[None, None, :, None]
        pooled = pooled_b if pooled is None else pooled + pooled_b
    return pooled.reshape(channels, num_rois, output_h, output_w).permute(1, 0, 2, 3)


def _roi_align_features_grad(grad_output: Tensor, features: Tensor, rois: Tensor, output_h: int,
                             output_w: int, spatial_scale: float, sampling_ratio: int,
                             aligned: bool) -> Tensor:
    """d(sum(grad_output * roi_align(features, ...))) / d features, written out (no autograd:
    custom-op kernels run below the autograd dispatch key)."""
    batch, channels, _, _ = features.shape
    num_rois = rois.shape[0]
    if num_rois == 0:
        return torch.zeros_like(features)
    grid, mask, batch_idx = _sampling_grid(features, rois, output_h, output_w, spatial_scale,
                                           sampling_ratio, aligned)
    num_sh, num_sw = output_h * sampling_ratio, output_w * sampling_ratio
    mask_tall = mask.reshape(1, 1, num_rois * num_sh, num_sw)
    # (K, C, oh, ow) -> the tall layout of the forward, (1, C, K*oh, ow)
    grad_tall = grad_output.permute(1, 0, 2, 3).reshape(1, channels, num_rois * output_h, output_w)
    # average pooling spreads each bin's gradient evenly over its samples
    grad_samples = grad_tall.repeat_interleave(sampling_ratio, dim=2).repeat_interleave(
        sampling_ratio, dim=3) * (mask_tall / float(sampling_ratio * sampling_ratio))
    grads = []
    for b in range(batch):
        g = grad_samples
        if batch > 1:
            pick = (batch_idx == b).to(features.dtype).repeat_interleave(num_sh)
            g = g * pick[None, None, :, None]
        # interpolation_mode 0 = bilinear, padding_mode 1 = border, as in the forward
        grad_b, _ = torch.ops.aten.grid_sampler_2d_backward(
            g.contiguous(), features[b:b + 1].contiguous(), grid, 0, 1, True, [True, False])
        grads.append(grad_b)
    return torch.cat(grads, dim=0)


@torch.library.custom_op("stereo_rcnn::roi_align", mutates_args=())
def _roi_align_op(features: Tensor, rois: Tensor, output_h: int, output_w: int,
                  spatial_scale: float, sampling_ratio: int, aligned: bool) -> Tensor:
    return _roi_align_forward(features, rois, output_h, output_w, spatial_scale, sampling_ratio,
                              aligned).contiguous()


@_roi_align_op.register_fake
def _(features, rois, output_h, output_w, spatial_scale, sampling_ratio, aligned):
    return features.new_empty((rois.shape[0], features.shape[1], output_h, output_w))


@torch.library.custom_op("stereo_rcnn::roi_align_backward", mutates_args=())
def _roi_align_backward_op(grad_output: Tensor, features: Tensor, rois: Tensor, output_h: int,
                           output_w: int, spatial_scale: float, sampling_ratio: int,
                           aligned: bool) -> Tensor:
    """Gradient of roi_align with respect to the features: (B, C, H, W)."""
    return _roi_align_features_grad(grad_output, features, rois, output_h, output_w, spatial_scale,
                                    sampling_ratio, aligned).contiguous()


@_roi_align_backward_op.register_fake
def _(grad_output, features, rois, output_h, output_w, spatial_scale, sampling_ratio, aligned):
    return torch.empty_like(features)


def _roi_align_setup_context(ctx, inputs, output) -> None:
    features, rois, output_h, output_w, spatial_scale, sampling_ratio, aligned = inputs
    ctx.save_for_backward(features, rois)
    ctx.params = (output_h, output_w, spatial_scale, sampling_ratio, aligned)


def _roi_align_backward(ctx, grad_output):
    features, rois = ctx.saved_tensors
    grad = None
    if ctx.needs_input_grad[0]:
        grad = _roi_align_backward_op(grad_output.to(features.dtype).contiguous(), features, rois, *ctx.params)
    return grad, None, None, None, None, None, None


_roi_align_op.register_autograd(_roi_align_backward, setup_context=_roi_align_setup_context)


def roi_align(features: Tensor, rois: Tensor, output_size: int | tuple[int, int],
              spatial_scale: float, sampling_ratio: int, aligned: bool = True) -> Tensor:
    """RoIAlign (``avg`` pooling), the same numbers as ONNX ``RoiAlign`` opset 16+ (half-pixel).

    features: (B, C, H, W) float feature map (B is 1 in this project).
    rois: (K, 5) float, ``(batch_idx, x1, y1, x2, y2)`` in input-image pixels; K may be 0.
    output_size: ``oh`` or ``(oh, ow)`` bins.
    spatial_scale: feature pixels per input pixel (1 / stride).
    sampling_ratio: bilinear samples per bin along each axis (>= 1; the adaptive 0 is not supported
        because its sample count depends on each RoI's size).
    aligned: True = half-pixel coordinates (ONNX ``coordinate_transformation_mode="half_pixel"``).
    Returns (K, C, oh, ow), features' dtype (float32 for bfloat16/float16 features).
    """
    if isinstance(output_size, int):
        output_size = (output_size, output_size)
    output_h, output_w = (int(s) for s in output_size)
    if features.dim() != 4:
        raise ValueError(f"roi_align: features must be (B, C, H, W), got {tuple(features.shape)}")
    if rois.dim() != 2 or rois.shape[1] != 5:
        raise ValueError(f"roi_align: rois must be (K, 5), got {tuple(rois.shape)}")
    if int(sampling_ratio) < 1:
        raise ValueError(f"roi_align: sampling_ratio must be >= 1, got {sampling_ratio}")
    if output_h < 1 or output_w < 1:
        raise ValueError(f"roi_align: output_size must be positive, got {output_size}")
    if features.dtype in (torch.bfloat16, torch.float16):
        # sample positions and bilinear weights in float32: bfloat16's 8-bit mantissa puts a
        # sample at x = 150 feature pixels up to half a pixel off
        features = features.float()
    args = (features, rois.to(features.dtype), output_h, output_w, float(spatial_scale), int(sampling_ratio),
            bool(aligned))
    if torch.is_autocast_enabled(features.device.type):
        # autocast would run grid_sample in float32 but leave the backward's gradient in bfloat16
        with torch.autocast(device_type=features.device.type, enabled=False):
            return _roi_align_op(*args)
    return _roi_align_op(*args)


# ----------------------------------------------------------------------------------------------
# NMS
# ----------------------------------------------------------------------------------------------

def _candidates(scores: np.ndarray, score_threshold: float) -> np.ndarray:
    """Indices of the boxes with score > threshold, by decreasing score, ties by lower index
    (as onnxruntime's priority queue)."""
    candidates = np.flatnonzero(scores > score_threshold)
    return candidates[np.argsort(-scores[candidates], kind="stable")]


class _GreedyNMS:
    """Greedy NMS over boxes already in priority order, decided one block of boxes at a time.

    Whether a box is kept depends only on the boxes before it, so a prefix of the order can be
    decided without looking at the rest (a caller may stop early). Each block costs a handful of
    numpy operations: the IoU of the block with the boxes kept so far (any one above the threshold
    suppresses) and with itself, whose strictly upper triangle is resolved by the fixed-point
    iteration ``keep_i = not pre_i and no kept j < i suppresses i``. Each iteration fixes at least
    the next box of the block, and a fixed point solves that triangular system, whose solution is
    unique: the greedy result. The IoU arithmetic is the float64 formula of the one-box-at-a-time
    loop it replaces, element for element, so the result is the same to the last bit.
    """

    def __init__(self, boxes: np.ndarray, iou_threshold: float) -> None:
        b = boxes.astype(np.float64)
        # onnxruntime accepts either corner order; normalise to min/max corners
        self.x1 = np.minimum(b[:, 0], b[:, 2]); self.x2 = np.maximum(b[:, 0], b[:, 2])
        self.y1 = np.minimum(b[:, 1], b[:, 3]); self.y2 = np.maximum(b[:, 1], b[:, 3])
        self.area = (self.x2 - self.x1) * (self.y2 - self.y1)
        self.iou_threshold = iou_threshold
        self.kept = np.zeros(0, dtype=np.int64)   # positions in the order, increasing

    def _suppresses(self, rows: np.ndarray, cols: slice) -> np.ndarray:
        """(len(rows), len(cols)) bool: IoU(box r, box c) > threshold."""
        iw = np.minimum(self.x2[rows, None], self.x2[None, cols]) - np.maximum(self.x1[rows, None], self.x1[None, cols])
        ih = np.minimum(self.y2[rows, None], self.y2[None, cols]) - np.maximum(self.y1[rows, None], self.y1[None, cols])
        inter = np.where((iw > 0) & (ih > 0), iw * ih, 0.0)
        area_r, area_c = self.area[rows, None], self.area[None, cols]
        union = area_r + area_c - inter
        ok = (inter > 0) & (area_r > 0) & (area_c > 0) & (union > 0)
        iou = np.where(ok, inter / np.where(union > 0, union, 1.0), 0.0)
        return iou > self.iou_threshold

    def decide(self, start: int, stop: int) -> np.ndarray:
        """Keep mask (stop - start,) of positions start..stop-1; blocks must come in order."""
        cols = slice(start, stop)
        pre = np.zeros(stop - start, dtype=bool)
        if self.kept.size:
            pre = self._suppresses(self.kept, cols).any(axis=0)
        inner = np.triu(self._suppresses(np.arange(start, stop), cols), k=1)
        keep = ~pre
        while True:
            new = ~pre & ~inner[keep].any(axis=0)
            if np.array_equal(new, keep):
                break
            keep = new
        self.kept = np.concatenate([self.kept, np.arange(start, stop)[keep]])
        return keep


_NMS_BLOCK = 256


def _nms_numpy(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float, score_threshold: float,
               max_output: int) -> np.ndarray:
    """Greedy NMS; boxes (N, 4) x1 y1 x2 y2, scores (N,). Returns kept indices (M,) int64."""
    order = _candidates(scores, score_threshold)
    if order.size == 0 or max_output <= 0:
        return np.zeros(0, dtype=np.int64)
    greedy = _GreedyNMS(boxes[order], iou_threshold)
    for start in range(0, order.size, _NMS_BLOCK):
        greedy.decide(start, min(order.size, start + _NMS_BLOCK))
        if greedy.kept.size >= max_output:
            break
    return order[greedy.kept[:max_output]].astype(np.int64)


def nms_kept_by_both(boxes_left: Tensor, boxes_right: Tensor, scores: Tensor, iou_threshold: float,
                     score_threshold: float, max_output: int) -> Tensor:
    """The first ``max_output`` boxes (by decreasing score) that both greedy NMS runs keep, the
    one on ``boxes_left`` and the one on ``boxes_right`` (same scores): the same indices as
    intersecting two full :func:`nms` results, but the two runs stop together as soon as enough
    pairs survive. Eager only (not an op: the training path, never exported)."""
    sc = scores.detach().cpu().float().numpy()
    order = _candidates(sc, np.float32(score_threshold))
    if order.size == 0 or max_output <= 0:
        return torch.zeros(0, dtype=torch.int64, device=scores.device)
    thr = np.float32(iou_threshold)
    runs = [_GreedyNMS(b.detach().cpu().float().numpy()[order], thr) for b in (boxes_left, boxes_right)]
    both: list[np.ndarray] = []
    count = 0
    for start in range(0, order.size, _NMS_BLOCK):
        stop = min(order.size, start + _NMS_BLOCK)
        keep = runs[0].decide(start, stop) & runs[1].decide(start, stop)
        both.append(order[start:stop][keep])
        count += int(keep.sum())
        if count >= max_output:
            break
    kept = np.concatenate(both)[:max_output].astype(np.int64)
    return torch.from_numpy(kept).to(scores.device)


@torch.library.custom_op("stereo_rcnn::nms", mutates_args=())
def _nms_op(boxes: Tensor, scores: Tensor, iou_threshold: float, score_threshold: float,
            max_output: int) -> Tensor:
    # float32 in numpy, as onnxruntime compares float32 scores/thresholds
    keep = _nms_numpy(boxes.detach().cpu().float().numpy(), scores.detach().cpu().float().numpy(),
                      np.float32(iou_threshold), np.float32(score_threshold), max_output)
    return torch.from_numpy(keep).to(boxes.device)


@_nms_op.register_fake
def _(boxes, scores, iou_threshold, score_threshold, max_output):
    ctx = torch.library.get_ctx()
    num_kept = ctx.new_dynamic_size()
    return boxes.new_empty((num_kept,), dtype=torch.int64)


def nms(boxes: Tensor, scores: Tensor, iou_threshold: float, score_threshold: float,
        max_output: int) -> Tensor:
    """Greedy non-maximum suppression, the same result as ONNX ``NonMaxSuppression``.

    boxes: (N, 4) float, x1 y1 x2 y2 (pixels); N may be 0.
    scores: (N,) float.
    iou_threshold: a box is suppressed by a kept one when their IoU is > this.
    score_threshold: only boxes with score > this are considered.
    max_output: at most this many indices are returned.
    Returns (M,) int64 indices into ``boxes``, by decreasing score, M <= max_output.
    """
    if boxes.dim() != 2 or boxes.shape[1] != 4:
        raise ValueError(f"nms: boxes must be (N, 4), got {tuple(boxes.shape)}")
    if scores.dim() != 1 or scores.shape[0] != boxes.shape[0]:
        raise ValueError(f"nms: scores must be (N,) with N = {boxes.shape[0]}, got {tuple(scores.shape)}")
    return _nms_op(boxes, scores, float(iou_threshold), float(score_threshold), int(max_output))
