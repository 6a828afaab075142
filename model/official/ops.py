"""The released network's box arithmetic and RoIAlign, as plain (exportable) torch ops.

Every function reproduces one piece of HKUST-Aerial-Robotics/Stereo-RCNN (read, not copied; the
file each one follows is named). Box convention of the release: x1 y1 x2 y2 in network-input
pixels with *inclusive* ends, so a box is ``x2 - x1 + 1`` wide.
"""

from __future__ import annotations

import torch
from torch import Tensor


def level_anchors(height: int, width: int, stride: int, size: float, ratios_hw: tuple[float, ...],
                  dtype=torch.float32, device=None) -> Tensor:
    """(H * W * A, 4) anchors of one level, ordered (y, x, a) (lib/model/rpn/generate_anchors.py,
    ``generate_anchors_single_pyramid``): centres at (x * stride, y * stride) (no half-cell
    offset), side ``size`` (sqrt of the area), corners at centre -+ half the size (no -1)."""
    r = torch.tensor(ratios_hw, dtype=torch.float64)
    # the release enumerates w / h ratios: w = s * sqrt(r_wh) = s / sqrt(r_hw)
    ws = (size / torch.sqrt(r)).to(dtype)
    hs = (size * torch.sqrt(r)).to(dtype)
    ys = torch.arange(height, dtype=dtype, device=device) * stride
    xs = torch.arange(width, dtype=dtype, device=device) * stride
    cy, cx = torch.meshgrid(ys, xs, indexing="ij")
    cx = cx.reshape(-1, 1)
    cy = cy.reshape(-1, 1)
    ws, hs = ws.to(device).reshape(1, -1), hs.to(device).reshape(1, -1)
    return torch.stack([cx - 0.5 * ws, cy - 0.5 * hs, cx + 0.5 * ws, cy + 0.5 * hs], dim=-1).reshape(-1, 4)


def decode_boxes(ref: Tensor, dx: Tensor, dy: Tensor, dw: Tensor, dh: Tensor) -> Tensor:
    """``bbox_transform_inv`` of lib/model/rpn/bbox_transform.py for (K, 4) references and (K,)
    deltas: inclusive widths, centre ``x1 + 0.5 w``, result corners at centre -+ 0.5 w (no clamp
    of the exponent)."""
    w = ref[:, 2] - ref[:, 0] + 1.0
    h = ref[:, 3] - ref[:, 1] + 1.0
    cx = ref[:, 0] + 0.5 * w
    cy = ref[:, 1] + 0.5 * h
    pcx = dx * w + cx
    pcy = dy * h + cy
    pw = torch.exp(dw) * w
    ph = torch.exp(dh) * h
    return torch.stack([pcx - 0.5 * pw, pcy - 0.5 * ph, pcx + 0.5 * pw, pcy + 0.5 * ph], dim=1)


def decode_stereo(ref_left: Tensor, ref_right: Tensor, deltas: Tensor,
                  stds: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)) -> tuple[Tensor, Tensor]:
    """(K, 6) deltas in the release's order ``[dx_l, dy, dw_l, dh, dx_r, dw_r]`` (times ``stds`` of
    (x, y, w, h)) -> left and right (K, 4) boxes; the right box shares dy and dh."""
    sx, sy, sw, sh = stds
    dy, dh = deltas[:, 1] * sy, deltas[:, 3] * sh
    left = decode_boxes(ref_left, deltas[:, 0] * sx, dy, deltas[:, 2] * sw, dh)
    right = decode_boxes(ref_right, deltas[:, 4] * sx, dy, deltas[:, 5] * sw, dh)
    return left, right


def clip_inclusive(boxes: Tensor, height, width) -> Tensor:
    """``clip_boxes``: x to [0, W - 1], y to [0, H - 1]."""
    x = boxes[:, 0::2].clamp(min=0.0).clamp(max=width - 1)
    y = boxes[:, 1::2].clamp(min=0.0).clamp(max=height - 1)
    return torch.stack([x[:, 0], y[:, 0], x[:, 1], y[:, 1]], dim=1)


def inclusive_to_continuous(boxes: Tensor) -> Tensor:
    """x2 + 1, y2 + 1: the standard IoU of these boxes is the release's "+1" IoU of the
    originals, so the project's NMS (ONNX NonMaxSuppression semantics) reproduces its nms."""
    return torch.cat([boxes[:, :2], boxes[:, 2:] + 1.0], dim=1)


