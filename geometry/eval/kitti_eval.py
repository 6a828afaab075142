"""KITTI object-detection metrics: AP 2D, AOS, BEV and 3D at R11 and R40, and stereo AP.

The semantics are those of the official KITTI devkit (``cpp/evaluate_object.cpp``); where the
widespread Python port (traveller59's kitti-object-eval-python, second.pytorch ``eval.py``)
differs, this module follows the C++ devkit. docs/EVALUATION.md lists each point.

This module is the entry point: :func:`evaluate` (frames in memory), :func:`evaluate_folders`
(a ``predict`` output folder against a KITTI-layout dataset) and :func:`format_table`. What the
metrics are (classes, difficulties, R11/R40) lives in :mod:`geometry.eval.kitti_metrics`; how
detections are matched to the ground truth (the devkit's two passes, ignore rules, DontCare),
vectorised, in :mod:`geometry.eval.kitti_matching`.

Stereo AP (paper table 1): a detection matches a ground truth only if both its left box and its
right box overlap the object's left and right boxes by more than the threshold; the overlap used
for ranking candidates is the smaller of the two IoUs. KITTI labels carry no right box, so the
ground truth's right box is its 3D box projected with P3 and clipped to the image
(:func:`right_boxes_from_labels`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
from tqdm import tqdm

from geometry.boxes3d import corners_from_boxes
from geometry.eval.kitti_matching import (MatchConfig, ObjectArrays, dc_hits, ignore_flags, pair_overlaps,
                                          precision_curves)
from geometry.eval.kitti_metrics import CLASS_SPECS, DIFFICULTIES, ClassSpec, average_precision, metric_keys
from geometry.kitti.dataset import DatasetError, KittiFolder, png_size
from geometry.errors import GeometryError, KittiFormatError
from geometry.kitti.labels import KittiObject, labels_to_arrays, read_labels
from geometry.shapes import check_shape

# Placeholder alpha of a result line without orientation: the devkit then skips AOS entirely.
_INVALID_ALPHA = -10.0
# Depth (m) below which a ground-truth corner is projected as if it were at this depth when
# building right boxes: only heavily truncated objects reach it.
_MIN_PROJECTION_DEPTH_M = 0.1


# --- ground-truth right boxes ------------------------------------------------------------------
def right_boxes_from_labels(objects: Sequence[KittiObject], P3: np.ndarray,
                            image_size: tuple[int, int] | None) -> np.ndarray:
    """Right-image boxes of labelled objects: the 3D box projected with P3, then clipped.

    objects: N labels (bottom-centre location in ``rect``, dimensions h w l, rotation_y).
    P3: (3, 4) right camera projection from ``rect``. image_size: (W, H) of the right image; the
    box is clipped to ``[0, W-1] x [0, H-1]`` as KITTI's left boxes are (None: no clipping).
    Corners closer than 0.1 m are projected as if at 0.1 m. Returns (N, 4) float64 x1 y1 x2 y2.
    DontCare rows (placeholder 3D boxes) get meaningless boxes; the evaluation never uses them.
    """
    P3 = np.asarray(P3, dtype=np.float64)
    check_shape(P3, (3, 4), "P3")
    if not objects:
        return np.zeros((0, 4), dtype=np.float64)
    arr = labels_to_arrays(objects)
    corners = corners_from_boxes(arr["location"], arr["dimensions"], arr["rotation_y"])  # (N, 8, 3)
    uvw = corners @ P3[:, :3].T + P3[:, 3]
    depth = np.maximum(uvw[..., 2:3], _MIN_PROJECTION_DEPTH_M)
    uv = uvw[..., :2] / depth
    box = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)
    if image_size is not None:
        w, h = image_size
        box[:, [0, 2]] = np.clip(box[:, [0, 2]], 0.0, w - 1.0)
        box[:, [1, 3]] = np.clip(box[:, [1, 3]], 0.0, h - 1.0)
    return box


def _p3_of(calib: Any) -> np.ndarray:
    if hasattr(calib, "P3"):
        return np.asarray(calib.P3, dtype=np.float64)
    return np.asarray(calib, dtype=np.float64)


# --- evaluation of frames in memory -----------------------------------------------------------
def evaluate(gt_frames: Sequence[Sequence[KittiObject]], pred_frames: Sequence[Sequence[KittiObject]], *,
             classes: Iterable[str] = ("Car",),
             pred_right_boxes: Sequence[np.ndarray | None] | None = None,
             gt_right_boxes: Sequence[np.ndarray] | None = None,
             calibs: Sequence[Any] | None = None,
             image_sizes: Sequence[tuple[int, int] | None] | None = None,
             progress: bool = False) -> dict:
    """KITTI metrics of per-frame predictions against per-frame labels, in memory.

    gt_frames[f]: the label objects of frame f (all classes, DontCare included).
    pred_frames[f]: the detections of frame f, each with a ``score``.
    pred_right_boxes[f]: (len(pred_frames[f]), 4) right-image boxes x1 y1 x2 y2, or None (frame
    without right boxes). Stereo AP is computed only when every frame with detections has them.
    gt_right_boxes[f]: (len(gt_frames[f]), 4) right boxes of the labels; if not given they are
    projected from ``calibs[f]`` (a KittiCalib, a RectifiedStereo or P3 as a (3, 4) array) and
    clipped to ``image_sizes[f]`` = (W, H) (None: not clipped).
    Returns ``{class: {"R40": {key: [easy, moderate, hard]}, "R11": {...}}}`` (the layout of
    docs/EVALUATION.md, percent). ``aos`` is None when a detection has alpha = -10 (the devkit then skips AOS),
    ``stereo2d@...`` None when there are no right boxes.
    """
    classes = list(classes)
    for name in classes:
        if name not in CLASS_SPECS:
            raise GeometryError(f"cannot evaluate class {name!r}; known: {sorted(CLASS_SPECS)}")
    n_frames = len(gt_frames)
    if len(pred_frames) != n_frames:
        raise GeometryError(f"{n_frames} ground-truth frames but {len(pred_frames)} prediction frames")
    for f, objs in enumerate(pred_frames):
        for o in objs:
            if o.score is None:
                raise GeometryError(f"frame {f}: detection without a score ({o.type})")

    stereo = False
    if pred_right_boxes is not None:
        if len(pred_right_boxes) != n_frames:
            raise GeometryError(f"pred_right_boxes has {len(pred_right_boxes)} frames, expected {n_frames}")
        stereo = all(pred_right_boxes[f] is not None for f in range(n_frames) if len(pred_frames[f]))
    if stereo:
        for f in range(n_frames):
            rb = pred_right_boxes[f]
            if rb is not None and np.asarray(rb).reshape(-1, 4).shape[0] != len(pred_frames[f]):
                raise GeometryError(f"frame {f}: {np.asarray(rb).reshape(-1, 4).shape[0]} right boxes "
                                    f"for {len(pred_frames[f])} detections")
        if gt_right_boxes is None:
            if calibs is None:
                raise GeometryError("stereo AP needs gt_right_boxes or calibs (P3) to project the labels")
            sizes = image_sizes if image_sizes is not None else [None] * n_frames
            gt_right_boxes = [right_boxes_from_labels(list(gt_frames[f]), _p3_of(calibs[f]), sizes[f])
                              if len(pred_frames[f]) else np.zeros((len(gt_frames[f]), 4))
                              for f in range(n_frames)]
        if len(gt_right_boxes) != n_frames:
            raise GeometryError(f"gt_right_boxes has {len(gt_right_boxes)} frames, expected {n_frames}")
        for f in range(n_frames):
            rows = np.asarray(gt_right_boxes[f], dtype=np.float64).reshape(-1, 4).shape[0]
            if rows != len(gt_frames[f]):
                raise GeometryError(f"frame {f}: {rows} ground-truth right boxes for {len(gt_frames[f])} labels")
        pred_right = [np.zeros((0, 4)) if rb is None else rb for rb in pred_right_boxes]
    else:
        pred_right = None

    not_dc = lambda o: o.type != "DontCare"  # noqa: E731
    gts = ObjectArrays.stack(gt_frames, not_dc, gt_right_boxes if stereo else None)
    dcs = ObjectArrays.stack(gt_frames, lambda o: o.type == "DontCare", None)
    dets = ObjectArrays.stack(pred_frames, lambda o: True, pred_right)
    compute_aos = not bool(np.any(dets.alpha == _INVALID_ALPHA))

    overlaps, dc_overlaps, pa, pb = pair_overlaps(gts, dcs, dets, stereo, progress)

    results: dict = {}
    specs = [CLASS_SPECS[name] for name in classes]
    configs_per_class = {spec.name: _configs(spec, stereo) for spec in specs}
    total = sum(len(c) for c in configs_per_class.values()) * len(DIFFICULTIES)
    bar = tqdm(total=total, desc="evaluate", unit="metric", disable=not progress, leave=False)
    for spec in specs:
        per_sampling: dict[str, dict[str, list | None]] = {
            s: {k: [0.0, 0.0, 0.0] for k in metric_keys(spec)} for s in ("R40", "R11")}
        if not compute_aos:
            for s in per_sampling:
                per_sampling[s]["aos"] = None
        if not stereo:
            for s in per_sampling:
                per_sampling[s][metric_keys(spec)[-1]] = None
        for d in range(len(DIFFICULTIES)):
            ign_gt = ignore_flags(gts, spec, d, True)
            ign_det = ignore_flags(dets, spec, d, False)
            n_gt = int(np.sum(ign_gt == 0))
            for cfg in configs_per_class[spec.name]:
                dc_hit = dc_hits(dc_overlaps[cfg.overlap], dets, cfg.min_overlap)
                prec, aos = precision_curves(cfg, overlaps[cfg.overlap], pa, pb, dc_hit, ign_gt, ign_det,
                                              gts, dets, n_gt, compute_aos)
                for s in ("R40", "R11"):
                    per_sampling[s][cfg.key][d] = average_precision(prec, s)
                    if aos is not None:
                        per_sampling[s]["aos"][d] = average_precision(aos, s)
                bar.update(1)
        results[spec.name] = per_sampling
    bar.close()
    return results


def _configs(spec: ClassSpec, stereo: bool) -> list[MatchConfig]:
    keys = metric_keys(spec)
    cfgs = [MatchConfig(keys[0], "2d", spec.overlap_2d, True),
            MatchConfig(keys[2], "bev", spec.overlap_3d_strict, False),
            MatchConfig(keys[3], "bev", spec.overlap_3d_loose, False),
            MatchConfig(keys[4], "3d", spec.overlap_3d_strict, False),
            MatchConfig(keys[5], "3d", spec.overlap_3d_loose, False)]
    if stereo:
        cfgs.append(MatchConfig(keys[6], "stereo", spec.overlap_2d, False))
    return cfgs


# --- folders -----------------------------------------------------------------------------------
def read_prediction_records(path: str | Path) -> list[dict]:
    """The records of a ``predict`` JSON file: a list of objects or ``{"objects": [...]}``."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise KittiFormatError(str(path), None, f"not a readable JSON file ({exc})") from None
    if isinstance(data, dict):
        data = data.get("objects")
    if not isinstance(data, list) or not all(isinstance(r, dict) for r in data):
        raise KittiFormatError(str(path), None, 'expected a list of objects or {"objects": [...]}')
    return data


