"""Write a weights-only copy of a training checkpoint, small enough to commit.

    python scripts/slim_checkpoint.py RUN/last.pt OUT.pt

Keeps the model weights (float16: the lite preset is ~9.7 MB instead of 58 MB), config, step,
epoch, uncertainty weights, metrics and run options; drops the optimizer moments. Copied to
``NEWRUN/last.pt`` it resumes with ``stereo-rcnn train --resume``: the weights load back into float32
and the optimizer starts afresh (its moments rebuild within a few hundred steps).
"""

from __future__ import annotations

import sys

import torch


def main(src: str, dst: str) -> int:
    ckpt = torch.load(src, map_location="cpu", weights_only=False)
    ckpt["model"] = {k: v.half() if v.is_floating_point() else v for k, v in ckpt["model"].items()}
    ckpt["optimizer"] = None
    torch.save(ckpt, dst)
    print(f"wrote {dst}: step {ckpt['step']}, {sum(v.numel() for v in ckpt['model'].values()):,} values")
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 3:
        print("usage: slim_checkpoint.py RUN/last.pt OUT.pt", file=sys.stderr)
        raise SystemExit(2)
    raise SystemExit(main(*sys.argv[1:]))
