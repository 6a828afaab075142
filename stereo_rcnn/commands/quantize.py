"""``stereo-rcnn quantize --model MODEL.onnx [--out MODEL.int8.onnx]``: the int8 graph of an exported model.

The float32 graph's own metadata (``stereo_rcnn.config``) gives the input policy the calibration
frames are prepared with, so no checkpoint is needed. Calibration frames are synthetic scenes
rendered here (``--calibration-count`` of them, ``--seed``) unless ``--calibration-data DIR``
names a KITTI-layout folder. ``--out`` defaults to ``<stem>.int8.onnx`` beside the model, where
``stereo-rcnn serve --backend onnxruntime-int8`` looks for it.
"""

from __future__ import annotations

import argparse
import json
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
    from export.onnx_export import read_metadata
    from export.quantize import CalibrationError, calibration_pairs, quantize_int8, synthetic_calibration_pairs
    from model.config import config_from_dict

    model = Path(args.model)
    if not model.is_file():
        raise FileNotFoundError(f"--model {model}: no such file")
    out = Path(args.out) if args.out else model.with_name(model.stem + ".int8.onnx")
    if out.suffix.lower() != ".onnx" or out.resolve() == model.resolve():
        raise ValueError(f"--out {out}: expected a new .onnx file name")
    meta = read_metadata(model)
    if "stereo_rcnn.quantization" in meta:
        raise ValueError(f"--model {model} is already quantised")
    try:
        cfg = config_from_dict(json.loads(meta["stereo_rcnn.config"]))
    except (KeyError, ValueError, TypeError) as exc:
        raise ValueError(f"--model {model}: no usable stereo_rcnn.config metadata ({exc})") from None
    if args.calibration_data:
        calib = calibration_pairs(args.calibration_data, cfg, args.calibration_count, args.calibration_split,
                                  progress=True)
    elif args.calibration_split:
        raise CalibrationError("--calibration-split needs --calibration-data")
    else:
        calib = synthetic_calibration_pairs(cfg, args.calibration_count, args.seed, progress=True)
    q = quantize_int8(model, out, calib)
    print(f"quantize: {out} ({q['bytes'] / 1e6:.1f} MB, {q['num_quantized_conv']}/{q['num_conv']} Conv int8, "
          f"{len(calib)} calibration pairs)")
    return 0
