"""A 3D confidence per object: how likely its 3D box is right, from how it was solved.

The detection score says whether a car is there; it says nothing about whether its 3D box is good,
and KITTI's 3D AP ranks the boxes by the one score a result line carries. On the shipped model's
validation frames, ranking by the true 3D IoU instead of the detection score would take moderate
AP_3d@0.7 from about 40 to 58 with the same boxes (docs/GEOMETRY.md, section 1e), so a score that
knows which 3D boxes to trust is worth as much as better boxes.

:class:`ConfidenceModel` is a logistic regression of "the 3D box overlaps its car with IoU >=
``target_iou``" on :data:`FEATURES`, numbers that every solved object already has (the detection
score, depth, how far the dense alignment moved the coarse box and how well its pixels matched,
whether the keypoint and the width/length fit took part, how well the final box reprojects onto
the boxes it was solved from, how much of it a nearer detection covers, ...). It is fitted per model on labelled frames
(``stereo-rcnn fit-confidence``; the fitting half is :mod:`geometry.eval.confidence_fit`) and travels in the model's ONNX
metadata (``stereo_rcnn.confidence_3d``): its weights describe one network's errors, not a
constant of the geometry.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np

from geometry.boxes3d import wrap_angle
from geometry.calib import RectifiedStereo
from geometry.detections import Detections, metadata_key
from geometry.errors import ShapeError
from geometry.iou3d import iou2d_matrix
from geometry.pipeline.objects3d import Objects3D, geometry_boxes
from geometry.projection import project_boxes

# name -> what it measures; the order is the order of the weights
FEATURES: tuple[str, ...] = (
    "bias",
    "score_logit",            # log(p / (1 - p)) of the detection score
    "log_depth",              # log of the final z (metres, at least 1)
    "alignment_move",         # |z - z_coarse| / z, capped at 0.5, x10
    "aligned",                # dense alignment refined the depth
    "alignment_cost",         # log(1 + mean SSD per pixel at the aligned depth) / 5 (0 where not aligned)
    "alignment_pixels",       # log(1 + pixels the alignment used) / 6
    "keypoint_used",
    "keypoint_score",         # the keypoint head's confidence (1 where the graph has none)
    "dimensions_fitted",      # width and length measured from the image extents
    "retried",                # solved again without the keypoint
    "edges_used",             # share of the 6 box edges that were measurements (not truncated)
    "log_box_height",         # log of the left box's height in pixels (at least 4)
    "covered_by_nearer",      # largest share of the left box inside a nearer confident detection's
    "viewpoint_change",       # |final alpha - network alpha| modulo pi, radians (at most pi / 2)
    "reprojection_rms",       # RMS of the used edges' reprojection error / box height, capped at 0.5, x10
    "length_change",          # |log(final length / network length)|, capped at 0.5, x5
)
# a detection this much nearer (box disparity ratio) and this confident counts as a possible occluder
_NEARER_RATIO = 1.05
_OCCLUDER_MIN_SCORE = 0.3
META_KEY = metadata_key("confidence_3d")


def design_matrix(features: np.ndarray, interactions: bool) -> np.ndarray:
    """The regression's columns for (N, len(FEATURES)) rows of :func:`confidence_features`: the
    features, and with ``interactions`` also the product of every pair of non-bias features (each
    with itself too): (N, 17) or (N, 17 + 136)."""
    x = np.asarray(features, np.float64)
    if x.ndim != 2 or x.shape[1] != len(FEATURES):
        raise ShapeError(f"confidence features must be (N, {len(FEATURES)}), got {x.shape}")
    if not interactions:
        return x
    i, j = np.triu_indices(len(FEATURES) - 1)
    rest = x[:, 1:]
    return np.concatenate([x, rest[:, i] * rest[:, j]], axis=1)


def n_weights(interactions: bool) -> int:
    k = len(FEATURES) - 1
    return len(FEATURES) + (k * (k + 1) // 2 if interactions else 0)


def confidence_features(dets: Detections, objs: Objects3D, stereo: RectifiedStereo,
                        image_size: tuple[int, int], silhouette: np.ndarray | None = None) -> np.ndarray:
    """(N, len(FEATURES)) float64 for the N rows of ``dets`` / ``objs`` (one image, pipeline output).

    Rows that are not reported (``objs.valid`` False) get finite placeholder values; their
    confidence is never used. ``silhouette``: the model's (C, 4) box silhouette, as given to the
    pipeline (the reprojection compares with the boxes the estimator was given).
    """
    n = len(dets)
    if len(objs) != n:
        raise ShapeError(f"{n} detections but {len(objs)} 3D objects")
    if n == 0:
        return np.zeros((0, len(FEATURES)))
    score = np.clip(np.asarray(dets.scores, np.float64), 1e-4, 1 - 1e-4)
    z = np.nan_to_num(objs.location[:, 2], nan=1.0)
    z_safe = np.maximum(np.abs(z), 0.5)
    move = np.minimum(np.abs(z - np.nan_to_num(objs.depth_coarse, nan=0.0)) / z_safe, 0.5) * 10
    kp_score = np.nan_to_num(np.asarray(dets.keypoint_score, np.float64), nan=1.0)
    edges = objs.edges_used if objs.edges_used is not None else np.ones((n, 6), dtype=bool)
    height = dets.boxes_left[:, 3] - dets.boxes_left[:, 1]
    view = np.abs(wrap_angle(2.0 * (objs.alpha - dets.alpha))) / 2.0
    net_length = np.maximum(np.asarray(dets.dimensions[:, 2], np.float64), 0.1)
    length = np.abs(np.log(np.maximum(objs.dimensions[:, 2], 0.1) / net_length))
    cost = np.full(n, np.nan) if objs.align_cost is None else np.asarray(objs.align_cost, np.float64)
    pixels = np.zeros(n) if objs.align_pixels is None else np.asarray(objs.align_pixels, np.float64)
    columns = {
        "bias": np.ones(n),
        "score_logit": np.log(score / (1 - score)),
        "log_depth": np.log(np.maximum(z, 1.0)),
        "alignment_move": move,
        "aligned": _flag(objs.aligned, n),
        "alignment_cost": np.where(np.isfinite(cost), np.log1p(np.maximum(cost, 0.0)) / 5, 0.0),
        "alignment_pixels": np.log1p(np.maximum(pixels, 0.0)) / 6,
        "keypoint_used": _flag(objs.keypoint_used, n),
        "keypoint_score": kp_score,
        "dimensions_fitted": _flag(objs.dimensions_fitted, n),
        "retried": _flag(objs.retried, n),
        "edges_used": edges.sum(1) / 6.0,
        "log_box_height": np.log(np.maximum(height, 4.0)),
        "covered_by_nearer": _covered_by_nearer(dets),
        "viewpoint_change": np.nan_to_num(view, nan=0.0),
        "reprojection_rms": _reprojection_rms(dets, objs, edges, stereo, image_size, silhouette),
        "length_change": np.minimum(length, 0.5) * 5,
    }
    return np.nan_to_num(np.stack([columns[name] for name in FEATURES], axis=1), nan=0.0, posinf=0.0, neginf=0.0)


def _flag(values: np.ndarray | None, n: int) -> np.ndarray:
    """A per-row bool field as 0/1 (all 0 where the pipeline did not set it)."""
    return np.zeros(n) if values is None else np.asarray(values, dtype=np.float64)


def _covered_by_nearer(dets: Detections) -> np.ndarray:
    """(N,) the largest fraction of each left box inside the left box of a nearer, confident detection."""
    b = np.asarray(dets.boxes_left, np.float64)
    inside = iou2d_matrix(b, b, criterion=0)  # intersection over the row box's area
    disparity = 0.5 * (b[:, 0] + b[:, 2] - dets.boxes_right[:, 0] - dets.boxes_right[:, 2])
    nearer = (disparity[None, :] > _NEARER_RATIO * disparity[:, None]) & (dets.scores[None, :] > _OCCLUDER_MIN_SCORE)
    return np.max(np.where(nearer, inside, 0.0), axis=1)


def _reprojection_rms(dets: Detections, objs: Objects3D, edges: np.ndarray, stereo: RectifiedStereo,
                      image_size: tuple[int, int], silhouette: np.ndarray | None) -> np.ndarray:
    """(N,) RMS over the used box edges of (final box's projection - estimator's input box), in box heights."""
    given_left, given_right = geometry_boxes(dets, silhouette)
    proj_left, proj_right = project_boxes(stereo, np.nan_to_num(objs.corners, nan=1.0), image_size)
    residual = np.concatenate([proj_left - given_left, (proj_right - given_right)[:, [0, 2]]], axis=1)
    sq = np.where(edges, np.nan_to_num(residual, nan=0.0) ** 2, 0.0)
    rms = np.sqrt(sq.sum(1) / np.maximum(edges.sum(1), 1))
    return np.minimum(rms / np.maximum(given_left[:, 3] - given_left[:, 1], 4.0), 0.5) * 10


@dataclass(frozen=True)
class ConfidenceModel:
    """Logistic weights over :func:`design_matrix` of :data:`FEATURES` (with ``interactions``, the
    pairwise products too); ``predict`` gives P(3D IoU >= ``target_iou``).

    ``fitted_on``: what it was fitted on (frames, detections, positives, data), for the record.
    ``min_score_3d``: the 3D confidence below which a result reports a box as uncertain, chosen on
    the same frames (:mod:`geometry.pipeline.report_thresholds`); None: no recommendation.
    """

    weights: tuple[float, ...]
    target_iou: float = 0.7
    fitted_on: dict = field(default_factory=dict)
    interactions: bool = False
    min_score_3d: float | None = None

    def __post_init__(self) -> None:
        need = n_weights(self.interactions)
        if len(self.weights) != need or not all(math.isfinite(w) for w in self.weights):
            raise ValueError(f"a confidence model {'with' if self.interactions else 'without'} interactions needs "
                             f"{need} finite weights, got {len(self.weights)}")
        if not 0.0 < self.target_iou < 1.0:
            raise ValueError(f"target_iou must lie in (0, 1), got {self.target_iou}")
        if self.min_score_3d is not None and not 0.0 <= self.min_score_3d <= 1.0:
            raise ValueError(f"min_score_3d must lie in [0, 1], got {self.min_score_3d}")

    def predict(self, dets: Detections, objs: Objects3D, stereo: RectifiedStereo, image_size: tuple[int, int],
                silhouette: np.ndarray | None = None) -> np.ndarray:
        """(N,) float64 in (0, 1): the 3D confidence of each row."""
        return self.probability(confidence_features(dets, objs, stereo, image_size, silhouette))

    def probability(self, features: np.ndarray) -> np.ndarray:
        """(N,) the confidence of (N, len(FEATURES)) rows of :func:`confidence_features`."""
        return sigmoid(design_matrix(features, self.interactions) @ np.asarray(self.weights, np.float64))

    def to_json(self) -> str:
        return json.dumps({"features": list(FEATURES), "interactions": self.interactions,
                           "weights": [float(w) for w in self.weights],
                           "target_iou": self.target_iou, "fitted_on": self.fitted_on,
                           "min_score_3d": self.min_score_3d})

    @classmethod
    def from_json(cls, text: str) -> "ConfidenceModel":
        """Parse :meth:`to_json`'s text; ``ValueError`` names what is wrong (e.g. other features)."""
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"confidence model is not JSON: {exc}") from None
        if not isinstance(doc, dict):
            raise ValueError("confidence model must be a JSON object")
        if doc.get("features") != list(FEATURES):
            raise ValueError(f"confidence model has features {doc.get('features')!r}; this version computes "
                             f"{list(FEATURES)} (fit it again with stereo-rcnn fit-confidence)")
        weights = doc.get("weights")
        if not isinstance(weights, list) or not all(isinstance(w, (int, float)) and not isinstance(w, bool) for w in weights):
            raise ValueError("confidence model weights must be a list of numbers")
        target = doc.get("target_iou", 0.7)
        if not isinstance(target, (int, float)) or isinstance(target, bool):
            raise ValueError("confidence model target_iou must be a number")
        fitted_on = doc.get("fitted_on", {})
        interactions = doc.get("interactions", False)
        if not isinstance(interactions, bool):
            raise ValueError("confidence model interactions must be true or false")
        threshold = doc.get("min_score_3d")
        if threshold is not None and (not isinstance(threshold, (int, float)) or isinstance(threshold, bool)):
            raise ValueError("confidence model min_score_3d must be a number or null")
        return cls(tuple(float(w) for w in weights), float(target), fitted_on if isinstance(fitted_on, dict) else {},
                   interactions, None if threshold is None else float(threshold))


def sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))  # overflow-free logistic
