"""``stereo-rcnn synth``: render a synthetic stereo dataset in KITTI layout (numpy only, no torch).

Bad arguments raise :class:`geometry.synth.settings.SynthError` (a ``ValueError``): the dispatcher prints
one line and exits 2.
"""

from __future__ import annotations

import argparse
import math
import time

from geometry.synth.dataset import generate_dataset
from geometry.synth.rig import RigError, RigRange, StereoRig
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
    rig = p.add_argument_group("camera", "another stereo rig than KITTI's: --focal, --baseline and --size "
                                         "together; a range LO:HI or a list draws a rig per frame")
    rig.add_argument("--focal", metavar="PX", help="focal length in px, or a range LO:HI (principal point at the "
                                                   "image centre)")
    rig.add_argument("--baseline", metavar="M", help="baseline in metres, or a range LO:HI")
    rig.add_argument("--size", metavar="WxH", help="image size, or a comma-separated list to draw from")
    rig.add_argument("--camera-height", metavar="M",
                     help="camera height above the road in metres, or a range LO:HI (default 1.65, KITTI's)")
    again = p.add_mutually_exclusive_group()
    again.add_argument("--overwrite", action="store_true",
                       help="replace an existing synth dataset in --out (only one with a synth.json)")
    again.add_argument("--resume", action="store_true",
                       help="finish an interrupted render in --out (the same flags): whole frames are kept")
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
    settings, rigs = camera_settings(args)
    start = time.perf_counter()
    record = generate_dataset(args.out, args.count, args.seed, args.val_fraction,
                              progress=not args.no_progress, settings=settings, overwrite=args.overwrite,
                              workers=args.workers, rigs=rigs, resume=args.resume)
    seconds = time.perf_counter() - start
    stats = record["stats"]
    print(f"wrote {args.count} frames ({record['train']} train, {record['val']} val) to {args.out} in "
          f"{seconds:.1f} s: {stats['Car']} Car, {stats['Van']} Van, {stats['DontCare']} DontCare labels")
    return 0


def _range(text: str | None, flag: str) -> tuple[float, float] | None:
    """``"X"`` -> (X, X); ``"LO:HI"`` -> (LO, HI); None stays None."""
    if text is None:
        return None
    try:
        parts = [float(v) for v in text.split(":")]
    except ValueError:
        raise SynthError(f"{flag} must be a number or a range LO:HI, got {text!r}") from None
    if len(parts) not in (1, 2) or not all(math.isfinite(v) and v > 0 for v in parts) or parts[0] > parts[-1]:
        raise SynthError(f"{flag} must be a positive number or a range LO:HI with LO <= HI, got {text!r}")
    return parts[0], parts[-1]


def _sizes(text: str) -> tuple[tuple[int, int], ...]:
    sizes = []
    for item in text.split(","):
        w, sep, h = item.strip().lower().partition("x")
        if not (sep and w.isdigit() and h.isdigit()):
            raise SynthError(f"--size must be WxH or a comma-separated list of WxH, got {text!r}")
        sizes.append((int(w), int(h)))
    return tuple(sizes)


def camera_settings(args: argparse.Namespace) -> tuple[SynthSettings, RigRange | None]:
    """The settings of the flags, and the rig range when a rig flag is a range or a list."""
    focal, baseline = _range(args.focal, "--focal"), _range(args.baseline, "--baseline")
    height = _range(args.camera_height, "--camera-height")
    given = [v is not None for v in (args.focal, args.baseline, args.size)]
    if any(given) and not all(given):
        raise SynthError("--focal, --baseline and --size go together (the rig's focal length, baseline and image size)")
    try:
        if not all(given):
            settings = SynthSettings(image_scale=args.image_scale, max_objects=args.max_objects)
            if height is not None and height[0] != height[1]:
                raise SynthError("a --camera-height range needs a rig: --focal, --baseline and --size")
            return (settings if height is None else SynthSettings(
                image_scale=args.image_scale, max_objects=args.max_objects, camera_height_m=height[0])), None
        sizes = _sizes(args.size)
        height = height or (1.65, 1.65)
        if len(sizes) == 1 and focal[0] == focal[1] and baseline[0] == baseline[1] and height[0] == height[1]:
            rig = StereoRig(sizes[0][0], sizes[0][1], focal[0], baseline[0])
            return SynthSettings(image_scale=args.image_scale, max_objects=args.max_objects, rig=rig,
                                 camera_height_m=height[0]), None
        rigs = RigRange(sizes=sizes, focal_px=focal, baseline_m=baseline, camera_height_m=height)
    except RigError as exc:
        raise SynthError(str(exc)) from None
    return SynthSettings(image_scale=args.image_scale, max_objects=args.max_objects), rigs
