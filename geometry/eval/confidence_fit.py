"""Fitting the 3D confidence (:class:`geometry.pipeline.confidence.ConfidenceModel`) on labelled frames.

The run-time half (the features and the model's ``probability``) is
:mod:`geometry.pipeline.confidence`; this half needs the labels: which label each detection matches
(:func:`matched_iou3d`, matched as ``stereo-rcnn diagnose`` matches), the regression itself
(:func:`fit_logistic`) and how well a score ranks the boxes (:func:`auc`). ``stereo-rcnn
fit-confidence`` runs them and writes the model into the ONNX metadata.
"""

from __future__ import annotations

import numpy as np

from geometry.detections import Detections
from geometry.errors import ShapeError
from geometry.eval.diagnose import match_to_labels
from geometry.iou3d import iou3d_pairs
from geometry.kitti.labels import KittiObject, labels_to_arrays
from geometry.pipeline.confidence import sigmoid
from geometry.pipeline.objects3d import Objects3D

# the regularisers of the fit: the 17 linear weights barely need one (it keeps separable data
# finite); the 153 of a model with interactions are chosen among 0.01 / 1 / 10 (docs/GEOMETRY.md 1e)
LINEAR_L2 = 1e-2
INTERACTIONS_L2 = 1.0


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float = LINEAR_L2, max_iterations: int = 100) -> np.ndarray:
    """Weights of an L2-regularised logistic regression of ``y`` (N,) in [0, 1] on ``x`` (N, F) by
    Newton's method (the regulariser keeps separable data finite; the bias column is penalised
    like the rest, which at this size changes nothing)."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    if x.ndim != 2 or y.shape != (x.shape[0],):
        raise ShapeError(f"fit_logistic needs x (N, F) and y (N,), got {x.shape} and {y.shape}")
    if x.shape[0] == 0:
        raise ValueError("fit_logistic: no samples")
    w = np.zeros(x.shape[1])
    eye = l2 * np.eye(x.shape[1])
    for _ in range(max_iterations):
        p = sigmoid(x @ w)
        grad = x.T @ (p - y) + l2 * w
        hess = (x * (p * (1 - p))[:, None]).T @ x + eye
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.max(np.abs(step)) < 1e-9:
            break
    return w


def matched_iou3d(dets: Detections, objs: Objects3D, labels: list[KittiObject], class_names: tuple[str, ...]) -> np.ndarray:
    """(N,) 3D IoU of each reported row's box with the label it matches, 0 for the others.

    Matching as ``stereo-rcnn diagnose`` does (:func:`geometry.eval.diagnose.match_to_labels`: greedy
    by score, left-box IoU >= 0.5), per class among the labels of that type.
    """
    return matched_labels(dets, objs, labels, class_names)[0]


def matched_labels(dets: Detections, objs: Objects3D, labels: list[KittiObject], class_names: tuple[str, ...]
                   ) -> tuple[np.ndarray, np.ndarray]:
    """((N,) 3D IoU as :func:`matched_iou3d`, (N,) depth of the matched label's box, NaN for the others)."""
    names = np.array([class_names[int(k) - 1] for k in dets.labels])
    boxes = np.c_[objs.location, objs.dimensions, objs.rotation_y]
    return match_boxes(names, dets.boxes_left, dets.scores, boxes, objs.valid, labels)


def match_boxes(names: np.ndarray, boxes_left: np.ndarray, scores: np.ndarray, boxes_3d: np.ndarray,
                valid: np.ndarray, labels: list[KittiObject]) -> tuple[np.ndarray, np.ndarray]:
    """:func:`matched_labels` on plain arrays: class names (N,), left boxes (N, 4), detection scores
    (N,), 3D boxes (N, 7) (x, y, z, h, w, l, ry) and which rows have one (N,) bool."""
    n = len(names)
    iou, depth = np.zeros(n), np.full(n, np.nan)
    if n == 0 or not labels:
        return iou, depth
    arr = labels_to_arrays(labels)
    for name in np.unique(names):
        rows = np.flatnonzero(names == name)
        gt = np.flatnonzero(arr["type"] == name)
        if not gt.size:
            continue
        match = match_to_labels(boxes_left[rows], scores[rows], arr["bbox"][gt])
        ok = (match >= 0) & valid[rows]
        r, g = rows[ok], gt[match[ok]]
        if r.size:
            iou[r] = iou3d_pairs(boxes_3d[r], np.c_[arr["location"][g], arr["dimensions"][g], arr["rotation_y"][g]])
            depth[r] = arr["location"][g][:, 2]
    return iou, depth


def auc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve: the chance that a random positive outranks a random negative (a tie
    counts half)."""
    pos, neg = score[positive], score[~positive]
    if not pos.size or not neg.size:
        return float("nan")
    values = np.r_[pos, neg]
    order = np.argsort(values, kind="stable")
    _, group, count = np.unique(values[order], return_inverse=True, return_counts=True)
    ranks = np.empty(values.size)
    ranks[order] = (np.bincount(group, weights=np.arange(1.0, values.size + 1)) / count)[group]  # ties share their mean rank
    return float((ranks[: pos.size].sum() - pos.size * (pos.size + 1) / 2) / (pos.size * neg.size))


# the report threshold keeps the share of right boxes among those it reports at least this on the
# fitting frames (frames the network did not train on): the 90 % a user is promised, with a margin
# for the spread between one set of frames and another
REPORT_PRECISION = 0.92
REPORT_MIN_IOU = 0.5


def choose_min_score_3d(score_3d: np.ndarray, iou: np.ndarray, precision: float = REPORT_PRECISION,
                        min_iou: float = REPORT_MIN_IOU) -> float:
    """The lowest 3D confidence threshold at which at least ``precision`` of the boxes at or above
    it have 3D IoU >= ``min_iou`` with their car (the most boxes a user can be given at that
    precision); 1.0 when no threshold reaches it."""
    score_3d = np.asarray(score_3d, np.float64)
    right = np.asarray(iou, np.float64) >= min_iou
    if score_3d.shape != right.shape:
        raise ShapeError(f"score_3d {score_3d.shape} and iou {right.shape} differ")
    order = np.argsort(-score_3d, kind="stable")
    ranked = score_3d[order]
    share = np.cumsum(right[order]) / np.arange(1, order.size + 1)  # precision when the k best are kept
    # a threshold keeps whole groups of equal scores: only the last box of each group is a cut
    last_of_group = np.r_[ranked[1:] != ranked[:-1], True]
    cuts = np.flatnonzero(last_of_group & (share >= precision))
    return round(float(ranked[cuts[-1]]), 4) if cuts.size else 1.0
