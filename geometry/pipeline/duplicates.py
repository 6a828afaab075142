"""One car, one box: solved 3D boxes that occupy the same ground are suppressed but for the best.

Solid cars do not interpenetrate, so two reported boxes whose footprints overlap by more than
``DUPLICATE_OVERLAP`` of the smaller one are one car seen twice (two detections of it, or an
occluded car's box pulled onto the one in front). Greedily by the 3D confidence (the detection
score where there is none), each box suppresses the later ones it overlaps; a suppressed box gets
the status ``"duplicate"`` and leaves the reported objects (the result's ``dropped`` says so).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from geometry.detections import Detections
from geometry.iou3d import bev_intersection_pairs
from geometry.pipeline.objects3d import Objects3D

DUPLICATE_OVERLAP = 0.3
STATUS_DUPLICATE = "duplicate"


def footprint_overlap(objs: Objects3D, rows: np.ndarray) -> np.ndarray:
    """(K, K) intersection of the footprints of ``rows`` over the smaller one's area (0 on the diagonal)."""
    bev = np.c_[objs.location[rows, 0], objs.location[rows, 2], objs.dimensions[rows, 2], objs.dimensions[rows, 1],
                objs.rotation_y[rows]]
    k = len(rows)
    ia, ib = np.triu_indices(k, 1)
    inter = bev_intersection_pairs(bev[ia], bev[ib])
    area = bev[:, 2] * bev[:, 3]
    ratio = np.zeros((k, k))
    ratio[ia, ib] = inter / np.maximum(np.minimum(area[ia], area[ib]), 1e-9)
    return ratio + ratio.T


def suppress_duplicates(dets: Detections, objs: Objects3D, overlap: float = DUPLICATE_OVERLAP) -> Objects3D:
    """``objs`` with every reported box that duplicates a better one marked ``"duplicate"``."""
    rows = np.flatnonzero(objs.valid)
    if rows.size < 2:
        return objs
    priority = objs.score_3d[rows] if objs.score_3d is not None else np.asarray(dets.scores)[rows]
    order = np.argsort(-np.nan_to_num(np.asarray(priority, np.float64), nan=-1.0), kind="stable")
    ratio = footprint_overlap(objs, rows)[np.ix_(order, order)]  # rows and columns by priority
    suppressed_ranked = np.zeros(rows.size, dtype=bool)
    for p in range(rows.size):  # greedy, like NMS: a handful of boxes per frame
        if not suppressed_ranked[p]:
            suppressed_ranked[p + 1:] |= ratio[p, p + 1:] > overlap
    suppressed = np.zeros(rows.size, dtype=bool)
    suppressed[order] = suppressed_ranked
    if not suppressed.any():
        return objs
    status = objs.status.astype(object).copy()
    reason = (np.full(len(status), "", dtype=object) if objs.reason is None else objs.reason.astype(object).copy())
    status[rows[suppressed]] = STATUS_DUPLICATE
    reason[rows[suppressed]] = "its footprint overlaps a more confident box's: one car seen twice"
    return replace(objs, status=status.astype(str), reason=reason.astype(str))
