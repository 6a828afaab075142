"""The same network detections scored with and without the box silhouette (docs/GEOMETRY.md 1b).

    python -m bench.experiments.silhouette_ablation --model service/models/default.onnx --data VAL_DIR \
        --fit-data TRAIN_DIR --limit 200 [--scales 0.7,1.3]

The network runs once per frame (``Detector.detect(..., align=False)``); the geometry then runs
per variant: boxes taken as projected boxes, the silhouette fitted on ``--fit-data``'s training
labels, and that silhouette scaled. Prints R40 moderate AP rows.
"""

from __future__ import annotations

import argparse

import numpy as np
from tqdm import tqdm

from geometry.kitti.dataset import KittiFolder
from geometry.eval.kitti_eval import evaluate
from geometry.pipeline.objects3d import estimate_objects
from geometry.kitti.records import kitti_objects
from geometry.pipeline.silhouette import fit_box_silhouette_folder
from service.inference.detector import Detector

ROWS = ("2d@0.7", "aos", "bev@0.5", "3d@0.5", "bev@0.7", "3d@0.7")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", required=True)
    p.add_argument("--data", required=True, help="KITTI-layout folder with labels (its --split is scored)")
    p.add_argument("--split", default="val")
    p.add_argument("--fit-data", required=True, help="folder whose training labels give the silhouette")
    p.add_argument("--fit-split", default="train")
    p.add_argument("--limit", type=int, default=200)
    p.add_argument("--scales", default="0.7,1.3")
    p.add_argument("--no-align", action="store_true")
    args = p.parse_args()
    detector = Detector(args.model, intra_op_threads=1)
    silhouette, counts = fit_box_silhouette_folder(args.fit_data, args.fit_split, tuple(detector.class_names))
    print(f"silhouette {np.round(silhouette, 4).tolist()} from {counts.tolist()} labels")
    folder = KittiFolder(args.data)
    ids = folder.split_ids(args.split)[: args.limit]
    frames = []
    for fid in tqdm(ids, desc="network", unit="frame"):
        left, right = folder.read_left(fid), folder.read_right(fid)
        stereo = folder.calib(fid).stereo
        frames.append((fid, detector.detect(left, right, stereo, align=False).detections, stereo))
    gts = [folder.labels(fid) for fid in ids]
    variants = {"boxes taken as projected boxes": None, "silhouette": silhouette}
    variants.update({f"silhouette x{s}": silhouette * float(s) for s in args.scales.split(",") if s})
    print("| variant | " + " | ".join(ROWS) + " |")
    for name, sil in variants.items():
        preds = []
        for fid, dets, stereo in tqdm(frames, desc=name, unit="frame", leave=False):
            left, right = folder.read_left(fid), folder.read_right(fid)
            objs = estimate_objects(dets, stereo, left, right, align=not args.no_align, silhouette=sil)
            preds.append(kitti_objects(dets, objs, tuple(detector.class_names)))
        m = evaluate(gts, preds)["Car"]["R40"]
        print(f"| {name} | " + " | ".join(f"{m[r][1]:.2f}" for r in ROWS) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
