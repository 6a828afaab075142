"""Stereo flip: mirror both images and swap the views, and bring boxes found on such a pair back.

Mirroring the world (x -> -x) turns the right camera into the left one: the flipped pair's left image
is the mirrored right image and its right image the mirrored left one, again a rectified pair with
the right camera on the right. Pixel centres sit at integer u (KITTI's convention), so column ``c``
becomes ``W - 1 - c`` and any ``u`` maps to ``(W - 1) - u``; a box found in the flipped pair's left
image is, mirrored back, a box of the original right image, and vice versa.

Training uses the flip as augmentation (``model.data.flip``); at test time
(:func:`merge_flipped`) a network run on the flipped pair measures every box a second time, from
the other camera's side, and the mean of the two measurements is more precise than either: the
box edges are what limits the 3D boxes (docs/GEOMETRY.md 1d).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from geometry.detections import Detections
from geometry.iou3d import greedy_match, iou2d_matrix

# the box outputs of a flipped-pair detection and the original-pair box each one measures
_BOX_PAIRS = (("boxes_left", "boxes_right"), ("boxes_right", "boxes_left"),
              ("projected_boxes_left", "projected_boxes_right"), ("projected_boxes_right", "projected_boxes_left"))
# a plain detection and a flipped one are the same car when their left boxes overlap this much
FLIP_MATCH_IOU = 0.7


def mirror_boxes(boxes: np.ndarray, width: int) -> np.ndarray:
    """(N, 4) x1 y1 x2 y2 -> mirrored (W - 1 - x2, y1, W - 1 - x1, y2), float32."""
    b = np.asarray(boxes, np.float32)
    m = np.float32(width - 1)
    return np.stack([m - b[:, 2], b[:, 1], m - b[:, 0], b[:, 3]], axis=1).astype(np.float32)


def flipped_pair(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, ...) left and right images -> the flipped pair's (left, right), contiguous copies."""
    return np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1])


def merge_flipped(plain: Detections, flipped: Detections, width: int,
                  min_iou: float = FLIP_MATCH_IOU) -> Detections:
    """``plain`` (detections on the pair, in its pixels) with the boxes the geometry reads replaced
    by the mean of its own and the matching detection's of ``flipped`` (found on
    :func:`flipped_pair` of the same images, rescaled to the same pixels), mirrored back.

    A plain detection takes the flipped detection of the same class whose mirrored-back left box
    overlaps its own most, if that IoU is at least ``min_iou``; a flipped detection serves at most
    one plain one (greedy in the plain scores). Averaged are the projected 3D boxes (left and right)
    of a model that outputs them, else its label boxes, which the geometry then widens: the boxes
    the geometry inverts. A both-box model's label boxes (the 2D result), and the scores, classes,
    dimensions, viewpoint and keypoints of every model stay the plain pass's (in the flipped pair
    the keypoints are measured in the other image, and averaging the other outputs did not help:
    docs/GEOMETRY.md 1d). Unmatched plain detections are unchanged and flipped detections without
    a partner are dropped, so the detections are the plain pass's.
    """
    if len(plain) == 0 or len(flipped) == 0:
        return plain
    back = {dst: mirror_boxes(getattr(flipped, src), width) for src, dst in _BOX_PAIRS}
    iou = iou2d_matrix(np.asarray(plain.boxes_left, np.float64), np.asarray(back["boxes_left"], np.float64))
    iou[np.asarray(plain.labels)[:, None] != np.asarray(flipped.labels)[None, :]] = 0.0
    partner = greedy_match(iou, plain.scores, min_iou)
    projected = np.isfinite(plain.projected_boxes_left).all(axis=1) & np.isfinite(plain.projected_boxes_right).all(axis=1)
    projected_rows = np.flatnonzero((partner >= 0) & projected)
    label_rows = np.flatnonzero((partner >= 0) & ~projected)
    if projected_rows.size + label_rows.size == 0:
        return plain
    changes = {}
    for rows, names in ((projected_rows, ("projected_boxes_left", "projected_boxes_right")),
                        (label_rows, ("boxes_left", "boxes_right"))):
        for name in names:
            values = np.array(getattr(plain, name), dtype=np.float32, copy=True)
            values[rows] = 0.5 * (values[rows] + back[name][partner[rows]])
            changes[name] = values
    return replace(plain, **changes)


__all__ = ["FLIP_MATCH_IOU", "flipped_pair", "merge_flipped", "mirror_boxes"]
