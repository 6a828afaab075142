"""``stereo-rcnn quantize --model MODEL.onnx [--out MODEL.int8.onnx]``: the int8 graph of an exported model.

The float32 graph's own metadata (``stereo_rcnn.config``) gives the input policy the calibration
frames are prepared with, so no checkpoint is needed. Calibration frames are synthetic scenes
rendered on the fly (``--calibration-count`` of them, ``--seed``) unless ``--calibration-data DIR``
names a KITTI-layout folder. ``--out`` defaults to ``<stem>.int8.onnx`` beside the model, where
``stereo-rcnn serve --backend onnxruntime-int8`` looks for it. The work is
:func:`export.quantize.quantize_model`.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, help="float32 ONNX graph written by `stereo-rcnn export`")
    p.add_argument("--out", default=None, help="int8 graph to write (default: <stem>.int8.onnx beside --model)")
    p.add_argument("--calibration-data", default=None,
                   help="KITTI-layout folder to calibrate on (default: synthetic scenes rendered here)")
    p.add_argument("--calibration-split", default=None, help="ImageSets name or list file (with --calibration-data)")
    p.add_argument("--calibration-count", type=int, default=16, help="calibration pairs (default 16)")
    p.add_argument("--seed", type=int, default=1000, help="seed of the synthetic calibration scenes")


def run(args: argparse.Namespace) -> int:
    from export.quantize import quantize_model

    model = Path(args.model)
    if not model.is_file():
        raise FileNotFoundError(f"--model {model}: no such file")
    out = Path(args.out) if args.out else model.with_name(model.stem + ".int8.onnx")
    if out.suffix.lower() != ".onnx" or out.resolve() == model.resolve():
        raise ValueError(f"--out {out}: expected a new .onnx file name")
    q = quantize_model(model, out, calibration_data=args.calibration_data, calibration_split=args.calibration_split,
                       calibration_count=args.calibration_count, seed=args.seed)
    print(f"quantize: {out} ({q['bytes'] / 1e6:.1f} MB, {q['num_quantized_conv']}/{q['num_conv']} Conv int8, "
          f"{q['calibration_pairs']} calibration pairs)")
    return 0
