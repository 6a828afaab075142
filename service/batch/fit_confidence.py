"""Fitting a model's 3D confidence on labelled frames: what ``stereo-rcnn fit-confidence`` runs.

Runs the model with the full pipeline (alignment on, as the service runs it) over the labelled
frames of a KITTI-layout folder, scores each reported 3D box against the labels (its 3D IoU with
the car it matches), fits :class:`geometry.pipeline.confidence.ConfidenceModel` on how each box
was solved (:mod:`geometry.eval.confidence_fit`), and writes a copy of the ONNX file whose metadata
carries it (``stereo_rcnn.confidence_3d``; docs/GEOMETRY.md, section 1e).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from geometry.detections import metadata_key
from geometry.eval.confidence_fit import (INTERACTIONS_L2, LINEAR_L2, REPORT_MIN_IOU, REPORT_PRECISION, auc,
                                         choose_min_score_3d, fit_logistic, matched_labels)
from geometry.eval.depth_interval_fit import MIN_CELL, fit_depth_intervals
from geometry.kitti.dataset import KittiFolder, select_frames
from geometry.pipeline.confidence import META_KEY, ConfidenceModel, confidence_features, design_matrix
from geometry.pipeline.depth_interval import META_KEY as INTERVAL_META_KEY, DepthIntervalModel, network_fb
from geometry.pipeline.duplicates import duplicates_of, footprints
from service.inference.backends.onnx_meta import with_metadata
from service.inference.detector import Detector

VERSION_KEY = metadata_key("version")
MIN_EXAMPLES = 20  # positives and negatives each: fewer fit noise


@dataclass(frozen=True)
class ConfidenceFit:
    """A fitted confidence and what it was fitted on."""

    model: ConfidenceModel
    frames: int
    boxes: int
    positives: int
    auc_detection: float  # how well the detection score ranks the boxes on these frames
    auc_confidence: float  # how well the fitted 3D confidence does
    depth_interval: DepthIntervalModel | None = None  # fitted on the same frames' aligned, matched boxes


@dataclass(frozen=True)
class Examples:
    """Every reported box of the fitting frames: (N, F) ``features``, (N,) ``iou`` with the matched
    label (0: none), ``score`` (detection), ``z`` and ``z_true`` (the matched label's, NaN: none),
    ``aligned``, ``fb`` (the rig's focal length x baseline as the network sees it)."""

    features: np.ndarray
    iou: np.ndarray
    score: np.ndarray
    z: np.ndarray
    z_true: np.ndarray
    aligned: np.ndarray
    fb: np.ndarray
    footprint: np.ndarray  # (N, 5) bird's-eye boxes, for the duplicates a result reports as uncertain
    frame: np.ndarray  # (N,) index of the box's frame


def _examples(detector: Detector, folder: KittiFolder, frame_ids: list[str], progress: bool) -> Examples:
    classes = tuple(detector.class_names)
    rows: list[tuple] = []
    for index, frame_id in enumerate(tqdm(frame_ids, desc="fit-confidence", unit="frame", disable=not progress)):
        left, right = folder.read_left(frame_id), folder.read_right(frame_id)
        stereo = folder.calib(frame_id).stereo
        resize = detector.info.input_policy.for_camera(stereo.fx).resize_factor(left.shape[1], left.shape[0])
        result = detector.detect(left, right, stereo)
        dets, objs = result.detections, result.objects
        valid = objs.valid
        iou, z_true = matched_labels(dets, objs, folder.labels(frame_id), classes)
        rows.append((confidence_features(dets, objs, stereo, result.image_size, detector.silhouette)[valid],
                     iou[valid], dets.scores[valid], objs.location[valid, 2], z_true[valid], objs.aligned[valid],
                     np.full(int(valid.sum()), network_fb(stereo, resize)), footprints(objs, np.flatnonzero(valid)),
                     np.full(int(valid.sum()), index)))
    return Examples(*(np.concatenate(column) for column in zip(*rows)))


def fit_model_confidence(model: str | Path, data: str | Path, *, split: str | Path | None = "train",
                         limit: int | None = None, target_iou: float = 0.7, interactions: bool = False,
                         threads: int = 2, progress: bool = True) -> ConfidenceFit:
    """Fit P(3D IoU >= ``target_iou``) of ``model``'s reported boxes on the first ``limit`` frames of
    ``split`` of ``data`` (with the pairwise products of the features if ``interactions``)."""
    folder = KittiFolder(data)
    if not folder.has_labels():
        raise ValueError(f"{data}: no training/label_2 folder: fit-confidence needs labels")
    frame_ids = select_frames(folder, split, limit)
    examples = _examples(Detector(model, intra_op_threads=threads), folder, frame_ids, progress)
    x, iou, score = examples.features, examples.iou, examples.score
    positive = iou >= target_iou
    if positive.sum() < MIN_EXAMPLES or (~positive).sum() < MIN_EXAMPLES:
        raise ValueError(f"{len(iou)} reported boxes in {len(frame_ids)} frames, {int(positive.sum())} with 3D IoU >= "
                         f"{target_iou}: need at least {MIN_EXAMPLES} boxes on each side (more frames)")
    weights = fit_logistic(design_matrix(x, interactions), positive.astype(np.float64),
                           l2=INTERACTIONS_L2 if interactions else LINEAR_L2)
    fitted = ConfidenceModel(tuple(float(w) for w in weights), target_iou,
                             {"data": Path(data).name, "split": str(split), "frames": len(frame_ids),
                              "boxes": int(len(iou)), "positives": int(positive.sum())}, interactions)
    confidence = fitted.probability(x)
    # the report threshold on the same frames, among the boxes a result would report (duplicates are
    # uncertain whatever their confidence): the most at REPORT_PRECISION right (IoU >= 0.5)
    reportable = ~_duplicates(examples, confidence)
    threshold = choose_min_score_3d(confidence[reportable], iou[reportable])
    fitted = replace(fitted, min_score_3d=threshold, fitted_on={
        **fitted.fitted_on, "min_score_3d_rule": f"lowest threshold with >= {REPORT_PRECISION:.0%} of the boxes "
                                                 f"above it at 3D IoU >= {REPORT_MIN_IOU}"})
    matched = (iou > 0) & examples.aligned & np.isfinite(examples.z_true)
    # too few matched boxes for a quantile per distance: no intervals rather than noise
    intervals = (fit_depth_intervals(examples.z[matched], examples.z_true[matched], confidence[matched],
                                     examples.fb[matched]) if matched.sum() >= MIN_CELL else None)
    return ConfidenceFit(fitted, len(frame_ids), int(len(iou)), int(positive.sum()), auc(score, positive),
                         auc(confidence, positive), intervals)


def _duplicates(examples: Examples, confidence: np.ndarray) -> np.ndarray:
    """(N,) bool: the boxes a result reports as duplicates when ranked by ``confidence`` (per frame)."""
    out = np.zeros(len(confidence), dtype=bool)
    for f in np.unique(examples.frame):
        rows = np.flatnonzero(examples.frame == f)
        out[rows] = duplicates_of(examples.footprint[rows], confidence[rows])
    return out


def write_model_with_confidence(model: str | Path, out: str | Path, confidence: ConfidenceModel,
                                model_version: str | None = None,
                                depth_interval: DepthIntervalModel | None = None) -> None:
    """A copy of the ONNX file ``model`` at ``out`` whose metadata carries ``confidence`` and the
    ``depth_interval`` model (and ``model_version`` as its stereo_rcnn.version, if given)."""
    out = Path(out)
    updates = {META_KEY: confidence.to_json()}
    if depth_interval is not None:
        updates[INTERVAL_META_KEY] = depth_interval.to_json()
    if model_version:
        updates[VERSION_KEY] = model_version
    data = with_metadata(Path(model).read_bytes(), updates)
    # written next to the target and renamed: a reader never sees half a model
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=out.name, suffix=".part")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        Detector(tmp, intra_op_threads=1)  # the written file loads and its confidence parses
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
