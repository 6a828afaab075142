"""``stereo-rcnn fit-confidence --model M.onnx --data DIR --out OUT.onnx``: fit a model's 3D confidence.

Runs the model with the full pipeline (alignment on, as the service runs it) over the labelled
frames of a KITTI-layout folder, scores each reported 3D box against the labels (its 3D IoU with
the car it matches), fits :class:`geometry.pipeline.confidence.ConfidenceModel` on how each box was solved,
and writes a copy of the ONNX file whose metadata carries it (``stereo_rcnn.confidence_3d``).
From then on ``score_3d`` is in every result and ranks the KITTI lines (docs/GEOMETRY.md, section 1e).

Fit it on frames the evaluation does not use (the training split): the weights describe how this
network's 3D boxes fail.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np
from tqdm import tqdm

from geometry.pipeline.confidence import (INTERACTIONS_L2, LINEAR_L2, META_KEY, ConfidenceModel, confidence_features,
                                 design_matrix, fit_logistic, matched_iou3d)
from geometry.kitti.dataset import KittiFolder
from service.inference.backends.onnx_meta import with_metadata
from service.inference.detector import Detector

VERSION_KEY = "stereo_rcnn.version"
MIN_EXAMPLES = 20  # positives and negatives each: fewer fit noise


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, help="an ONNX model written by `stereo-rcnn export`")
    p.add_argument("--data", required=True, help="KITTI-layout folder with training/label_2")
    p.add_argument("--split", default="train", help="ImageSets name or list file (default train)")
    p.add_argument("--limit", type=int, default=None, help="only the first N frames of the split")
    p.add_argument("--out", required=True, help="the ONNX file to write (the model with the confidence in its metadata)")
    p.add_argument("--target-iou", type=float, default=0.7,
                   help="the confidence is P(3D IoU >= this) (default 0.7, KITTI's Car threshold)")
    p.add_argument("--interactions", action="store_true",
                   help="also the pairwise products of the features (153 weights instead of 17; docs/GEOMETRY.md 1e)")
    p.add_argument("--model-version", default=None, help="also set the model's stereo_rcnn.version (e.g. 2.2.1)")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def auc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve: the chance that a random positive outranks a random negative."""
    pos, neg = score[positive], score[~positive]
    if not pos.size or not neg.size:
        return float("nan")
    ranks = np.argsort(np.argsort(np.r_[pos, neg], kind="stable"), kind="stable") + 1.0
    return float((ranks[: pos.size].sum() - pos.size * (pos.size + 1) / 2) / (pos.size * neg.size))


def run(args: argparse.Namespace) -> int:
    if not 0.0 < args.target_iou < 1.0:
        raise ValueError(f"--target-iou must lie in (0, 1), got {args.target_iou}")
    if args.limit is not None and args.limit < 1:
        raise ValueError(f"--limit must be >= 1, got {args.limit}")
    out = Path(args.out)
    if not out.parent.is_dir():
        raise ValueError(f"--out: folder {out.parent} does not exist")
    folder = KittiFolder(args.data)
    if not folder.has_labels():
        raise ValueError(f"{args.data}: no training/label_2 folder: fit-confidence needs labels")
    ids = folder.split_ids(args.split)[: args.limit]
    if not ids:
        raise ValueError(f"split {args.split!r} of {args.data} has no frames")
    detector = Detector(args.model, intra_op_threads=args.threads)
    classes = tuple(detector.class_names)
    features, ious, scores = [], [], []
    for frame_id in tqdm(ids, desc="fit-confidence", unit="frame", disable=args.no_progress):
        left, right = folder.read_left(frame_id), folder.read_right(frame_id)
        stereo = folder.calib(frame_id).stereo
        result = detector.detect(left, right, stereo)
        dets, objs = result.detections, result.objects
        valid = objs.valid
        features.append(confidence_features(dets, objs, stereo, result.image_size, detector.silhouette)[valid])
        ious.append(matched_iou3d(dets, objs, folder.labels(frame_id), classes)[valid])
        scores.append(dets.scores[valid])
    x, iou, score = np.concatenate(features), np.concatenate(ious), np.concatenate(scores)
    positive = iou >= args.target_iou
    if positive.sum() < MIN_EXAMPLES or (~positive).sum() < MIN_EXAMPLES:
        raise ValueError(f"{len(iou)} reported boxes in {len(ids)} frames, {int(positive.sum())} with 3D IoU >= "
                         f"{args.target_iou}: need at least {MIN_EXAMPLES} boxes on each side (more frames)")
    weights = fit_logistic(design_matrix(x, args.interactions), positive.astype(np.float64),
                           l2=INTERACTIONS_L2 if args.interactions else LINEAR_L2)
    model = ConfidenceModel(tuple(float(w) for w in weights), args.target_iou,
                            {"data": Path(args.data).name, "split": str(args.split), "frames": len(ids),
                             "boxes": int(len(iou)), "positives": int(positive.sum())}, args.interactions)
    fitted = model.probability(x)
    print(f"{len(ids)} frames, {len(iou)} reported boxes, {int(positive.sum())} with 3D IoU >= {args.target_iou}")
    print(f"AUC on these frames: detection score {auc(score, positive):.3f}, 3D confidence {auc(fitted, positive):.3f}")
    updates = {META_KEY: model.to_json()}
    if args.model_version:
        updates[VERSION_KEY] = args.model_version
    data = with_metadata(Path(args.model).read_bytes(), updates)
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
    print(f"wrote {out}")
    return 0
