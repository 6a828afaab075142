"""What a user gets from the real server: precision and recall of ``objects``, AP of everything returned.

Starts ``stereo-rcnn serve`` with its defaults (the packaged model, or ``--model``) on 127.0.0.1 and
POSTs every frame of a labelled KITTI-layout set, one at a time, as a user would: the PNGs and the
calib file, or with ``--raw`` the pair made raw (distorted, each camera rotated by up to 0.6 degree,
a rig drawn per frame from ``--seed``; :mod:`geometry.synth.raw_pairs`) with its OpenCV stereo
calibration, which the server rectifies itself. Raw answers come in the raw left frame and are
rotated back into the labels' frame before scoring.

Reported, on the objects of ``objects`` (the default thresholds):

- precision: the share with 3D IoU >= 0.5 with a labelled car (greedy 2D match, as the evaluation);
- recall: the share of the moderate cars (KITTI: height >= 25 px, occlusion <= 1, truncation
  <= 0.3) that one of them matches (2D IoU >= 0.5), and that one of them matches with 3D IoU >= 0.5;

and the KITTI tables of ``objects`` and ``uncertain`` together ranked by ``score_3d`` (the answers
are written as a ``predict`` folder under ``--out`` and scored by ``stereo-rcnn evaluate``).

    python -m bench.server_accuracy --data VAL --split val [--raw] [--limit N] [--out build/bench/server_accuracy]
"""

from __future__ import annotations

from bench import common  # noqa: I001 - first: pins the BLAS threads before numpy loads

if __name__ == "__main__":
    common.pin_threads(common.threads_from_argv(default=2))

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

MIN_IOU_3D = 0.5
MODERATE = (25.0, 1, 0.3)  # minimum height (px), maximum occlusion, maximum truncation


def _raw_request(folder, fid: str, rng: np.random.Generator):
    """(left PNG, right PNG, OpenCV YAML, Ql) of a frame made raw by a rig drawn from ``rng``."""
    import cv2

    from geometry.calib import RectifiedStereo
    from geometry.synth.raw_pairs import RawRig, make_raw_pair

    calib = folder.calib(fid)
    stereo = RectifiedStereo(calib.P2, calib.P3)
    rig = RawRig.draw(rng)
    left = cv2.imread(str(folder.left_path(fid)), cv2.IMREAD_COLOR)
    right = cv2.imread(str(folder.right_path(fid)), cv2.IMREAD_COLOR)
    raw_left, raw_right, yaml = make_raw_pair(left, right, stereo, rig)
    png = lambda im: cv2.imencode(".png", im, [cv2.IMWRITE_PNG_COMPRESSION, 1])[1].tobytes()  # noqa: E731
    return png(raw_left), png(raw_right), yaml.encode(), rig.Ql


def _to_label_frame(record: dict, q: np.ndarray) -> dict:
    """A raw-frame record in the rectified (label) frame, ``x_rect = Ql^T x_raw`` (``Ql``: the rig's
    left rotation); the yaw from the heading's projection onto the rectified x-z plane."""
    loc = q.T @ np.asarray(record["location"], np.float64)
    ry = float(record["rotation_y"])
    heading = q.T @ np.array([math.cos(ry), 0.0, -math.sin(ry)])
    ry_rect = math.atan2(-heading[2], heading[0])
    alpha = ry_rect - math.atan2(loc[0], loc[2])
    return {**record, "location": loc.tolist(), "rotation_y": ry_rect,
            "alpha": math.atan2(math.sin(alpha), math.cos(alpha))}


def _line(r: dict, score: float) -> str:
    d = r["dimensions"]
    values = [r["alpha"], *r["box_left"], d["height"], d["width"], d["length"], *r["location"], r["rotation_y"], score]
    return f"{r['class']} -1 -1 " + " ".join(f"{v:.4f}" for v in values) + "\n"


def _boxes_3d(records: list[dict]) -> np.ndarray:
    return np.array([[*r["location"], r["dimensions"]["height"], r["dimensions"]["width"], r["dimensions"]["length"],
                      r["rotation_y"]] for r in records], np.float64).reshape(-1, 7)