def _right_boxes_of_records(records: list[dict], path: Path) -> np.ndarray | None:
    """(N, 4) right boxes of the records, or None when a record has no ``box_right``."""
    if any("box_right" not in r for r in records):
        return None
    if not records:
        return np.zeros((0, 4), dtype=np.float64)
    try:
        boxes = np.array([[float(v) for v in r["box_right"]] for r in records], dtype=np.float64)
    except (TypeError, ValueError):
        raise KittiFormatError(str(path), None, "box_right must be 4 numbers") from None
    boxes = boxes.reshape(len(records), -1)
    if boxes.shape[1] != 4 or not np.all(np.isfinite(boxes)):
        raise KittiFormatError(str(path), None, "box_right must be 4 finite numbers")
    return boxes


def load_predictions(pred_dir: str | Path, frame_ids: Sequence[str], progress: bool = False
                     ) -> tuple[list[list[KittiObject]], list[np.ndarray | None]]:
    """Read ``predict`` output: per frame the result lines of NNNNNN.txt (missing file: no
    detections) and the right boxes of NNNNNN.json (None when absent or without ``box_right``)."""
    pred_dir = Path(pred_dir)
    if not pred_dir.is_dir():
        raise DatasetError(f"{pred_dir}: prediction folder not found")
    frames: list[list[KittiObject]] = []
    rights: list[np.ndarray | None] = []
    for fid in tqdm(frame_ids, desc="predictions", unit="frame", disable=not progress, leave=False):
        txt, js = pred_dir / f"{fid}.txt", pred_dir / f"{fid}.json"
        objs = read_labels(txt) if txt.is_file() else []
        for lineno, o in enumerate(objs, start=1):
            if o.score is None:
                raise KittiFormatError(str(txt), lineno, "result lines need 16 fields (a score)")
        right = None
        if js.is_file():
            records = read_prediction_records(js)
            if len(records) != len(objs):
                raise KittiFormatError(str(js), None, f"{len(records)} records but {len(objs)} lines in {txt.name}")
            right = _right_boxes_of_records(records, js)
        frames.append(objs)
        rights.append(right)
    return frames, rights


