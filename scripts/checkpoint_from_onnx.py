"""Rebuild a weights-only checkpoint from an exported graph, for re-exporting it with the current
exporter when its float32 training checkpoint is gone:

    python scripts/checkpoint_from_onnx.py MODEL.onnx OUT.pt
    stereo-rcnn export --checkpoint OUT.pt --out NEW.onnx --check --name NAME --model-version VERSION

The weights, config and training record come from the graph (:mod:`export.from_onnx`). The rebuilt
model must reproduce the graph's detections on the export check's pairs (``export.parity``) before
anything is written; otherwise, and for a file that is not such a graph, it exits 2 with one line.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from export.from_onnx import RebuildError, checkpoint_from_onnx
from export.parity import check_parity, default_check_pairs


def main(src: str, dst: str) -> int:
    if not Path(src).is_file():
        print(f"checkpoint_from_onnx: {src}: no such file", file=sys.stderr)
        return 2
    try:
        model, cfg, ckpt = checkpoint_from_onnx(src)
    except RebuildError as exc:
        print(f"checkpoint_from_onnx: {exc}", file=sys.stderr)
        return 2
    report = check_parity(model, src, default_check_pairs(cfg))
    if not report.ok:
        print(f"checkpoint_from_onnx: the rebuilt model does not reproduce {src}: {report.summary()}", file=sys.stderr)
        return 2
    Path(dst).parent.mkdir(parents=True, exist_ok=True)
    torch.save(ckpt, dst)
    print(f"wrote {dst}: step {ckpt['step']}; reproduces {src} ({report.summary()})")
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 3:
        print("usage: checkpoint_from_onnx.py MODEL.onnx OUT.pt", file=sys.stderr)
        raise SystemExit(2)
    raise SystemExit(main(*sys.argv[1:]))
