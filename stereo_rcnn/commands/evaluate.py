"""``stereo-rcnn evaluate``: KITTI metrics of a ``predict`` output folder (docs/EVALUATION.md).

    stereo-rcnn evaluate --gt DATA [--split val|FILE] --pred PRED [--json OUT] [--classes Car ...]

Prints paper-style tables (Easy/Moderate/Hard under each metric, R40 and R11 rows) and, with
``--json``, writes ``{"Car": {"R40": {"2d@0.7": [e, m, h], ...}, "R11": {...}}}``.
Bad input (missing folder, malformed label/result/JSON file) raises a ``GeometryError``, which
the dispatcher turns into one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from geometry.errors import GeometryError
from geometry.eval.kitti_eval import evaluate_folders, format_table
from geometry.eval.kitti_metrics import CLASS_SPECS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--gt", required=True, type=Path,
                        help="KITTI-layout dataset root with training/label_2 (and calib, image_3 for stereo AP)")
    parser.add_argument("--split", default=None,
                        help="ImageSets name (e.g. val) or a frame-id list file; default: every frame in image_2")
    parser.add_argument("--pred", required=True, type=Path,
                        help="predict output: NNNNNN.txt (KITTI result lines) and optional NNNNNN.json records")
    parser.add_argument("--json", type=Path, default=None, help="write the metrics here as JSON")
    parser.add_argument("--classes", nargs="+", default=["Car"], choices=sorted(CLASS_SPECS),
                        help="classes to evaluate (default: Car)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    if args.json is not None and args.json.parent and not args.json.parent.exists():
        raise GeometryError(f"--json {args.json}: folder {args.json.parent} does not exist")
    results = evaluate_folders(args.gt, args.pred, split=args.split, classes=args.classes,
                               progress=not args.no_progress)
    print(format_table(results), end="")
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0
