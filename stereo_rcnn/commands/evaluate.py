"""``stereo-rcnn evaluate``: KITTI metrics of a ``predict`` output folder (docs/EVALUATION.md).

    stereo-rcnn evaluate --gt DATA [--split val|FILE] --pred PRED [--json OUT] [--classes Car ...]
                         [--reliability PNG [--target-iou 0.7]]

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
from geometry.eval.reliability import format_trust_report, plot_trust_report, trust_report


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
    parser.add_argument("--reliability", type=Path, default=None, metavar="PNG",
                        help="also check score_3d and depth_interval_m of the JSON records: print the "
                             "calibration error, AUROC and interval coverage, draw them into PNG "
                             "(and write the figures to PNG with a .json suffix)")
    parser.add_argument("--target-iou", type=float, default=0.7,
                        help="with --reliability: the 3D IoU the confidence predicts (default 0.7)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    for flag, path in (("--json", args.json), ("--reliability", args.reliability)):
        if path is not None and path.parent and not path.parent.exists():
            raise GeometryError(f"{flag} {path}: folder {path.parent} does not exist")
    if not 0.0 < args.target_iou < 1.0:
        raise GeometryError(f"--target-iou must lie in (0, 1), got {args.target_iou}")
    results = evaluate_folders(args.gt, args.pred, split=args.split, classes=args.classes,
                               progress=not args.no_progress)
    print(format_table(results), end="")
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    if args.reliability is not None:
        report = trust_report(args.gt, args.pred, split=args.split, target_iou=args.target_iou)
        print(format_trust_report(report), end="")
        plot_trust_report(report, args.reliability)
        args.reliability.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
    return 0