def evaluate_folders(gt_root: str | Path, pred_dir: str | Path, split: str | Path | None = None,
                     classes: Iterable[str] = ("Car",), progress: bool = False) -> dict:
    """KITTI metrics of a ``predict`` output folder against a KITTI-layout label folder.

    gt_root: dataset root (``training/label_2``, ``training/calib``, ``training/image_3``, ...).
    pred_dir: folder with NNNNNN.txt result files (16 fields; empty or missing = no detections)
    and optionally NNNNNN.json records carrying ``box_right`` (enables stereo AP).
    split: a name under ImageSets (``val``), a list file, or None for every frame in image_2.
    Returns the ``--json`` layout of :func:`evaluate`.
    """
    folder = KittiFolder(gt_root)
    if not folder.has_labels():
        raise DatasetError(f"{gt_root}: no training/label_2 folder (ground truth needed)")
    ids = folder.split_ids(split)
    if not ids:
        raise DatasetError(f"{gt_root}: the split has no frames")
    preds, rights = load_predictions(pred_dir, ids, progress)
    gt_frames = [folder.labels(fid) for fid in tqdm(ids, desc="labels", unit="frame",
                                                     disable=not progress, leave=False)]
    stereo = all(rights[f] is not None for f in range(len(ids)) if preds[f])
    gt_right = None
    if stereo:
        gt_right = []
        for f, fid in enumerate(tqdm(ids, desc="right boxes", unit="frame", disable=not progress, leave=False)):
            if not preds[f]:
                gt_right.append(np.zeros((len(gt_frames[f]), 4)))
                continue
            image = folder.dir / "image_3" / f"{fid}.png"
            if not image.is_file():
                image = folder.dir / "image_2" / f"{fid}.png"
            if not image.is_file():
                raise DatasetError(f"missing file {folder.dir / 'image_3' / f'{fid}.png'} (right image size)")
            gt_right.append(right_boxes_from_labels(gt_frames[f], folder.calib(fid).P3, png_size(image)))
    return evaluate(gt_frames, preds, classes=classes, pred_right_boxes=rights if stereo else None,
                    gt_right_boxes=gt_right, progress=progress)


