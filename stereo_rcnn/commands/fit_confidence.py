"""``stereo-rcnn fit-confidence --model M.onnx --data DIR --out OUT.onnx``: fit a model's 3D confidence.

:mod:`service.batch.fit_confidence` runs the model over the labelled frames, fits the confidence
and writes a copy of the ONNX file whose metadata carries it (``stereo_rcnn.confidence_3d``). From
then on ``score_3d`` is in every result and ranks the KITTI lines (docs/GEOMETRY.md, section 1e).

Fit it on frames the evaluation does not use (the training split): the weights describe how this
network's 3D boxes fail.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from service.batch.fit_confidence import fit_model_confidence, write_model_with_confidence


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


def run(args: argparse.Namespace) -> int:
    if not 0.0 < args.target_iou < 1.0:
        raise ValueError(f"--target-iou must lie in (0, 1), got {args.target_iou}")
    out = Path(args.out)
    if not out.parent.is_dir():
        raise ValueError(f"--out: folder {out.parent} does not exist")
    fit = fit_model_confidence(args.model, args.data, split=args.split, limit=args.limit,
                               target_iou=args.target_iou, interactions=args.interactions, threads=args.threads,
                               progress=not args.no_progress)
    print(f"{fit.frames} frames, {fit.boxes} reported boxes, {fit.positives} with 3D IoU >= {args.target_iou}")
    print(f"AUC on these frames: detection score {fit.auc_detection:.3f}, 3D confidence {fit.auc_confidence:.3f}")
    print(f"report threshold: min_score_3d {fit.model.min_score_3d}")
    if fit.depth_interval is not None:
        print(f"depth intervals ({fit.depth_interval.coverage:.0%}) from {fit.depth_interval.fitted_on['boxes']} "
              "matched, aligned boxes")
    else:
        print("depth intervals: too few matched, aligned boxes on these frames; none written")
    write_model_with_confidence(args.model, out, fit.model, args.model_version, fit.depth_interval)
    print(f"wrote {out}")
    return 0
