"""Benchmark of ``stereo-rcnn evaluate``: a KITTI-val-sized set (3769 frames, ~10 detections each).

Generates the set in a temporary KITTI-layout folder (labels, calibs, right-image PNG headers,
prediction .txt and .json with right boxes), then times :func:`geometry.eval.kitti_eval.evaluate_folders`
on one core (set OMP_NUM_THREADS=1; numpy here is single-threaded for these operations anyway).

    python -m bench.bench_eval [--frames 3769] [--dets 10] [--seed 0] [--json OUT] [--in-memory]

Target: under 60 s for 3769 frames on one core.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from geometry.boxes3d import alpha_from_ry, corners_from_boxes
from geometry.calib import KITTI_P2, KITTI_P3, RectifiedStereo
from geometry.eval.kitti_eval import evaluate, evaluate_folders
from geometry.kitti.labels import KittiObject, format_labels

IMAGE_SIZE = (1242, 375)


def _project_boxes(P: np.ndarray, loc: np.ndarray, hwl: np.ndarray, ry: np.ndarray) -> np.ndarray:
    corners = corners_from_boxes(loc, hwl, ry)
    uvw = corners @ P[:, :3].T + P[:, 3]
    uv = uvw[..., :2] / np.maximum(uvw[..., 2:3], 0.1)
    box = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)
    box[:, [0, 2]] = np.clip(box[:, [0, 2]], 0, IMAGE_SIZE[0] - 1)
    box[:, [1, 3]] = np.clip(box[:, [1, 3]], 0, IMAGE_SIZE[1] - 1)
    return box


def make_frame(rng: np.random.Generator, n_dets: int) -> tuple[list[KittiObject], list[KittiObject], np.ndarray]:
    """One synthetic frame: labels (Cars, a Van, a Pedestrian, a DontCare), and detections
    (noisy copies of most labels plus false positives) with their right boxes."""
    n_obj = int(rng.integers(4, 10))
    types = rng.choice(["Car"] * 6 + ["Van", "Pedestrian"], size=n_obj)
    x = rng.uniform(-15, 15, n_obj)
    z = rng.uniform(5, 60, n_obj)
    hwl = np.where((types == "Pedestrian")[:, None], [1.75, 0.6, 0.8], [1.5, 1.6, 3.9]) * rng.uniform(0.9, 1.1, (n_obj, 3))
    ry = rng.uniform(-np.pi, np.pi, n_obj)
    loc = np.stack([x, np.full(n_obj, 1.65), z], axis=1)
    bbox = _project_boxes(KITTI_P2, loc, hwl, ry)
    alpha = alpha_from_ry(ry, x, z)
    gts = [KittiObject(str(types[i]), float(rng.choice([0.0, 0.2, 0.4])), int(rng.integers(0, 3)),
                       float(alpha[i]), tuple(map(float, bbox[i])), tuple(map(float, hwl[i])),
                       tuple(map(float, loc[i])), float(ry[i])) for i in range(n_obj)]
    gts.append(KittiObject("DontCare", -1.0, -1, -10.0, (600.0, 150.0, 650.0, 190.0), (-1.0, -1.0, -1.0),
                           (-1000.0, -1000.0, -1000.0), -10.0))
    # Detections: noisy copies of up to n_dets labels, the rest false positives.
    det_loc, det_hwl, det_ry, det_type = [], [], [], []
    for i in range(n_obj):
        if len(det_loc) < n_dets and rng.random() < 0.85:
            det_loc.append(loc[i] + rng.normal(0, [0.15, 0.05, 0.4]))
            det_hwl.append(hwl[i] * rng.uniform(0.9, 1.1, 3))
            det_ry.append(ry[i] + rng.normal(0, 0.2))
            det_type.append("Car" if types[i] != "Pedestrian" else "Pedestrian")
    n_fp = n_dets - len(det_loc)
    while len(det_loc) < n_dets:
        det_loc.append(np.array([rng.uniform(-15, 15), 1.65, rng.uniform(5, 60)]))
        det_hwl.append(np.array([1.5, 1.6, 3.9]))
        det_ry.append(rng.uniform(-np.pi, np.pi))
        det_type.append("Car")
    dl, dh, dr = np.array(det_loc), np.array(det_hwl), np.array(det_ry)
    dbox = _project_boxes(KITTI_P2, dl, dh, dr)
    rbox = _project_boxes(KITTI_P3, dl, dh, dr)
    dalpha = alpha_from_ry(dr, dl[:, 0], dl[:, 2])
    # A plausible detector: true detections score higher than false positives on average.
    scores = np.concatenate([rng.uniform(0.4, 1.0, len(det_loc) - n_fp), rng.uniform(0.05, 0.7, n_fp)])
    dets = [KittiObject(det_type[i], -1.0, -1, float(dalpha[i]), tuple(map(float, dbox[i])),
                        tuple(map(float, dh[i])), tuple(map(float, dl[i])), float(dr[i]), float(scores[i]))
            for i in range(n_dets)]
    return gts, dets, rbox


def write_dataset(root: Path, frames: list, n_frames: int) -> tuple[Path, Path]:
    """KITTI layout under root/gt and predict output under root/pred."""
    train = root / "gt" / "training"
    for sub in ("image_2", "image_3", "label_2", "calib"):
        (train / sub).mkdir(parents=True)
    (root / "gt" / "ImageSets").mkdir()
    pred = root / "pred"
    pred.mkdir()
    png = cv2.imencode(".png", np.zeros((IMAGE_SIZE[1], IMAGE_SIZE[0], 3), np.uint8))[1].tobytes()
    calib_text = RectifiedStereo(KITTI_P2, KITTI_P3).to_kitti_calib().to_text()
    ids = [f"{i:06d}" for i in range(n_frames)]
    for fid, (gts, dets, rbox) in zip(ids, frames):
        for sub in ("image_2", "image_3"):
            (train / sub / f"{fid}.png").write_bytes(png)
        (train / "calib" / f"{fid}.txt").write_text(calib_text)
        (train / "label_2" / f"{fid}.txt").write_text(format_labels(gts))
        (pred / f"{fid}.txt").write_text(format_labels(dets))
        records = [{"class": d.type, "score": d.score, "box_left": list(d.bbox), "box_right": rbox[k].tolist()}
                   for k, d in enumerate(dets)]
        (pred / f"{fid}.json").write_text(json.dumps({"objects": records}))
    (root / "gt" / "ImageSets" / "val.txt").write_text("\n".join(ids) + "\n")
    return root / "gt", pred


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=3769)
    ap.add_argument("--dets", type=int, default=10, help="detections per frame")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--in-memory", action="store_true", help="time evaluate() on in-memory frames only")
    ap.add_argument("--json", type=Path, help="write the timing and the metrics here")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    frames = [make_frame(rng, args.dets) for _ in range(args.frames)]
    if args.in_memory:
        gts = [f[0] for f in frames]
        t0 = time.perf_counter()
        res = evaluate(gts, [f[1] for f in frames], pred_right_boxes=[f[2] for f in frames],
                       calibs=[KITTI_P3] * args.frames, image_sizes=[IMAGE_SIZE] * args.frames, progress=True)
        seconds = time.perf_counter() - t0
        mode = "in-memory evaluate()"
    else:
        with tempfile.TemporaryDirectory(prefix="bench_eval_") as tmp:
            gt_root, pred = write_dataset(Path(tmp), frames, args.frames)
            t0 = time.perf_counter()
            res = evaluate_folders(gt_root, pred, split="val", progress=True)
            seconds = time.perf_counter() - t0
        mode = "evaluate_folders() incl. reading files"
    n_dets = sum(len(f[1]) for f in frames)
    print(f"{mode}: {args.frames} frames, {n_dets} detections: {seconds:.2f} s "
          f"(target < 60 s on one core); Car R40 3d@0.7 = {res['Car']['R40']['3d@0.7']}")
    if args.json:
        args.json.write_text(json.dumps({"frames": args.frames, "detections": n_dets, "mode": mode,
                                         "seconds": seconds, "results": res}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
