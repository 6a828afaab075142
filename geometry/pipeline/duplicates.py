"""One car, one reported box: of 3D boxes that occupy the same ground, only the best is an object.

Solid cars do not interpenetrate, so two solved boxes whose footprints overlap by more than
``DUPLICATE_OVERLAP`` of the smaller one cannot both be right: one car seen twice, or, most often,
a partly hidden car whose box was pulled onto the car in front of it (its image box is right, its
depth is not). Greedily by the 3D confidence (the detection score where there is none), each box
marks the later ones it overlaps as duplicates; a result reports them as ``uncertain``
(:mod:`geometry.pipeline.report_thresholds`), not as objects, and ``predict`` keeps them (the 2D
box is often right, and KITTI's AP ranks them by their score).
"""

from __future__ import annotations

import numpy as np

from geometry.detections import Detections
from geometry.iou3d import bev_intersection_pairs
from geometry.pipeline.objects3d import Objects3D

DUPLICATE_OVERLAP = 0.3


def footprints(objs: Objects3D, rows: np.ndarray) -> np.ndarray:
    """(K, 5) bird's-eye boxes (x, z, length, width, yaw) of ``rows``."""
    return np.c_[objs.location[rows, 0], objs.location[rows, 2], objs.dimensions[rows, 2], objs.dimensions[rows, 1],
                 objs.rotation_y[rows]]


def footprint_overlap(bev: np.ndarray) -> np.ndarray:
    """(K, K) intersection of the footprints ``bev`` (K, 5) over the smaller one's area (0 on the diagonal)."""
    k = len(bev)
    ia, ib = np.triu_indices(k, 1)
    inter = bev_intersection_pairs(bev[ia], bev[ib])
    area = bev[:, 2] * bev[:, 3]
    ratio = np.zeros((k, k))
    ratio[ia, ib] = inter / np.maximum(np.minimum(area[ia], area[ib]), 1e-9)
    return ratio + ratio.T


def duplicates_of(bev: np.ndarray, priority: np.ndarray, overlap: float = DUPLICATE_OVERLAP) -> np.ndarray:
    """(K,) bool: the footprints ``bev`` (K, 5) that overlap one of higher ``priority`` (K,) by more than
    ``overlap`` of the smaller (greedy, like NMS; NaN priorities come last)."""
    out = np.zeros(len(bev), dtype=bool)
    if len(bev) < 2:
        return out
    order = np.argsort(-np.nan_to_num(np.asarray(priority, np.float64), nan=-1.0), kind="stable")
    overlapping = footprint_overlap(bev)[np.ix_(order, order)] > overlap  # by priority
    marked = np.zeros(len(bev), dtype=bool)
    for p in range(len(bev)):  # a handful of boxes per frame
        if not marked[p]:
            marked[p + 1:] |= overlapping[p, p + 1:]
    out[order[marked]] = True
    return out


def duplicate_rows(dets: Detections, objs: Objects3D, overlap: float = DUPLICATE_OVERLAP) -> np.ndarray:
    """(N,) bool: the valid boxes whose footprint overlaps a better one's by more than ``overlap``."""
    out = np.zeros(len(objs.status), dtype=bool)
    rows = np.flatnonzero(objs.valid)
    priority = objs.score_3d[rows] if objs.score_3d is not None else np.asarray(dets.scores)[rows]
    out[rows] = duplicates_of(footprints(objs, rows), priority, overlap)
    return out
