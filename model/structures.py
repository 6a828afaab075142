"""Plain data passed between the modules: ``StereoBoxes`` and the documented dict keys.

Per-image **targets** (``list[dict[str, Tensor]]``, one dict per stereo pair; G objects, I ignored
regions; all pixels are network-input pixels; G or I may be 0):

- ``boxes_left``         (G, 4) float32, left image, x1 y1 x2 y2
- ``boxes_right``        (G, 4) float32, right image, x1 y1 x2 y2 (v shared with the left box)
- ``labels``             (G,)   int64, 1-based class index
- ``dimensions``         (G, 3) float32, h w l metres
- ``alpha``              (G,)   float32, viewpoint of the left camera, radians
- ``keypoint_corner``    (G,)   int64, bottom corner (0-3) projecting inside the left box, -1 if none
- ``keypoint_u``         (G,)   float32, left-image u of that corner (0 where the corner is -1)
- ``boundary_u``         (G, 2) float32, left-image u of the left and right boundary keypoints
- ``ignore_left``        (I, 4) float32, left-image regions that give neither positives nor negatives
- ``projected_left``     (G, 4) float32, the 3D box's projection into the left image, clipped to it
- ``projected_right``    (G, 4) float32, the same in the right image (targets of ``box_target="both"``)

The data pipeline carries the same fields for the right camera (``alpha_right``,
``keypoint_corner_right``, ``keypoint_u_right``, ``boundary_u_right``, ``ignore_right``) so that
stereo flip can swap the views; the network reads only the keys above.

Per-image **outputs** in eval (``list[dict[str, Tensor]]``, N detections, N may be 0), keys and
dtypes as ``geometry.detections.OUTPUT_NAMES`` (network-input pixels):
``scores`` (N,) f32, ``labels`` (N,) i64, ``boxes_left``/``boxes_right`` (N, 4) f32,
``dimensions`` (N, 3) f32 h w l, ``alpha`` (N,) f32, ``keypoint_u`` (N,) f32,
``keypoint_corner`` (N,) i64, ``boundary_u`` (N, 2) f32, ``keypoint_score`` (N,) f32, and for a
``box_target="both"`` model ``projected_boxes_left``/``projected_boxes_right`` (N, 4) f32 (the
projected 3D boxes its second regressor gives, same rows as the label-style boxes).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

TARGET_KEYS = ("boxes_left", "boxes_right", "labels", "dimensions", "alpha", "keypoint_corner",
               "keypoint_u", "boundary_u", "ignore_left", "projected_left", "projected_right")
RIGHT_VIEW_KEYS = ("alpha_right", "keypoint_corner_right", "keypoint_u_right", "boundary_u_right",
                   "ignore_right")
OUTPUT_KEYS = ("scores", "labels", "boxes_left", "boxes_right", "dimensions", "alpha", "keypoint_u",
               "keypoint_corner", "boundary_u", "keypoint_score", "projected_boxes_left", "projected_boxes_right")


@dataclass(frozen=True)
class StereoBoxes:
    """N associated box pairs: ``left`` (N, 4) and ``right`` (N, 4) float, x1 y1 x2 y2, each in its
    own image's pixels. Indexing selects the same rows of both."""

    left: Tensor
    right: Tensor

    def __post_init__(self) -> None:
        if self.left.shape != self.right.shape or self.left.shape[-1:] != (4,):
            raise ValueError(f"StereoBoxes: left {tuple(self.left.shape)} and right "
                             f"{tuple(self.right.shape)} must both be (N, 4)")

    def __len__(self) -> int:
        return int(self.left.shape[0])

    def __getitem__(self, index) -> "StereoBoxes":
        return StereoBoxes(self.left[index], self.right[index])

    def union(self) -> Tensor:
        """(N, 4) the smallest box holding both the left and the right box (in one image plane)."""
        return torch.cat([torch.minimum(self.left[:, :2], self.right[:, :2]),
                          torch.maximum(self.left[:, 2:], self.right[:, 2:])], dim=1)

    def clip(self, image_size: tuple[int, int]) -> "StereoBoxes":
        """Clip both to an image of ``(height, width)``."""
        return StereoBoxes(clip_boxes(self.left, image_size), clip_boxes(self.right, image_size))

    def nonempty(self, min_size: float = 0.0) -> Tensor:
        """(N,) bool: both boxes wider and taller than ``min_size``."""
        def ok(b: Tensor) -> Tensor:
            return ((b[:, 2] - b[:, 0]) > min_size) & ((b[:, 3] - b[:, 1]) > min_size)
        return ok(self.left) & ok(self.right)

    @staticmethod
    def cat(items: list["StereoBoxes"]) -> "StereoBoxes":
        return StereoBoxes(torch.cat([b.left for b in items]), torch.cat([b.right for b in items]))

    def to(self, device) -> "StereoBoxes":
        return StereoBoxes(self.left.to(device), self.right.to(device))


def clip_boxes(boxes: Tensor, image_size: tuple[int, int]) -> Tensor:
    """(N, 4) x1 y1 x2 y2 clipped to ``(height, width)``; traceable (no value branches)."""
    h, w = image_size
    x = boxes[:, 0::2].clamp(min=0, max=w)
    y = boxes[:, 1::2].clamp(min=0, max=h)
    return torch.stack([x[:, 0], y[:, 0], x[:, 1], y[:, 1]], dim=1)


def box_area(boxes: Tensor) -> Tensor:
    return (boxes[:, 2] - boxes[:, 0]).clamp(min=0) * (boxes[:, 3] - boxes[:, 1]).clamp(min=0)


def _intersection(a: Tensor, b: Tensor) -> Tensor:
    lt = torch.maximum(a[:, None, :2], b[None, :, :2])
    rb = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    wh = (rb - lt).clamp(min=0)
    return wh[..., 0] * wh[..., 1]


def box_iou(a: Tensor, b: Tensor) -> Tensor:
    """(N, 4), (M, 4) -> (N, M) IoU."""
    inter = _intersection(a, b)
    union = box_area(a)[:, None] + box_area(b)[None, :] - inter
    return inter / union.clamp(min=1e-6)


def box_ioa(a: Tensor, b: Tensor) -> Tensor:
    """(N, 4), (M, 4) -> (N, M): intersection over the area of ``a`` (how much of a lies in b)."""
    return _intersection(a, b) / box_area(a)[:, None].clamp(min=1e-6)
