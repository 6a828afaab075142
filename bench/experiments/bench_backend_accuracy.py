"""Accuracy gate of the inference backends: KITTI AP of each backend against the fp32 reference.

Every backend runs the same float32 model file (``onnxruntime-int8`` its ``<stem>.int8.onnx``,
made with ``stereo-rcnn quantize`` when missing) through the whole /detect pipeline
(:class:`service.inference.detector.Detector`, alignment on) over a synthetic validation set with labels; the
frames alternate between backends. ``stereo-rcnn evaluate``'s code scores each one (Car, R40).

Gate for a non-fp32 backend to become the default: AP_2d@0.7 within 0.5 points and AP_3d@0.5
within 1 point of fp32 (moderate, R40). Every row (2D, AOS, BEV, 3D; easy/moderate/hard) is
reported. Also reported: the share of the reference's objects (score >= 0.5) that the backend
returns with a left box at IoU >= 0.9, the network's p50 wall time and the pipeline's p50 CPU time
(all threads; less sensitive than wall time to other jobs on a shared machine).

    python -m bench.experiments.bench_backend_accuracy --model M.onnx [--backends onnxruntime-int8 openvino]
        [--data DIR | --synthetic 100 --seed 12] [--limit N] [--threads 2] [--json OUT]

The synthetic default is the validation set the training runs of docs/MODEL.md are scored on
(seed 12, all frames in val); calibration uses other frames (``stereo-rcnn quantize --seed``).
"""

from __future__ import annotations

from bench import common

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from geometry.kitti.dataset import KittiFolder
from geometry.eval.kitti_eval import evaluate_folders
from service.inference.backends.onnxruntime import int8_sibling
from service.inference.detector import Detector
from service.inference.results import result_document, result_kitti_text

REFERENCE = "onnxruntime"
GATE = {"2d@0.7": 0.5, "3d@0.5": 1.0}  # allowed drop in points, moderate, R40
ROWS = ("2d@0.7", "aos", "bev@0.5", "bev@0.7", "3d@0.5", "3d@0.7", "stereo2d@0.7")


def ensure_int8(model: Path) -> Path:
    """The model's int8 sibling, quantised here (synthetic calibration) when missing."""
    sibling = int8_sibling(model)
    if not sibling.is_file():
        subprocess.run([sys.executable, "-m", "stereo_rcnn.cli", "quantize", "--model", str(model)], check=True,
                       cwd=common.REPO)
    return sibling


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area = lambda x: np.prod(np.clip(x[:, 2:] - x[:, :2], 0, None), axis=1)  # noqa: E731
    return inter / np.maximum(area(a)[:, None] + area(b)[None, :] - inter, 1e-9)


def object_match(ref, other, min_score: float = 0.5, min_iou: float = 0.9) -> tuple[int, int]:
    """(reference objects with score >= min_score, of them returned with a same-label left box at IoU >= min_iou)."""
    keep = ref.scores >= min_score
    if not keep.any():
        return 0, 0
    if not len(other):
        return int(keep.sum()), 0
    iou = box_iou(ref.boxes_left[keep], other.boxes_left)
    iou[ref.labels[keep][:, None] != other.labels[None, :]] = 0.0
    return int(keep.sum()), int((iou.max(axis=1) >= min_iou).sum())


