"""``stereo-rcnn export --checkpoint CKPT --out MODEL.onnx [--quantize int8 --calibration-data DIR] [--check]``.

Writes one ONNX graph (opset 18, see export/onnx_export.py) for any checkpoint ``train`` writes.
With ``--quantize int8`` the convolutions are statically quantised (export/quantize.py): ``--out``
is then the int8 graph and the float32 graph is kept beside it as ``<stem>.fp32.onnx``.
``--check`` runs PyTorch and onnxruntime on the same pairs (export/parity.py) and exits 1 unless
the float32 graph gives identical detection sets; the int8 graph's agreement is reported only.
The steps run in :func:`export.pipeline.run_export_pipeline`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from geometry.errors import UsageError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="a checkpoint written by `stereo-rcnn train` (.pt)")
    p.add_argument("--out", required=True, help="the ONNX file to write")
    p.add_argument("--quantize", choices=("int8",), default=None,
                   help="static int8 quantisation of the convolutions (needs --calibration-data)")
    p.add_argument("--calibration-data", default=None, help="KITTI-layout folder whose images calibrate int8")
    p.add_argument("--calibration-count", type=int, default=32, help="calibration pairs (default 32)")
    p.add_argument("--calibration-split", default=None,
                   help="ImageSets name or list file for calibration (default: every frame)")
    p.add_argument("--silhouette-data", default=None,
                   help="KITTI-layout folder whose labels set the box silhouette (default: the checkpoint's)")
    p.add_argument("--silhouette-split", default="train", help="split of --silhouette-data (default train)")
    p.add_argument("--check", action="store_true",
                   help="compare onnxruntime with PyTorch on test pairs; exit 1 on any difference")
    p.add_argument("--name", default=None, help="model name in the metadata (default stereo-rcnn-<preset>)")
    p.add_argument("--model-version", default=None, help="model version in the metadata")
    p.add_argument("--threads", type=int, default=None, help="torch and onnxruntime CPU threads")
    p.add_argument("--json", default=None, help="write the export record (sizes, times, check) here")


def run(args: argparse.Namespace) -> int:
    if args.quantize and not args.calibration_data:
        raise UsageError("--quantize int8 needs --calibration-data DIR")
    if args.calibration_data and not args.quantize:
        raise UsageError("--calibration-data is only used with --quantize int8")
    checkpoint = Path(args.checkpoint)
    if not checkpoint.is_file():
        raise FileNotFoundError(f"--checkpoint {checkpoint}: no such file")
    out = Path(args.out)
    if out.suffix.lower() != ".onnx":
        raise UsageError(f"--out {out}: expected a .onnx file name")

    from export.pipeline import run_export_pipeline

    result = run_export_pipeline(
        checkpoint, out, quantize=args.quantize, calibration_data=args.calibration_data,
        calibration_count=args.calibration_count, calibration_split=args.calibration_split,
        silhouette_data=args.silhouette_data, silhouette_split=args.silhouette_split, check=args.check,
        name=args.name, version=args.model_version, threads=args.threads)
    record = result.record
    fp32 = record["fp32"]
    print(f"export: {result.fp32_path} ({fp32['bytes'] / 1e6:.1f} MB, preset {record['preset']}) "
          f"in {fp32['seconds']:.1f} s")
    for c, fit in record.get("box_silhouette", {}).items():
        print(f"export: box silhouette of {c} (left, top, right, bottom) "
              f"{[round(v, 4) for v in fit['fractions']]} from {fit['labels']} labels")
    if args.quantize:
        q = record["int8"]
        print(f"export: {out} int8 ({q['bytes'] / 1e6:.1f} MB, {q['num_quantized_conv']}/{q['num_conv']} Conv quantised)")
    if args.check:
        print("check (float32 graph vs PyTorch):")
        print(result.parity.summary())
        if args.quantize:
            print("int8 graph vs PyTorch (informational):")
            for r in result.int8_parity:
                print(f"  {r.name}: torch {r.num_torch} / int8 {r.num_onnx} detections"
                      f"{'' if r.ok else ' (' + '; '.join(r.problems) + ')'}")
        print("check: " + ("passed" if result.ok else "FAILED"))
    if args.json:
        Path(args.json).write_text(json.dumps(record, indent=2, default=float))
    return 0 if result.ok else 1