def precision_recall(frames: list[tuple[list[dict], list]]) -> dict:
    """Precision and moderate recall of the ``objects`` of each frame (records, labels)."""
    from geometry.eval.confidence_fit import match_boxes
    from geometry.eval.diagnose import match_to_labels
    from geometry.iou3d import iou3d_pairs
    from geometry.kitti.labels import labels_to_arrays

    reported = right = moderate = found = found_right = 0
    for records, labels in frames:
        recs = [r for r in records if r.get("location") is not None]
        boxes = _boxes_3d(recs)
        left = np.array([r["box_left"] for r in recs], np.float64).reshape(-1, 4)
        scores = np.array([r["score"] for r in recs], np.float64)
        iou, _ = match_boxes(np.array([r["class"] for r in recs]), left, scores, boxes, np.ones(len(recs), bool), labels)
        reported += len(recs)
        right += int((iou >= MIN_IOU_3D).sum())
        cars = [lab for lab in labels if lab.type == "Car"]
        if not cars:
            continue
        arr = labels_to_arrays(cars)
        height = arr["bbox"][:, 3] - arr["bbox"][:, 1]
        is_moderate = (height >= MODERATE[0]) & (arr["occluded"] <= MODERATE[1]) & (arr["truncated"] <= MODERATE[2])
        moderate += int(is_moderate.sum())
        # the car each Car box matched (as the precision's matching), and with what 3D IoU
        car_rows = np.flatnonzero(np.array([r["class"] == "Car" for r in recs], bool))
        match = match_to_labels(left[car_rows], scores[car_rows], arr["bbox"])
        hit = match >= 0
        matched, car_iou = np.zeros(len(cars), bool), np.zeros(len(cars))
        if hit.any():
            g = match[hit]
            matched[g] = True
            car_iou[g] = iou3d_pairs(boxes[car_rows[hit]],
                                     np.c_[arr["location"][g], arr["dimensions"][g], arr["rotation_y"][g]])
        found += int((matched & is_moderate).sum())
        found_right += int((matched & is_moderate & (car_iou >= MIN_IOU_3D)).sum())
    return {"objects": reported, "right_at_0.5": right, "precision": right / max(reported, 1),
            "moderate_cars": moderate, "moderate_found": found, "recall_moderate": found / max(moderate, 1),
            "moderate_found_right": found_right, "recall_moderate_right": found_right / max(moderate, 1)}


def run(data: Path, split: str, raw: bool, limit: int | None, out: Path, seed: int, model: Path | None,
        threads: int) -> dict:
    import httpx

    from geometry.eval.kitti_eval import evaluate_folders
    from geometry.kitti.dataset import KittiFolder, select_frames

    folder = KittiFolder(data)
    ids = select_frames(folder, split, limit)
    pred = out / "predictions"
    pred.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    frames, thresholds, returned = [], None, 0
    with common.Server(model or common.REPO / "service" / "models" / "default.onnx", threads=threads) as server:
        with httpx.Client(timeout=300) as client:
            for fid in tqdm(ids, desc="server", unit="frame"):
                if raw:
                    left, right, calib, q = _raw_request(folder, fid, rng)
                else:
                    left, right = folder.left_path(fid).read_bytes(), folder.right_path(fid).read_bytes()
                    calib, q = (folder.dir / "calib" / f"{fid}.txt").read_bytes(), None
                files = {"left": ("left.png", left, "image/png"), "right": ("right.png", right, "image/png"),
                         "calib": ("calib.yml" if raw else "calib.txt", calib, "text/plain")}
                res = client.post(server.url + "/detect", files=files)
                if res.status_code != 200:
                    raise RuntimeError(f"frame {fid}: HTTP {res.status_code} {res.text[:300]}")
                doc = res.json()
                thresholds = doc.get("thresholds")
                objects, uncertain = doc["objects"], doc.get("uncertain", [])
                if raw:
                    objects = [_to_label_frame(r, q) for r in objects]
                    uncertain = [_to_label_frame(r, q) for r in uncertain]
                everything = [r for r in objects + uncertain if r.get("location") is not None]
                returned += len(everything)
                everything.sort(key=lambda r: -(r["score_3d"] if r.get("score_3d") is not None else r["score"]))
                (pred / f"{fid}.txt").write_text("".join(
                    _line(r, r["score_3d"] if r.get("score_3d") is not None else r["score"]) for r in everything))
                (pred / f"{fid}.json").write_text(json.dumps({"frame_id": fid, "objects": everything}))
                frames.append((objects, folder.labels(fid)))
    split_file = out / "frames.txt"
    split_file.write_text("".join(f + "\n" for f in ids))
    tables = evaluate_folders(data, pred, split=split_file)
    return {"machine": common.machine_record(threads), "data": str(data), "frames": len(ids), "raw": raw,
            "seed": seed, "thresholds": thresholds, "returned": returned, **precision_recall(frames),
            "kitti_objects_and_uncertain_by_score_3d": tables}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True, help="KITTI-layout folder with labels")
    p.add_argument("--split", default="val", help="ImageSets name or list file (default val)")
    p.add_argument("--limit", type=int, default=None, help="only the first N frames")
    p.add_argument("--raw", action="store_true", help="send each pair made raw, with its OpenCV calibration")
    p.add_argument("--seed", type=int, default=0, help="the raw rigs' random stream (default 0)")
    p.add_argument("--model", type=Path, default=None, help="ONNX model (default: the packaged one)")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime threads of the server (default 2)")
    p.add_argument("--out", type=Path, default=common.CACHE / "server_accuracy", help="output folder")
    args = p.parse_args()
    from geometry.eval.kitti_eval import format_table

    result = run(args.data, args.split, args.raw, args.limit, args.out, args.seed, args.model, args.threads)
    (args.out / "result.json").write_text(json.dumps(result, indent=2))
    print(format_table(result["kitti_objects_and_uncertain_by_score_3d"]), end="")
    print(json.dumps({k: v for k, v in result.items() if k not in ("kitti_objects_and_uncertain_by_score_3d",
                                                                    "machine")}, indent=2))
    print(f"written to {args.out / 'result.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
