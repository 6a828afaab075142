"""``stereo-rcnn diagnose --model MODEL.onnx --data DIR``: which network output limits the 3D boxes.

Runs the exported model on each frame of a labelled KITTI-layout folder exactly as the service
does, replacing one group of outputs at a time by its ground-truth value
(:mod:`service.batch.diagnose`, :mod:`geometry.eval.diagnose`). Prints a Markdown table;
``--json`` writes the whole summary.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from geometry.eval.diagnose import format_summary
from service.batch.diagnose import diagnose_model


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
    summary = diagnose_model(args.model, args.data, split=args.split, limit=args.limit,
                             score_threshold=args.score_threshold, align=not args.no_align, threads=args.threads,
                             progress=not args.no_progress)
    print(format_summary(summary), end="")
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
    return 0
