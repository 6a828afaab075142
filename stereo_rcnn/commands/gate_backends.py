"""``stereo-rcnn gate-backends --model M.onnx --data DIR [--record OUT.onnx]``: the accuracy gate of the backends.

:mod:`service.batch.backend_gate` runs each backend and onnxruntime fp32 over the labelled frames
and compares their KITTI AP cell by cell; ``--record`` writes a copy of the model whose metadata
carries the result, which ``--backend auto`` reads (docs/SERVICE.md, "Backends").
"""

from __future__ import annotations

import argparse
from pathlib import Path

from service.batch.backend_gate import TOLERANCE_POINTS, gate_backends, write_model_with_gate
from service.inference.backends import BACKENDS
from service.inference.backends.auto import AUTO, REFERENCE


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, help="an ONNX model written by `stereo-rcnn export`")
    p.add_argument("--data", required=True, help="KITTI-layout folder with training/label_2")
    p.add_argument("--split", default="val", help="ImageSets name or list file (default val)")
    p.add_argument("--limit", type=int, default=None, help="only the first N frames of the split")
    choices = [b for b in BACKENDS if b not in (AUTO, REFERENCE)]
    p.add_argument("--backends", nargs="+", choices=choices, default=["openvino-mixed", "openvino"],
                   help="backends to compare with onnxruntime fp32 (default openvino-mixed openvino)")
    p.add_argument("--record", default=None, metavar="OUT",
                   help="write a copy of the model with the result in its metadata (stereo_rcnn.backend_gate)")
    p.add_argument("--threads", type=int, default=2, help="intra-op threads of each backend")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    if args.record is not None and not Path(args.record).parent.is_dir():
        raise ValueError(f"--record: folder {Path(args.record).parent} does not exist")
    gate = gate_backends(args.model, args.data, args.backends, split=args.split, limit=args.limit,
                         threads=args.threads, progress=not args.no_progress)
    print(f"{gate['frames']} frames; a backend passes when no cell is worse than {REFERENCE}'s by more "
          f"than {TOLERANCE_POINTS} points (Car, R40)")
    for name, ap in gate["ap"].items():
        cells = "  ".join(f"{cell} {' / '.join(f'{v:.2f}' for v in values)}" for cell, values in ap.items())
        verdict = "reference" if name == REFERENCE else (
            f"{'passed' if gate['backends'][name]['passed'] else 'FAILED'} "
            f"(worst drop {gate['backends'][name]['worst_drop']:+.2f})")
        print(f"{name:16s} {cells}  {verdict}")
    if args.record is not None:
        write_model_with_gate(args.model, args.record, gate)
        print(f"wrote {args.record}")
    return 0