# --- report ------------------------------------------------------------------------------------
def _table_groups(spec: ClassSpec) -> list[tuple[str, list[str]]]:
    k = metric_keys(spec)
    # Paper table 1 (2D: left, stereo; plus AOS) and table 2 (BEV/3D at the loose and strict IoU).
    return [("2D detection", [k[0], k[6], k[1]]), ("bird's eye view and 3D", [k[3], k[2], k[5], k[4]])]


def format_table(results: dict) -> str:
    """Text tables laid out like the paper's: Easy/Moderate/Hard columns under each metric, one
    row per sampling (R40, R11), one pair of tables per class. Unavailable metrics show ``-``."""
    lines: list[str] = []
    for cls, per_sampling in results.items():
        for title, keys in _table_groups(CLASS_SPECS[cls]):
            head1 = f"{cls:<8}" + "".join(f"| {_label(k):^24}" for k in keys)
            head2 = f"{'':<8}" + "".join(f"| {'Easy':>8}{'Mode':>8}{'Hard':>8}" for _ in keys)
            lines += [f"{cls}: {title}", head1, head2, "-" * len(head2)]
            for sampling in ("R40", "R11"):
                row = f"{sampling:<8}"
                for k in keys:
                    vals = per_sampling[sampling].get(k)
                    cells = [f"{v:>8.2f}" for v in vals] if vals is not None else [f"{'-':>8}"] * 3
                    row += "| " + "".join(cells)
                lines.append(row)
            lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def _label(key: str) -> str:
    if key == "aos":
        return "AOS"
    name, _, thr = key.partition("@")
    return {"2d": "AP_2d", "bev": "AP_bv", "3d": "AP_3d", "stereo2d": "AP_2d stereo"}[name] + f" (IoU={thr})"
