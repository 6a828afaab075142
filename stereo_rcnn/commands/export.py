"""``stereo-rcnn export --checkpoint CKPT --out MODEL.onnx [--quantize int8 --calibration-data DIR] [--check]``.

Writes one ONNX graph (opset 18, see export/onnx_export.py) for any checkpoint ``train`` writes.
With ``--quantize int8`` the convolutions are statically quantised (export/quantize.py): ``--out``
is then the int8 graph and the float32 graph is kept beside it as ``<stem>.fp32.onnx``.
``--check`` runs PyTorch and onnxruntime on the same pairs (export/parity.py) and exits 1 unless
the float32 graph gives identical detection sets; the int8 graph's agreement is reported only.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tqdm import tqdm

from stereo_rcnn.cli import UsageError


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

    import torch

    from export.onnx_export import export_checkpoint
    from export.parity import check_parity, compare_detections, default_check_pairs, make_session, run_onnx, run_torch

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    threads = args.threads or 1
    fp32_out = out.with_name(out.stem + ".fp32.onnx") if args.quantize else out
    steps = 1 + bool(args.quantize) + bool(args.check)
    record: dict = {}
    ok = True
    with tqdm(total=steps, desc="export", unit="step") as bar:
        bar.set_postfix_str("torch.export + ONNX conversion")
        exported, model, cfg = export_checkpoint(checkpoint, fp32_out, name=args.name, version=args.model_version,
                                                silhouette_data=args.silhouette_data,
                                                silhouette_split=args.silhouette_split)
        record["fp32"] = {k: exported[k] for k in ("path", "seconds", "bytes")}
        if "box_silhouette" in exported:
            record["box_silhouette"] = exported["box_silhouette"]
        record["preset"] = cfg.name
        bar.update(1)
        if args.quantize:
            from export.quantize import calibration_pairs, quantize_int8

            bar.set_postfix_str("int8 calibration")
            calib = calibration_pairs(args.calibration_data, cfg, args.calibration_count, args.calibration_split)
            record["int8"] = quantize_int8(fp32_out, out, calib)
            bar.update(1)
        if args.check:
            bar.set_postfix_str("parity check")
            pairs = default_check_pairs(cfg)
            report = check_parity(model, str(fp32_out), pairs, threads=threads)
            record["check"] = report.as_dict()
            ok = report.ok
            if args.quantize:
                session = make_session(out, threads)
                int8 = [compare_detections(name, run_torch(model, left, right), run_onnx(session, left, right),
                                           int(left.shape[2]), int(left.shape[3]))
                        for name, left, right in pairs]
                record["check_int8"] = [r.as_dict() for r in int8]
            bar.update(1)
    print(f"export: {fp32_out} ({exported['bytes'] / 1e6:.1f} MB, preset {cfg.name}) in {exported['seconds']:.1f} s")
    for c, fit in exported.get("box_silhouette", {}).items():
        print(f"export: box silhouette of {c} (left, top, right, bottom) "
              f"{[round(v, 4) for v in fit['fractions']]} from {fit['labels']} labels")
    if args.quantize:
        q = record["int8"]
        print(f"export: {out} int8 ({q['bytes'] / 1e6:.1f} MB, {q['num_quantized_conv']}/{q['num_conv']} Conv quantised)")
    if args.check:
        print("check (float32 graph vs PyTorch):")
        print(report.summary())
        if args.quantize:
            print("int8 graph vs PyTorch (informational):")
            for r in int8:
                print(f"  {r.name}: torch {r.num_torch} / int8 {r.num_onnx} detections"
                      f"{'' if r.ok else ' (' + '; '.join(r.problems) + ')'}")
        print("check: " + ("passed" if ok else "FAILED"))
    if args.json:
        Path(args.json).write_text(json.dumps(record, indent=2, default=float))
    return 0 if ok else 1
