"""``stereo-rcnn diagnose --model MODEL.onnx --data DIR``: which network output limits the 3D boxes.

Runs the exported model on each frame of a labelled KITTI-layout folder exactly as the service
does (:class:`service.inference.detector.Detector`), then :mod:`geometry.eval.diagnose` replaces one group of
outputs at a time by its ground-truth value and scores each variant. Prints a Markdown table;
``--json`` writes the whole summary.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tqdm import tqdm

from geometry.kitti.dataset import KittiFolder
from geometry.eval.diagnose import DiagnoseAccumulator, format_summary
from service.inference.detector import Detector


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, help="an ONNX model written by `stereo-rcnn export`")
    p.add_argument("--data", required=True, help="KITTI-layout folder with training/label_2")
    p.add_argument("--split", default="val", help="ImageSets name or list file (default val)")
    p.add_argument("--json", default=None, help="write the summary as JSON to this path")
    p.add_argument("--limit", type=int, default=None, help="only the first N frames of the split")
    p.add_argument("--score-threshold", type=float, default=None, help="drop detections below this score")
    p.add_argument("--no-align", action="store_true", help="skip dense alignment in every variant")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    folder = KittiFolder(args.data)
    if not folder.has_labels():
        raise ValueError(f"{args.data}: no training/label_2 folder: diagnose needs labels")
    ids = folder.split_ids(args.split)
    if args.limit is not None:
        if args.limit < 1:
            raise ValueError(f"--limit must be >= 1, got {args.limit}")
        ids = ids[: args.limit]
    if not ids:
        raise ValueError(f"split {args.split!r} of {args.data} has no frames")
    detector = Detector(args.model, intra_op_threads=args.threads)
    acc = DiagnoseAccumulator(tuple(detector.class_names), align=not args.no_align, silhouette=detector.silhouette)
    for frame_id in tqdm(ids, desc="diagnose", unit="frame", disable=args.no_progress):
        left, right = folder.read_left(frame_id), folder.read_right(frame_id)
        stereo = folder.calib(frame_id).stereo
        # the network's detections in the images' pixels; the 3D part is redone per variant
        dets = detector.detect(left, right, stereo, align=False, score_threshold=args.score_threshold).detections
        acc.add_frame(dets, folder.labels(frame_id), stereo, left, right)
    summary = acc.summary()
    summary["model"] = str(args.model)
    print(format_summary(summary), end="")
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
    return 0
