"""``stereo-rcnn oracle``: the geometry alone, on measurements derived from ground truth.

What is measured, and the ``--json`` layout: :mod:`geometry.eval.oracle` and docs/GEOMETRY.md
section 3. Prints one table row per depth bucket (numpy and OpenCV only, no torch).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from geometry.eval.oracle import format_oracle_table, run_oracle
from geometry.pipeline.alignment import AlignmentOptions
from geometry.pipeline.estimator import EstimatorOptions


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="KITTI-layout folder with training/label_2")
    p.add_argument("--split", default=None, help="ImageSets name or list file (default: every frame)")
    p.add_argument("--depth-offset", type=float, default=0.0,
                   help="start the solvers this many metres from the true depth (random sign)")
    p.add_argument("--noise-px", type=float, default=0.0, help="Gaussian noise (px) on box edges and keypoints")
    p.add_argument("--seed", type=int, default=0, help="seed of the noise and of the offset signs")
    p.add_argument("--truncation-margins", type=float, nargs=2, metavar=("U", "V"), default=None,
                   help="estimator truncation margins in pixels (default: EstimatorOptions, 20 10)")
    p.add_argument("--max-frames", type=int, default=None, help="use at most this many frames of the split")
    p.add_argument("--surface", choices=("front", "box"), default="front",
                   help="the alignment's surface model: front (default) or box (the paper's SSD alone)")
    p.add_argument("--json", default=None, help="write the results as JSON to this path")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    options = EstimatorOptions()
    if args.truncation_margins is not None:
        u, v = args.truncation_margins
        if u < 0 or v < 0:
            raise ValueError("--truncation-margins must be >= 0")
        options = EstimatorOptions(truncation_margin_u_px=u, truncation_margin_v_px=v)
    result = run_oracle(args.data, args.split, args.depth_offset, args.noise_px, args.seed, args.max_frames,
                        progress=not args.no_progress, alignment_options=AlignmentOptions(surface=args.surface),
                        estimator_options=options)
    print(f"oracle: {result['objects']} cars, depth offset {args.depth_offset} m, noise {args.noise_px} px")
    print(format_oracle_table(result), end="")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0
