"""``stereo-rcnn synth``: render a synthetic stereo dataset in KITTI layout (numpy only, no torch).

Bad arguments raise :class:`geometry.synth.settings.SynthError` (a ``ValueError``): the dispatcher prints
one line and exits 2.
"""

from __future__ import annotations

import argparse
import time

from geometry.synth.dataset import generate_dataset
from geometry.synth.settings import SynthError, SynthSettings


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="output folder (created; must be empty unless --overwrite)")
    p.add_argument("--count", required=True, type=int, help="number of stereo frames (>= 1)")
    p.add_argument("--seed", type=int, default=0, help="random seed (>= 0); the same seed gives identical files")
    p.add_argument("--val-fraction", type=float, default=0.5,
                   help="fraction of frames listed in ImageSets/val.txt (default 0.5, as KITTI's split)")
    p.add_argument("--image-scale", type=float, default=1.0,
                   help="scale of the 1242x375 image and of the intrinsics (default 1)")
    p.add_argument("--max-objects", type=int, default=10, help="at most this many objects per frame (default 10)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing synth dataset in --out (only one with a synth.json)")
    p.add_argument("--workers", type=int, default=1,
                   help="render in this many processes (default 1; at most one per CPU); "
                        "the files are the same for any number")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    if args.count < 1:
        raise SynthError(f"--count must be >= 1, got {args.count}")
    if args.seed < 0:
        raise SynthError(f"--seed must be >= 0, got {args.seed}")
    if args.workers < 1:
        raise SynthError(f"--workers must be >= 1, got {args.workers}")
    if not 0.0 <= args.val_fraction <= 1.0:
        raise SynthError(f"--val-fraction must be in [0, 1], got {args.val_fraction}")
    settings = SynthSettings(image_scale=args.image_scale, max_objects=args.max_objects)
    start = time.perf_counter()
    record = generate_dataset(args.out, args.count, args.seed, args.val_fraction,
                              progress=not args.no_progress, settings=settings, overwrite=args.overwrite,
                              workers=args.workers)
    seconds = time.perf_counter() - start
    stats = record["stats"]
    print(f"wrote {args.count} frames ({record['train']} train, {record['val']} val) to {args.out} in "
          f"{seconds:.1f} s: {stats['Car']} Car, {stats['Van']} Van, {stats['DontCare']} DontCare labels")
    return 0