def run(model: Path, backends: list[str], data: Path, frame_ids: list[str], threads: int) -> dict:
    names = [REFERENCE] + [b for b in backends if b != REFERENCE]
    if "onnxruntime-int8" in names:
        ensure_int8(model)
    detectors = {b: Detector(model, intra_op_threads=threads, backend=b) for b in names}
    folder = KittiFolder(data)
    out = {b: {"net_ms": [], "cpu_ms": [], "ref_objects": 0, "matched": 0} for b in names}
    with tempfile.TemporaryDirectory(prefix="backend_gate_") as tmp:
        preds = {b: Path(tmp) / b for b in names}
        for p in preds.values():
            p.mkdir()
        for k, fid in enumerate(tqdm(frame_ids, desc="frames", unit="frame")):
            left, right = folder.read_left(fid), folder.read_right(fid)
            stereo = folder.calib(fid).stereo
            results = {}
            order = names if k % 2 == 0 else names[::-1]  # alternate: drift in load hits all alike
            for b in order:
                det = detectors[b]
                c0 = time.process_time()
                result = det.detect(left, right, stereo, align=True)
                results[b] = result
                out[b]["net_ms"].append(result.timing_ms["network"])
                out[b]["cpu_ms"].append((time.process_time() - c0) * 1e3)  # the pipeline's CPU, all threads
                (preds[b] / f"{fid}.txt").write_text(result_kitti_text(result, det.info))
                (preds[b] / f"{fid}.json").write_text(json.dumps(result_document(result, det.info)))
            for b in names:
                n, m = object_match(results[REFERENCE].detections, results[b].detections)
                out[b]["ref_objects"] += n
                out[b]["matched"] += m
        split = Path(tmp) / "split.txt"
        split.write_text("".join(f + "\n" for f in frame_ids))
        for b in names:
            car = evaluate_folders(data, preds[b], split=str(split))["Car"]["R40"]
            out[b]["ap"] = {row: car[row] for row in ROWS if row in car}
    ref_ap = out[REFERENCE]["ap"]
    for b in names:
        r = out[b]
        r["precision"] = detectors[b].info.backend.precision
        r["net_p50_ms"] = float(np.median(r.pop("net_ms")))
        r["pipeline_cpu_p50_ms"] = float(np.median(r.pop("cpu_ms")))
        r["match_share"] = r["matched"] / r["ref_objects"] if r["ref_objects"] else None
        r["delta"] = {row: [float(x - y) for x, y in zip(r["ap"][row], ref_ap[row])] for row in r["ap"]}
        drops = {row: -r["delta"][row][1] for row in GATE}
        r["gate"] = {"drops_moderate": drops, "pass": all(drops[row] <= GATE[row] for row in GATE)}
    return {"model": str(model), "data": str(data), "frames": len(frame_ids), "threads": threads,
            "load_average": common.load_average(), "backends": out}


def markdown(res: dict) -> str:
    b = res["backends"]
    lines = [f"Model `{res['model']}`, {res['frames']} frames of `{res['data']}`, Car, R40, "
             f"easy / moderate / hard; change against `{REFERENCE}` (fp32) in points.", "",
             "| backend | precision | " + " | ".join(ROWS) + " | gate (2d@0.7 drop <= 0.5, 3d@0.5 drop <= 1) |"
             " objects kept (score >= 0.5, IoU >= 0.9) |",
             "|---|---|" + "---|" * len(ROWS) + "---|---|"]
    for name, r in b.items():
        cells = []
        for row in ROWS:
            ap = r["ap"].get(row)
            if ap is None:
                cells.append("")
            elif name == REFERENCE:
                cells.append(" / ".join(f"{x:.1f}" for x in ap))
            else:
                cells.append(" / ".join(f"{x:.1f}" for x in ap) + " (" +
                             " / ".join(f"{d:+.1f}" for d in r["delta"][row]) + ")")
        gate = "reference" if name == REFERENCE else (
            ("**pass**" if r["gate"]["pass"] else "**fail**") + " (drops " +
            ", ".join(f"{k} {v:+.2f}" for k, v in r["gate"]["drops_moderate"].items()) + ")")
        share = "" if name == REFERENCE else f"{r['matched']}/{r['ref_objects']} ({100 * (r['match_share'] or 0):.0f} %)"
        lines.append(f"| {name} | {r['precision']} | " + " | ".join(cells) + f" | {gate} | {share} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True, help="float32 ONNX model")
    p.add_argument("--backends", nargs="+", default=["onnxruntime-int8", "openvino"])
    p.add_argument("--data", default=None, help="KITTI-layout folder with labels (default: synthetic)")
    p.add_argument("--split", default=None, help="ImageSets name or list file of --data (default: every frame)")
    p.add_argument("--synthetic", type=int, default=100, help="synthetic validation frames (without --data)")
    p.add_argument("--seed", type=int, default=12, help="seed of the synthetic validation set")
    p.add_argument("--limit", type=int, default=None, help="only the first N frames")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    data = Path(args.data) if args.data else common.synthetic_dataset(args.synthetic, args.seed)
    ids = KittiFolder(data).split_ids(args.split)[: args.limit]
    res = run(Path(args.model), args.backends, data, ids, args.threads)
    print(markdown(res))
    if args.json:
        common.write_json(Path(args.json), res)
    return 0 if all(r["gate"]["pass"] for r in res["backends"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
