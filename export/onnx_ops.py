"""ONNX translations of the ``stereo_rcnn`` custom ops (model/ops.py), for the dynamo exporter.

Use as ``torch.onnx.export(..., dynamo=True, opset_version=ONNX_OPSET,
custom_translation_table=CUSTOM_TRANSLATION_TABLE)``. The torch implementations in model/ops.py
reproduce these ONNX operators' semantics (as onnxruntime implements them), so PyTorch and the
exported graph compute the same numbers:

- ``stereo_rcnn::roi_align`` -> ``RoiAlign`` (opset 16+ semantics, emitted at opset 18) with an
  explicit ``coordinate_transformation_mode`` ("half_pixel" for aligned=True), ``mode="avg"``; the
  (K, 5) RoIs split into boxes (K, 4) and int64 batch indices (K,).
- ``stereo_rcnn::nms`` -> ``NonMaxSuppression`` (center_point_box=0; boxes as [1, N, 4], scores as
  [1, 1, N], max count, IoU and score thresholds) and column 2 of its (M, 3) selected indices.
  NonMaxSuppression's box layout is [y1, x1, y2, x2]; passing x1 y1 x2 y2 is the same IoU.

The opset stays at 18: onnxruntime 1.32 has no RoiAlign kernel registered for opset 22.
"""

from __future__ import annotations

from typing import Callable

import torch
from onnxscript import INT64
from onnxscript import opset18 as op

import model.ops  # noqa: F401  (registers torch.ops.stereo_rcnn.*)

ONNX_OPSET = 18


def roi_align_onnx(features, rois, output_h: int, output_w: int, spatial_scale: float,
                   sampling_ratio: int, aligned: bool):
    """features (B, C, H, W), rois (K, 5) (batch_idx, x1, y1, x2, y2) -> (K, C, output_h, output_w)."""
    boxes = op.Slice(rois, op.Constant(value_ints=[1]), op.Constant(value_ints=[5]),
                     op.Constant(value_ints=[1]))
    batch_col = op.Slice(rois, op.Constant(value_ints=[0]), op.Constant(value_ints=[1]),
                         op.Constant(value_ints=[1]))
    batch_indices = op.Cast(op.Reshape(batch_col, op.Constant(value_ints=[-1])), to=INT64.dtype)
    return op.RoiAlign(
        features, boxes, batch_indices,
        coordinate_transformation_mode="half_pixel" if aligned else "output_half_pixel",
        mode="avg", output_height=output_h, output_width=output_w,
        sampling_ratio=sampling_ratio, spatial_scale=spatial_scale)


def nms_onnx(boxes, scores, iou_threshold: float, score_threshold: float, max_output):
    """boxes (N, 4) x1 y1 x2 y2, scores (N,) -> kept indices (M,) int64, by decreasing score."""
    boxes_3d = op.Unsqueeze(boxes, op.Constant(value_ints=[0]))             # (1, N, 4)
    scores_3d = op.Unsqueeze(scores, op.Constant(value_ints=[0, 1]))       # (1, 1, N)
    # max_output may be symbolic (e.g. "all N boxes"): then it is already a graph value
    if isinstance(max_output, int):
        max_count = op.Constant(value_int=max_output)
    else:
        max_count = op.Reshape(op.Cast(max_output, to=INT64.dtype), op.Constant(value_ints=[1]))
    selected = op.NonMaxSuppression(
        boxes_3d, scores_3d, max_count,
        op.Constant(value_float=iou_threshold),
        op.Constant(value_float=score_threshold),
        center_point_box=0)                                                 # (M, 3)
    box_col = op.Slice(selected, op.Constant(value_ints=[2]), op.Constant(value_ints=[3]),
                       op.Constant(value_ints=[1]))
    return op.Reshape(box_col, op.Constant(value_ints=[-1]))


CUSTOM_TRANSLATION_TABLE: dict[Callable, Callable] = {
    torch.ops.stereo_rcnn.roi_align.default: roi_align_onnx,
    torch.ops.stereo_rcnn.nms.default: nms_onnx,
}