def roi_levels(boxes: Tensor) -> Tensor:
    """``PyramidRoI_Feat`` of lib/model/stereo_rcnn/stereo_rcnn.py: level
    ``round(ln(sqrt(h w) / 224) + 4)`` clamped to 2..5 (the natural log, as released), with
    inclusive h, w. Returns (K,) int64 index 0..3 (0 = P2)."""
    h = boxes[:, 3] - boxes[:, 1] + 1
    w = boxes[:, 2] - boxes[:, 0] + 1
    level = torch.round(torch.log(torch.sqrt(h * w) / 224.0) + 4)
    return (level.clamp(min=2, max=5) - 2).to(torch.int64)


def release_roi_align(feat: Tensor, boxes: Tensor, pooled: int, scale) -> Tensor:
    """``RoIAlignAvg(pooled, pooled)`` of lib/model/roi_align (CUDA kernel ``ROIAlignForward``,
    then a 2x2 stride-1 average pool) on one image's (C, H, W) map for (K, 4) boxes.

    The kernel samples a (P+1) x (P+1) grid at ``start + i * (end - start + 1) / P`` (the +1 in
    feature pixels), interpolates from the 4 pixels at ``min(floor(.), size - 2)`` (so the last
    row and column are extrapolated, not clamped) and gives 0 outside [0, size). ``scale`` is the
    release's ``feature height / image height``, not 1 / stride.
    Returns (K, C, P, P).
    """
    channels, height, width = feat.shape
    n = pooled + 1
    x1, y1, x2, y2 = (boxes[:, i] * scale for i in range(4))
    roi_w = (x2 - x1 + 1.0).clamp(min=0.0)
    roi_h = (y2 - y1 + 1.0).clamp(min=0.0)
    steps = torch.arange(n, dtype=feat.dtype, device=feat.device)
    hs = steps[None, :] * (roi_h / pooled)[:, None] + y1[:, None]   # (K, n)
    ws = steps[None, :] * (roi_w / pooled)[:, None] + x1[:, None]   # (K, n)
    h0 = torch.floor(hs).clamp(max=height - 2)
    w0 = torch.floor(ws).clamp(max=width - 2)
    hr, wr = hs - h0, ws - w0
    inside_h = (hs >= 0) & (hs < height)
    inside_w = (ws >= 0) & (ws < width)
    # outside samples read a valid pixel and are zeroed below
    h0i = h0.clamp(min=0, max=height - 2).to(torch.int64)
    w0i = w0.clamp(min=0, max=width - 2).to(torch.int64)
    flat = feat.reshape(channels, -1)
    k = boxes.shape[0]

    def gather(hi: Tensor, wi: Tensor) -> Tensor:
        idx = (hi[:, :, None] * width + wi[:, None, :]).reshape(1, -1)           # (1, K n n)
        return flat.index_select(1, idx.reshape(-1)).reshape(channels, k, n, n)

    a, b = (1.0 - hr)[:, :, None], hr[:, :, None]
    c, d = (1.0 - wr)[:, None, :], wr[:, None, :]
    val = (gather(h0i, w0i) * (a * c) + gather(h0i, w0i + 1) * (a * d)
           + gather(h0i + 1, w0i) * (b * c) + gather(h0i + 1, w0i + 1) * (b * d))
    mask = (inside_h[:, :, None] & inside_w[:, None, :]).to(feat.dtype)
    val = (val * mask).permute(1, 0, 2, 3)                                          # (K, C, n, n)
    return torch.nn.functional.avg_pool2d(val, kernel_size=2, stride=1)


def pyramid_roi_align(feats: list[Tensor], boxes: Tensor, image_height, pooled: int) -> Tensor:
    """Pool (K, 4) boxes of image 0 on P2..P5, each box on its own :func:`roi_levels` level only:
    the boxes are split by level (``nonzero``: ONNX ``NonZero`` + ``Gather``; a level may have
    none), pooled level by level and written into their rows. The same numbers as pooling every
    box on every level and keeping one by a one-hot weight, at a quarter of the work.
    Returns (K, C, P, P)."""
    levels = roi_levels(boxes)
    out = feats[0].new_zeros((boxes.shape[0], feats[0].shape[1], pooled, pooled))
    for lvl, feat in enumerate(feats):
        idx = torch.nonzero(levels == lvl).flatten()
        # written in place (ONNX ScatterND), not concatenated: torch.export bounds a sum of
        # data-dependent sizes by 2**65, which ONNX's int64 cannot hold
        out = out.index_put((idx,), release_roi_align(feat[0], boxes[idx], pooled, feat.shape[2] / image_height))
    return out


__all__ = ["level_anchors", "decode_boxes", "decode_stereo", "clip_inclusive", "inclusive_to_continuous",
           "roi_levels", "release_roi_align", "pyramid_roi_align"]
