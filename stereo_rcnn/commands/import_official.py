"""``stereo-rcnn import-official --checkpoint OFFICIAL.pth --out CKPT.pt``: the authors' released
KITTI weights -> a checkpoint of this project (model/official/importer.py), for ``predict
--checkpoint``, ``export`` and, once exported, ``serve``. Exit 2 with one line naming the first
missing, extra or mis-shaped key."""

from __future__ import annotations

import argparse
import json


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="the release's file, e.g. stereo_rcnn_12_6477.pth")
    p.add_argument("--out", required=True, help="the checkpoint to write (.pt)")
    p.add_argument("--preset", default="official", choices=("official", "official-tiny"),
                   help="the architecture to map onto (official-tiny: the reduced-width test variant)")
    p.add_argument("--unsafe-pickle", action="store_true",
                   help="allow non-tensor objects in the pickle (runs code from the file: only for files you trust)")


def run(args: argparse.Namespace) -> int:
    from model.official.importer import import_official

    record = import_official(args.checkpoint, args.out, preset=args.preset, unsafe_pickle=args.unsafe_pickle)
    print(json.dumps(record))
    return 0
