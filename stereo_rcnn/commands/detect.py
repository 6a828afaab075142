"""``stereo-rcnn detect``: 3D boxes in one stereo pair, locally or through a running server.

Local mode loads the model (``--model``, default the packaged one) and runs the same code path as
POST /detect (:func:`service.inference.detect_pair.detect_pair`): header check, OpenCV decode,
:class:`service.inference.detector.Detector`, the same result document. ``--url`` posts the files to a server with :class:`service.client.DetectClient` instead
(retries on 503, the API's error as a one-line message). Both print the same objects.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from geometry.calib import read_calib
from geometry.stereo_calibration import looks_like_opencv, parse_stereo_calibration
from geometry.kitti.records import DEFAULT_KITTI_SCORE, KITTI_SCORES
from service.inference.backends import BACKENDS, DEFAULT_BACKEND
from service.request.images import decode_rgb8, read_header
from service.settings import default_model_path, get_settings

_FORMATS = ("json", "kitti")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--left", required=True, help="left image (PNG or JPEG)")
    p.add_argument("--right", required=True, help="right image, same size")
    p.add_argument("--calib", required=True,
                   help="KITTI calib file with P2 and P3 (a rectified pair), or an OpenCV stereo calibration "
                        "(YAML/XML/JSON with K1 D1 K2 D2 R T: a raw pair, rectified first)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--model", help="ONNX model to run locally (default: the packaged model)")
    src.add_argument("--url", help="base URL of a running `stereo-rcnn serve` (e.g. http://127.0.0.1:8000)")
    p.add_argument("--format", choices=_FORMATS, default="json", help="json document or KITTI result lines")
    p.add_argument("--kitti-score", choices=KITTI_SCORES, default=DEFAULT_KITTI_SCORE,
                   help="--format kitti: score the lines by the 3D confidence (default; the detection score "
                        "for a model without one) or the detection score")
    p.add_argument("--visualize", metavar="OUT.png", help="draw the 3D boxes and a bird's-eye view")
    p.add_argument("--no-align", action="store_true", help="skip dense alignment")
    p.add_argument("--test-time-flip", action="store_true",
                   help="local mode: run the network on the flipped pair too and average the boxes "
                        "(a server does what its --test-time-flip says)")
    p.add_argument("--score-threshold", type=float, default=None,
                   help="minimum detection score of `objects` (below: `uncertain`)")
    p.add_argument("--min-score-3d", type=float, default=None,
                   help="minimum 3D confidence of `objects` (below: `uncertain`; default: the model's recommendation)")
    p.add_argument("--backend", choices=BACKENDS, default=None,
                   help=f"inference backend in local mode (default: $STEREO_RCNN_BACKEND or {DEFAULT_BACKEND})")
    p.add_argument("--threads", type=int, default=2, help="inference threads (local mode)")
    p.add_argument("--timeout", type=float, default=60.0, help="HTTP timeout in seconds (--url)")
    p.add_argument("--retries", type=int, default=3,
                   help="retries of a 503 or a refused connection, after the server's Retry-After (--url)")
    p.add_argument("--output", "-o", help="write the result here instead of stdout")


def _read(path: str) -> bytes:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no such file: {p}")
    return p.read_bytes()


def detect_remote(args: argparse.Namespace, fmt: str) -> Any:
    """POST the files to ``--url`` with :class:`service.client.DetectClient`: the JSON document, or the KITTI text."""
    from service.client import DetectClient

    options = {"calib": args.calib, "align": not args.no_align, "score_threshold": args.score_threshold,
               "min_score_3d": args.min_score_3d}
    with DetectClient(args.url, timeout=args.timeout, retries=args.retries) as client:
        if fmt == "json":
            return client.detect_document(args.left, args.right, **options)
        return client.detect_kitti(args.left, args.right, kitti_score=args.kitti_score, **options)


def read_camera(path: str):
    """A calib file's camera: a rectified pair (KITTI) or a raw rig (an OpenCV stereo calibration);
    ``ValueError`` (exit 2) naming what is wrong."""
    text = _read(path).decode("utf-8-sig", errors="strict")
    if looks_like_opencv(text):
        return parse_stereo_calibration(text, path)
    return read_calib(path).stereo


def run(args: argparse.Namespace) -> int:
    if args.url and args.test_time_flip:
        raise ValueError("--test-time-flip applies to a local model; a server runs as its own --test-time-flip says")
    for flag, value in (("--score-threshold", args.score_threshold), ("--min-score-3d", args.min_score_3d)):
        if value is not None and not 0.0 <= value <= 1.0:
            raise ValueError(f"{flag} must lie in [0, 1], got {value}")
    camera = read_camera(args.calib)
    projector = None
    if args.url:
        doc = detect_remote(args, "json") if (args.format == "json" or args.visualize) else None
        text = json.dumps(doc, indent=2) if args.format == "json" else detect_remote(args, "kitti")
    else:
        from service.inference.detect_pair import detect_pair

        doc, kitti, projector = detect_pair(
            args.model or default_model_path(), _read(args.left), _read(args.right), camera,
            backend=args.backend or get_settings().backend, threads=args.threads, test_time_flip=args.test_time_flip,
            align=not args.no_align, score_threshold=args.score_threshold, min_score_3d=args.min_score_3d,
            kitti_score=args.kitti_score)
        text = json.dumps(doc, indent=2) if args.format == "json" else kitti
    if args.visualize:
        from service.inference.answer import pair_camera
        from service.inference.visualize import write_visualization

        left_bytes = _read(args.left)
        left = decode_rgb8(left_bytes, read_header(left_bytes, "left"), "left")
        if projector is None:  # a server's answer: the same camera, rectified here to draw it
            projector = pair_camera(camera, left.shape[1], left.shape[0]).projector
        write_visualization(args.visualize, left, doc, projector)
    if args.output:
        Path(args.output).write_text(text if text.endswith("\n") or not text else text + "\n")
    else:
        sys.stdout.write(text if text.endswith("\n") or not text else text + "\n")
    return 0
